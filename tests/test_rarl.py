"""RARL: the adversary hook, TRPO, the alternating agent, checkpoints, and the launchers."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import agents
import tasks
from agents import trpo
from agents.rarl import PLAYERS, RarlAgent, RarlConfig
from launchers import configs
from smerl_dmc import checkpoint
from smerl_dmc.checkpoint import CheckpointError
from smerl_dmc.loop import EnvironmentLoop
from smerl_dmc.metrics import TIMING_KEYS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LOCOMOTION = ("cheetah_goal", "walker_velocity", "hopper_velocity")
TINY = dict(batch_size=60, hidden_sizes=(16, 16), value_epochs=2, value_batch_size=32)


def _same_timestep(a, b):
    assert a.step_type == b.step_type and a.reward == b.reward and a.discount == b.discount
    for key in a.observation:
        assert np.array_equal(a.observation[key], b.observation[key]), key


def _torso(env):
    return env.measurements()["body_xyz"]


def _preset(task, **overrides):
    """The task's RARL preset as launchers/configs.py builds it (the robot's adversary bound,
    the task's episode length)."""
    return RarlConfig.from_dict(configs.agent_config(task, "rarl", **overrides))


# ============================================================================ the hook
@pytest.mark.parametrize("task", tasks.TASKS)
def test_zero_adversary_action_leaves_the_trajectory_identical(task):
    plain = tasks.load(task, seed=3)
    pushed = tasks.load(task, seed=3, adversary=50.0)
    assert plain.adversary is None and pushed.adversary is not None
    hook = pushed.adversary
    rng = np.random.default_rng(0)
    shape = plain.action_spec().shape
    _same_timestep(plain.reset(), pushed.reset())
    for t in range(60):
        action = rng.uniform(-1, 1, shape)
        if t % 2 == 0:  # zero action set explicitly, or the hook not driven at all
            hook.set_action(np.zeros(hook.action_size))
        _same_timestep(plain.step(action), pushed.step(action))
    a, b = plain.get_state(), pushed.get_state()
    assert all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("task", LOCOMOTION)
def test_a_constant_force_moves_the_torso_in_the_pushed_direction(task):
    def run(action, steps=40):
        env = tasks.load(task, seed=0, adversary=100.0)
        env.reset()
        zero = np.zeros(env.action_spec().shape)
        for _ in range(steps):
            if action is not None:
                env.adversary.set_action(action)
            ts = env.step(zero)
            if ts.last():
                break
        return _torso(env)

    n = len(tasks.spec(task).robot("dm").adversary.bodies)
    fx, fz = np.tile([1.0, 0.0], n), np.tile([0.0, 1.0], n)
    base, forward, back, up = run(None), run(fx), run(-fx), run(fz)
    assert forward[0] > base[0] + 0.02 and back[0] < base[0] - 0.02
    assert up[2] > base[2] + 0.005
    assert abs(forward[1] - base[1]) < 1e-9  # the force stays in the plane of motion


def test_nav2d_force_displaces_the_point_exactly():
    # Dead-beat velocity servo (docs/tasks.md): a force F adds 5 h^2 F / m = 0.002 F per step.
    env = tasks.load("nav2d", adversary=50.0)
    env.reset()
    for _ in range(5):
        env.adversary.set_action([1.0, -0.5])
        ts = env.step(np.zeros(2))
    np.testing.assert_allclose(ts.observation["point/position"], [0.5, -0.25], atol=1e-9)
    np.testing.assert_array_equal(env.adversary.applied_force, [[50.0, -25.0]])


def test_the_bound_clips_and_bad_actions_are_refused():
    big, unit = tasks.load("walker_velocity", seed=1, adversary=6.0), \
        tasks.load("walker_velocity", seed=1, adversary=6.0)
    big.reset(), unit.reset()
    act = np.array([3.0, -7.0, 0.5, 1.0, -1.5, 0.0])
    zero = np.zeros(6)
    for _ in range(20):
        big.adversary.set_action(act)
        unit.adversary.set_action(np.clip(act, -1, 1))
        _same_timestep(big.step(zero), unit.step(zero))
    xfrc = big.physics.data.xfrc_applied
    rows = big.adversary.describe()["body_ids"]
    np.testing.assert_array_equal(xfrc[rows][:, [0, 2]], [[6.0, -6.0], [3.0, 6.0], [-6.0, 0.0]])
    assert not xfrc[rows][:, [1, 3, 4, 5]].any()
    hook = big.adversary
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        hook.set_action(np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        hook.set_action([np.nan] + [0.0] * 5)
    for bad in (-1.0, float("inf"), "x"):
        with pytest.raises(ValueError, match="adversary bound"):
            tasks.load("hopper_velocity", adversary=bad)
    with pytest.raises(ValueError, match="already has an adversary"):
        tasks.attach_adversary(big, 1.0)


def test_an_action_applies_to_one_step_and_reset_clears_it():
    env = tasks.load("cheetah_goal", seed=0, adversary=5.0)
    env.reset()
    hook = env.adversary
    rows = hook.describe()["body_ids"]
    hook.set_action(np.ones(6))
    env.step(np.zeros(6))
    assert np.all(env.physics.data.xfrc_applied[rows][:, [0, 2]] == 5.0)
    env.step(np.zeros(6))  # not set again: no force
    assert not env.physics.data.xfrc_applied.any() and not hook.applied_force.any()
    hook.set_action(np.ones(6))
    env.reset()  # a pending action does not survive a reset
    env.step(np.zeros(6))
    assert not env.physics.data.xfrc_applied.any()


def test_attach_equals_the_load_option():
    a = tasks.load("hopper_velocity", seed=2, adversary=3.9, robot="dm")  # (4 actuators)
    b = tasks.load("hopper_velocity", seed=2, robot="dm")
    tasks.attach_adversary(b, 3.9)
    rng = np.random.default_rng(1)
    _same_timestep(a.reset(), b.reset())
    for _ in range(50):
        adv, act = rng.uniform(-1, 1, 4), rng.uniform(-1, 1, 4)
        a.adversary.set_action(adv)
        b.adversary.set_action(adv)
        ta, tb = a.step(act), b.step(act)
        _same_timestep(ta, tb)
        if ta.last():
            break


def test_both_backends_apply_the_same_forces():
    fast = tasks.load("cheetah_goal", seed=4, adversary=5.0)
    slow = tasks.load("cheetah_goal", seed=4, adversary=5.0, backend="composer")
    rng = np.random.default_rng(2)
    _same_timestep(fast.reset(), slow.reset())
    for _ in range(30):
        adv, act = rng.uniform(-1, 1, 6), rng.uniform(-1, 1, 6)
        fast.adversary.set_action(adv)
        slow.adversary.set_action(adv)
        _same_timestep(fast.step(act), slow.step(act))
    assert fast.adversary.applied_force.any()


def test_evaluation_envs_have_no_adversary():
    from launchers import configs, runs

    config = configs.get_config("walker_velocity", "rarl")
    train_env = runs.make_env(config, seed=0)
    agent = runs.make_agent(config, train_env)
    assert train_env.adversary is agent.adversary_hook
    # the preset's robot is Gym's walker, whose adversary bound is the authors' 5 N
    assert config.env.robot == "gym"
    assert train_env.adversary.bound == config.agent.adversary_bound == 5.0
    for pert in tasks.PERTURBATIONS["walker_velocity"]:
        level = float(tasks.levels("walker_velocity", pert)[1])
        env = runs.eval_env_factory(config, pert)(level, 0)
        assert env.adversary is None and env.perturbation.name == pert
    assert runs.eval_env_factory(config, None)(0.0, 0).adversary is None


# ============================================================================ TRPO
def test_line_search_accepts_only_a_kl_bounded_improving_step():
    calls = []

    def evaluate(fraction):  # surrogate improves with the step, KL grows quadratically
        calls.append(fraction)
        return 1.0 + fraction, 0.04 * fraction ** 2

    k, fraction, surr, kl = trpo.line_search(evaluate, 1.0, 0.01, 0.5, 10)
    assert (k, fraction) == (1, 0.5) and kl == 0.01 and surr == 1.5 and calls == [1.0, 0.5]
    # never improving, or never inside the trust region: no step
    assert trpo.line_search(lambda f: (1.0 - f, 0.0), 1.0, 0.01, 0.5, 10) is None
    assert trpo.line_search(lambda f: (2.0, 1.0), 1.0, 0.01, 0.5, 10) is None
    assert trpo.line_search(lambda f: (float("nan"), 0.0), 1.0, 0.01, 0.5, 10) is None


def test_gae_bootstraps_truncations_and_not_terminations():
    r = np.array([1.0, 1.0, 1.0, 1.0])
    v = np.array([0.5, 0.5, 0.5, 0.5])
    nv = np.array([0.5, 0.5, 2.0, 3.0])
    disc = np.array([1.0, 0.0, 1.0, 1.0])   # step 1 terminates
    ends = np.array([False, True, False, True])  # step 3: the batch (or a time limit) cuts
    g, lam = 0.9, 0.8
    adv = trpo.gae(r, v, nv, disc, ends, g, lam)
    d3 = 1 + g * 3.0 - 0.5
    d2 = 1 + g * 2.0 - 0.5
    d1 = 1 - 0.5
    d0 = 1 + g * 0.5 - 0.5
    np.testing.assert_allclose(adv, [d0 + g * lam * d1, d1, d2 + g * lam * d3, d3])


def test_conjugate_gradient_solves_a_spd_system():
    gen = torch.Generator().manual_seed(0)
    m = torch.randn(6, 6, generator=gen, dtype=torch.float64)
    a = m @ m.T + 6 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(6, generator=gen, dtype=torch.float64)
    x = trpo.conjugate_gradient(lambda v: a @ v, b, iters=20)
    torch.testing.assert_close(a @ x, b)


def _collect(agent, env, state):
    """Drives the agent (no update) until its batch is full; returns the rollout."""
    ts = state.get("ts")
    while not agent._batch.full:
        if ts is None or ts.last():
            ts = env.reset()
            agent.observe_first(ts)
        action = agent.select_action(ts.observation)
        ts = env.step(action)
        agent.observe(action, ts)
    state["ts"] = ts
    return agent._batch.rollout(agent.phase)


@pytest.mark.parametrize("adversary_iterations", [0, 1])
def test_every_accepted_trpo_update_respects_the_kl_bound(adversary_iterations):
    cfg = _preset("nav2d", batch_size=400, adversary_iterations=adversary_iterations)
    env = tasks.load("nav2d", seed=0, adversary=cfg.adversary_bound)
    agent = RarlAgent(env, cfg, seed=0)
    state, measured = {}, []
    for _ in range(8):
        player = agent.phase
        rollout = _collect(agent, env, state)
        learner = agent.protagonist if player == "protagonist" else agent.adversary
        before = {k: v.clone() for k, v in learner.policy.state_dict().items()}
        with torch.no_grad():
            old_mean, old_log_std = learner.policy(rollout.obs)
        stats = agent.update()
        with torch.no_grad():
            mean, log_std = learner.policy(rollout.obs)
            kl = float(trpo.gaussian_kl(old_mean.double(), old_log_std.double(), mean.double(),
                                        log_std.double()).mean())
        if stats[f"{player}_accepted"]:
            assert kl <= cfg.max_kl + 1e-6
            assert abs(kl - stats[f"{player}_kl"]) < 1e-5
            assert stats[f"{player}_surrogate_gain"] > 0
            measured.append(kl)
        else:  # a rejected step leaves the policy unchanged
            after = learner.policy.state_dict()
            assert all(torch.equal(before[k], after[k]) for k in before)
    assert len(measured) >= 6 and max(measured) > 0.3 * cfg.max_kl  # real, bounded steps


def test_a_step_that_does_not_improve_the_surrogate_is_rejected(monkeypatch):
    cfg = _preset("nav2d", batch_size=300, adversary_iterations=0)
    env = tasks.load("nav2d", seed=1)
    agent = RarlAgent(env, cfg, seed=1)
    _collect(agent, env, {})
    # Step against the gradient: every candidate lowers the surrogate.
    monkeypatch.setattr(trpo, "conjugate_gradient", lambda fvp, g, iters: -g)
    before = agent.protagonist.flat_params()
    stats = agent.update()
    assert stats["protagonist_accepted"] == 0.0
    assert torch.equal(agent.protagonist.flat_params(), before)


def _deterministic_nav2d_return(agent):
    env = tasks.load("nav2d", seed=0)
    ts, total = env.reset(), 0.0
    while not ts.last():
        ts = env.step(agent.act(agent.flatten(ts.observation)[None], np.zeros(1, np.int64))[0])
        total += ts.reward
    return total


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_trpo_improves_the_nav2d_return(seed):
    """Plain TRPO (adversary off), 6 iterations of 1000 steps: the deterministic return goes
    from ~-490 (the initial mean action is ~0: the point stays at the start) to near the
    optimum (~-6.4; measured -8 to -10 after 8 iterations for seeds 0-4)."""
    cfg = _preset("nav2d", adversary_iterations=0)
    env = tasks.load("nav2d", seed=seed)
    agent = RarlAgent(env, cfg, seed=seed)
    before = _deterministic_nav2d_return(agent)
    loop = EnvironmentLoop(env, agent)
    first = np.mean([r["task_return"] for r in loop.run(1000)])
    rows = loop.run(5000)
    last = np.mean([r["task_return"] for r in rows if r["env_steps"] > 5000])
    after = _deterministic_nav2d_return(agent)
    assert before < -400 and after > -40, (before, after)
    assert last > first + 200, (first, last)
    assert agent.player_iterations == {"protagonist": 6, "adversary": 0}


# ============================================================================ RARL
def test_the_two_phases_alternate_as_configured():
    cfg = _preset("nav2d", protagonist_iterations=2, adversary_iterations=1, **TINY)
    assert [cfg.player(i) for i in range(6)] == ["protagonist", "protagonist", "adversary"] * 2
    env = tasks.load("nav2d", seed=0, adversary=cfg.adversary_bound)
    agent = RarlAgent(env, cfg, seed=0)
    order, frozen_ok = [], []
    update = agent.update

    def spy():
        snap = {p: getattr(agent, p).flat_params() for p in PLAYERS}
        stats = update()
        if stats is not None:
            player = [p for p in PLAYERS if f"{p}_kl" in stats]
            assert len(player) == 1
            order.append(player[0])
            other = PLAYERS[1 - PLAYERS.index(player[0])]
            frozen_ok.append(torch.equal(getattr(agent, other).flat_params(), snap[other]))
        return stats

    agent.update = spy
    loop = EnvironmentLoop(env, agent)
    rows = loop.run(6 * cfg.batch_size)
    assert order == ["protagonist", "protagonist", "adversary"] * 2
    assert all(frozen_ok)  # the other player is frozen during a phase
    assert agent.player_iterations == {"protagonist": 4, "adversary": 2}
    # the adversary really pushed (its forces reached physics through the hook)
    assert all(r["adversary_force"] > 0 for r in rows)
    assert {r["phase"] for r in rows} <= {0, 1}


def _loop(seed, **overrides):
    cfg = _preset("nav2d", **{**TINY, **overrides})
    env = tasks.load("nav2d", seed=seed, adversary=cfg.adversary_bound)
    return EnvironmentLoop(env, RarlAgent(env, cfg, seed=seed))


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


def _same(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        return all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    if isinstance(a, float) and np.isnan(a):
        return np.isnan(b)
    return a == b


def test_checkpoint_resume_is_bit_identical(tmp_path):
    """N steps straight == N/2, checkpoint, load into fresh env/agent/loop, N/2. N/2 falls
    mid-episode and mid-batch (the partial on-policy batch is part of the state)."""
    n = 2 * 165
    straight = _loop(5)
    rows = straight.run(n)
    first = _loop(5)
    rows_first = first.run(n // 2)
    assert first.agent._batch.n == 45 and first._timestep.mid()
    checkpoint.save(tmp_path / "half.pt", first.state_dict())
    second = _loop(5)
    second.load_state_dict(checkpoint.load(tmp_path / "half.pt"))
    rows_second = second.run(n - n // 2)
    assert _same(_strip(rows), _strip(rows_first) + _strip(rows_second))  # NaN == NaN here
    assert _same(straight.agent.state_dict(), second.agent.state_dict())
    ea, eb = straight.env.get_state(), second.env.get_state()
    assert all(np.array_equal(ea[k], eb[k]) for k in ea)
    assert straight.agent.iterations == 5


def test_act_policy_and_policy_state():
    loop = _loop(0)
    loop.run(150)
    agent = loop.agent
    obs = np.stack([agent.flatten(loop.env.reset().observation)] * 3)
    out = agent.act(obs, np.zeros(3, np.int64))
    assert out.shape == (3, 2) and np.all(np.abs(out) <= 1.0)
    with torch.no_grad():
        mean, _ = agent.protagonist.policy(torch.from_numpy(obs))
    np.testing.assert_array_equal(out, np.clip(mean.double().numpy(), -1, 1))
    np.testing.assert_allclose(agent.policy(0).select_action(loop.env.reset().observation),
                               out[0], rtol=1e-5)  # (a 1-row matmul may round differently)
    assert agent.num_latents == 1
    with pytest.raises(ValueError, match="latent"):
        agent.act(obs, np.ones(3, np.int64))
    with pytest.raises(ValueError):
        agent.policy(1)
    # the protagonist alone round-trips into a fresh agent (evaluation's path)
    fresh = _loop(9).agent
    fresh.load_policy_state_dict(agent.policy_state_dict())
    np.testing.assert_array_equal(fresh.act(obs, np.zeros(3, np.int64)), out)
    with pytest.raises(CheckpointError, match="RarlAgent policy"):
        fresh.load_policy_state_dict({"kind": "DiversityPolicy"})
    other = _loop(0, hidden_sizes=(8,)).agent
    with pytest.raises(CheckpointError, match="hidden_sizes"):
        other.load_state_dict(agent.state_dict())
    with pytest.raises(CheckpointError, match="does not fit"):
        other.load_policy_state_dict(agent.policy_state_dict())


def test_configs_and_construction_errors():
    for task in tasks.TASKS:
        cfg = _preset(task)
        assert cfg.max_kl == 0.01 and cfg.adversary_iterations == 1
        assert RarlConfig.from_dict(cfg.to_dict()) == cfg
    from launchers import configs

    presets = {t: configs.agent_config(t, "rarl") for t in tasks.TASKS}
    # the preset robot's bound: nav2d's point, the dm cheetah, Gym's walker and hopper
    assert {t: p["adversary_bound"] for t, p in presets.items()} == {
        "nav2d": 50.0, "cheetah_goal": 5.0, "walker_velocity": 5.0, "hopper_velocity": 5.0}
    assert {t: p["max_episode_steps"] for t, p in presets.items()} == {
        "nav2d": 100, "cheetah_goal": 500, "walker_velocity": 200, "hopper_velocity": 200}
    with pytest.raises(ValueError, match="unknown RarlConfig field"):
        _preset("nav2d", alpha=1.0)
    with pytest.raises(ValueError, match="max_kl"):
        _preset("nav2d", max_kl=0.0)
    with pytest.raises(ValueError, match="unknown task"):
        configs.get_config("moon", "rarl")
    with pytest.raises(ValueError, match="adversary=<bound>"):
        RarlAgent(tasks.load("nav2d"), _preset("nav2d"), seed=0)
    with pytest.raises(ValueError, match="adversary bound is 5.0"):
        RarlAgent(tasks.load("nav2d", adversary=5.0), _preset("nav2d"), seed=0)
    RarlAgent(tasks.load("nav2d"), _preset("nav2d", adversary_iterations=0), seed=0)

    c = configs.get_config("nav2d", "rarl")
    assert c.total_steps == 5 * configs.BUDGETS["nav2d"]
    assert agents.RarlConfig.from_dict(c.agent.to_dict()) == _preset("nav2d")


# ============================================================================ launchers
def _launch(module, *args, config=None):
    cmd = [sys.executable, "-m", f"launchers.{module}", *args]
    cmd += [f"--config.{k}={v}" for k, v in (config or {}).items()]
    env = dict(os.environ, MUJOCO_GL="disable", OMP_NUM_THREADS="1",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}"
    return proc


def test_train_and_evaluate_a_tiny_rarl_run(tmp_path):
    wd = str(tmp_path / "rarl-s0")
    _launch("train", "--task=nav2d", "--method=rarl", "--seed=0", f"--workdir={wd}", config={
        "total_steps": 400, "checkpoint_every": 200, "log_every": 200, "r_sac_episodes": 1,
        "final_episodes": 1,
        "agent.batch_size": 100, "eval.n_select": 1, "eval.n_report": 1, "eval.workers": 1})
    for name in ("config.json", "metrics.csv", "final.json", "checkpoints/latest.pt",
                 "checkpoints/policy.pt"):
        assert os.path.exists(os.path.join(wd, name)), name
    config = json.load(open(os.path.join(wd, "config.json")))
    assert config["method"] == "rarl" and config["agent"]["batch_size"] == 100
    final = json.load(open(os.path.join(wd, "final.json")))
    assert final["env_steps"] == 400 and len(final["latent_returns"]) == 1
    state = checkpoint.load(os.path.join(wd, "checkpoints", "latest.pt"))
    assert state["loop"]["agent"]["counters"]["iterations"] == 4
    assert checkpoint.load(os.path.join(wd, "checkpoints", "policy.pt"))["kind"] == "RarlPolicy"
    _launch("evaluate", f"--workdir={wd}", "--perturbation=wall")
    ev = json.load(open(os.path.join(wd, "eval", "wall.json")))
    assert ev["method"] == "rarl" and len(ev["unperturbed_select_means"]) == 1
    assert len(ev["levels"]) == len(tasks.levels("nav2d", "wall"))
    assert set(ev["selected_latent"]) == {0}
