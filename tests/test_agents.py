"""DiversityAgent: method configs, the reward gate, the intrinsic reward, the actor API."""

import collections
import math

import dm_env
import numpy as np
import pytest
import torch
from dm_env import specs
from test_agents_helpers import PointEnv

import agents
from agents import DiversityAgent, method_config
from smerl_dmc.loop import EnvironmentLoop

SMALL = dict(hidden_sizes=(16, 16), batch_size=32, max_episode_steps=100, buffer_episodes=50,
             learning_starts=50)


def make_agent(method="smerl", seed=0, env=None, **overrides):
    env = env or PointEnv()
    cfg = method_config(method, **{**SMALL, "r_sac": -10.0, **overrides})
    return DiversityAgent(env.observation_spec(), env.action_spec(), cfg, seed=seed), env


def test_one_factory_builds_every_family_from_a_run_config():
    assert agents.ALL_METHODS == agents.METHODS + ("rarl",)
    assert {m: agents.family(m) for m in agents.ALL_METHODS} == {
        **{m: agents.DIVERSITY for m in agents.METHODS}, "rarl": agents.RARL}
    with pytest.raises(ValueError, match="unknown method 'ppo'"):
        agents.family("ppo")
    env = PointEnv()
    values = method_config("sac_k", **SMALL).to_dict()
    agent = agents.make_agent({"method": "sac_k", "seed": 3, "agent": values}, env)
    twin = DiversityAgent(env.observation_spec(), env.action_spec(),
                          agents.DiversityConfig.from_dict(values), seed=3)
    assert isinstance(agent, DiversityAgent) and agent.num_latents == 5
    for a, b in zip(agent.policy_state_dict()["policy"].values(),
                    twin.policy_state_dict()["policy"].values(), strict=True):
        assert torch.equal(a, b)  # the same seed, the same networks
    rarl = agents.rarl_config("nav2d", adversary_bound=50.0, max_episode_steps=100)
    assert isinstance(agents.parse_agent_config("rarl", rarl.to_dict()), agents.RarlConfig)
    with pytest.raises(ValueError, match="unknown RarlConfig field"):
        agents.parse_agent_config("rarl", values)  # a diversity section is no RARL config


def add_episode(agent, rewards, latent, obs=None, terminal=False):
    """Write one episode of given task rewards straight into the agent's buffer."""
    buf = agent.buffer
    for t, r in enumerate(rewards):
        o = np.zeros(agent.observation_size, np.float32) if obs is None else obs[t]
        last = t == len(rewards) - 1
        buf.add(o, np.zeros(agent.action_size), r, 0.0 if (last and terminal) else 1.0,
                o + 0.1, latent)
    buf.end_episode()


# ------------------------------------------------------------------------------ configs
def test_method_presets():
    expect = {"sac": (1, 1.0, 0.0, False), "sac_k": (5, 1.0, 0.0, False),
              "diayn": (5, 0.0, 1.0, False), "sac_diayn": (5, 1.0, 0.5, False),
              "smerl": (5, 1.0, 10.0, True), "smerl_lagrange": (5, 1.0, 10.0, True),
              "domino": (5, 1.0, 1.0, True)}
    assert tuple(expect) == agents.METHODS
    assert method_config("smerl_lagrange").lagrange and not method_config("smerl").lagrange
    for method, (k, w, alpha, gate) in expect.items():
        cfg = method_config(method)
        assert (cfg.num_latents, cfg.task_weight, cfg.alpha, cfg.gate) == (k, w, alpha, gate)
        assert cfg.method == method
    # ... and each names one Diversity and one Constraint (the table of agents/config.py)
    named = {"sac": ("discriminator", "Never"), "sac_k": ("discriminator", "Never"),
             "diayn": ("discriminator", "Always"), "sac_diayn": ("discriminator", "Always"),
             "smerl": ("discriminator", "ReturnGate"),
             "smerl_lagrange": ("discriminator", "LagrangianGate"),
             "domino": ("successor_features", "MixingConstraint")}
    for method, (diversity, constraint) in named.items():
        d, c = agents.parts.parts_for(method_config(method, r_sac=-10.0))
        assert (d.name, type(c).__name__) == (diversity, constraint)
    assert agents.METHODS == tuple(agents.config._PRESETS)  # one list: the presets'
    cfg = method_config("smerl", num_latents=3, batch_size=7)
    assert cfg.num_latents == 3 and cfg.batch_size == 7
    # paper Table 3 defaults
    cfg = method_config("sac")
    assert (cfg.hidden_sizes, cfg.batch_size, cfg.tau, cfg.gamma, cfg.learning_rate,
            cfg.eps_fraction, cfg.buffer_episodes) == ((256, 256), 256, 0.005, 0.99, 3e-4, 0.1,
                                                       1000)


def test_unknown_method_or_field_names_the_choices():
    with pytest.raises(ValueError, match="sac, sac_k, diayn, sac_diayn, smerl"):
        method_config("ppo")
    with pytest.raises(ValueError, match="valid fields: .*num_latents"):
        method_config("smerl", nonsense=1)
    with pytest.raises(ValueError, match="device"):
        method_config("sac", device="tpu")
    with pytest.raises(ValueError, match="batch_size"):
        method_config("sac", batch_size=0)


def test_threshold_from_r_sac_and_eps_fraction():
    assert method_config("smerl", r_sac=-100.0, eps_fraction=0.1).gate_threshold() == -110.0
    assert method_config("smerl", r_sac=800.0, eps_fraction=0.05).gate_threshold() == 760.0
    assert method_config("smerl", r_sac=800.0, threshold=790.0).gate_threshold() == 790.0
    assert method_config("sac_diayn", r_sac=800.0).gate_threshold() is None
    env = PointEnv()
    with pytest.raises(ValueError, match="r_sac"):
        DiversityAgent(env.observation_spec(), env.action_spec(), method_config("smerl"), 0)


def test_config_dict_round_trip():
    cfg = method_config("smerl", r_sac=3.0, observation_keys=["point/position"])
    again = agents.DiversityConfig.from_dict(cfg.to_dict())
    assert again == cfg and isinstance(again.observation_keys, tuple)


# ------------------------------------------------------------------------------ the gate
def test_gate_opens_exactly_at_or_above_threshold_never_for_running_episode():
    agent, _ = make_agent("smerl", threshold=-5.0, learning_starts=1)
    add_episode(agent, [-2.0, -3.0 - 1e-9], latent=0)      # return -5 - 1e-9: closed
    add_episode(agent, [-2.5, -2.5], latent=1)              # exactly -5: open
    add_episode(agent, [-1.0, -1.0], latent=2)              # -2: open
    for _ in range(3):                                      # running episode, return 0 so far
        agent.buffer.add(np.zeros(2), np.zeros(2), 0.0, 1.0, np.zeros(2), 3)
    everything = agent.buffer.gather(torch.arange(agent.buffer.size))
    _, _, gate = agent.training_reward(everything)
    np.testing.assert_array_equal(gate.numpy(), [0, 0, 1, 1, 1, 1, 0, 0, 0])
    sampled = agent.buffer.sample(500, torch.Generator().manual_seed(0))
    assert not (sampled.episode == 3).any()  # the running episode waits
    reward, intrinsic, gate = agent.training_reward(sampled)
    torch.testing.assert_close(reward, sampled.reward + gate * intrinsic)
    assert agent.gate_open(-5.0) and not agent.gate_open(-5.0 - 1e-9)


def test_intrinsic_reward_is_alpha_log_q_plus_log_k_and_bounded():
    agent, _ = make_agent("smerl", threshold=-1e9)
    rng = np.random.default_rng(0)
    for z in range(5):
        add_episode(agent, [1.0] * 20, latent=z, obs=rng.normal(size=(20, 2)) * 3)
    batch = agent.buffer.gather(torch.arange(agent.buffer.size))
    reward, intrinsic, gate = agent.training_reward(batch)
    with torch.no_grad():
        logits = agent.discriminator(batch.next_obs)
        log_q = torch.log_softmax(logits, -1)[torch.arange(len(batch.latent)), batch.latent]
    torch.testing.assert_close(intrinsic, 10.0 * (log_q + math.log(5)))
    assert (intrinsic <= 10.0 * math.log(5) + 1e-5).all()
    torch.testing.assert_close(reward, batch.reward + intrinsic)  # gate open everywhere
    np.testing.assert_allclose(
        agent.intrinsic_reward(batch.next_obs.numpy(), batch.latent.numpy()),
        intrinsic.numpy(), rtol=1e-5, atol=1e-5)
    # a perfect discriminator attains the bound alpha * log K
    with torch.no_grad():
        last = agent.discriminator.net[-1]
        last.weight.zero_()
        last.bias.copy_(torch.tensor([50.0, 0, 0, 0, 0]))
    batch0 = agent.buffer.gather(torch.arange(20))  # latent 0
    _, intrinsic0, _ = agent.training_reward(batch0)
    torch.testing.assert_close(intrinsic0, torch.full((20,), 10.0 * math.log(5)),
                               atol=1e-4, rtol=0)


def test_sac_k_never_adds_intrinsic_reward_and_diayn_has_no_task_part():
    for method in ("sac", "sac_k"):
        agent, _ = make_agent(method)
        add_episode(agent, [3.0, -7.0, 1.5], latent=agent.num_latents - 1)
        batch = agent.buffer.gather(torch.arange(3))
        reward, _, _ = agent.training_reward(batch)
        torch.testing.assert_close(reward, batch.reward)
    agent, _ = make_agent("diayn")
    add_episode(agent, [300.0, -700.0, 15.0], latent=2)
    batch = agent.buffer.gather(torch.arange(3))
    reward, intrinsic, gate = agent.training_reward(batch)
    assert (gate == 1).all()
    torch.testing.assert_close(reward, intrinsic)
    agent, _ = make_agent("sac_diayn")
    add_episode(agent, [-1e6, -1e6], latent=2)  # far below any threshold: always on
    batch = agent.buffer.gather(torch.arange(2))
    reward, intrinsic, _ = agent.training_reward(batch)
    torch.testing.assert_close(reward, batch.reward + intrinsic)
    assert agent.config.alpha == 0.5


# ------------------------------------------------------------------------------ acting
def test_latent_uniform_per_episode_and_kept():
    agent, env = make_agent("smerl")
    seen = []
    for _ in range(500):
        ts = env.reset()
        agent.observe_first(ts)
        z = agent.latent
        for _ in range(2):
            a = agent.select_action(ts.observation)
            ts = env.step(a)
            agent.observe(a, ts)
            assert agent.latent == z
        seen.append(z)
    counts = np.bincount(seen, minlength=5)
    assert counts.min() > 70 and counts.max() < 130, counts
    sac, env = make_agent("sac")
    sac.observe_first(env.reset())
    assert sac.num_latents == 1 and sac.latent == 0


def test_actions_in_bounds_and_rescaled():
    class Env(PointEnv):
        def action_spec(self):
            return specs.BoundedArray((2,), np.float64, [0.0, -3.0], [2.0, 5.0])

    agent, env = make_agent("sac_k", env=Env())
    ts = env.reset()
    agent.observe_first(ts)
    acts = np.array([agent.select_action(ts.observation) for _ in range(200)])
    assert acts.shape == (200, 2) and acts.dtype == np.float64
    assert (acts[:, 0] >= 0).all() and (acts[:, 0] <= 2).all()
    assert (acts[:, 1] >= -3).all() and (acts[:, 1] <= 5).all()
    assert acts[:, 1].std() > 0.5
    agent.observe(acts[-1], env.step(acts[-1]))  # stored back in policy space, in [-1, 1]
    stored = agent.buffer.data[0, agent.buffer._action].numpy()
    assert (np.abs(stored) <= 1).all()


def test_policy_act_and_discriminator_api():
    agent, env = make_agent("smerl")
    ts = env.reset()
    obs = agent.flatten(ts.observation)
    assert obs.shape == (2,) and obs.dtype == np.float32
    pi = agent.policy(3)
    a1, a2 = pi.select_action(ts.observation), pi.select_action(ts.observation)
    np.testing.assert_array_equal(a1, a2)  # deterministic mean action
    pi.observe_first(ts)
    pi.observe(a1, ts)
    assert pi.update() is None
    batch_obs = np.stack([obs] * 5)
    acts = agent.act(batch_obs, np.arange(5))
    assert acts.shape == (5, 2)
    np.testing.assert_allclose(acts[3], a1, rtol=1e-6)
    assert len({tuple(a) for a in acts}) == 5  # the latent changes the action
    stoch = agent.act(batch_obs, np.zeros(5, int), deterministic=False)
    assert np.abs(stoch - acts[0]).max() > 1e-3
    log_q = np.stack([agent.discriminator_log_prob(batch_obs, np.full(5, z)) for z in range(5)])
    assert log_q.shape == (5, 5)
    np.testing.assert_allclose(np.logaddexp.reduce(log_q, axis=0), 0.0, atol=1e-5)
    with pytest.raises(ValueError):
        agent.policy(5)
    with pytest.raises(ValueError):
        agent.act(batch_obs, np.full(5, 7))


def test_observation_keys_for_policy_and_discriminator():
    class Env(PointEnv):
        def observation_spec(self):
            return collections.OrderedDict([
                ("point/position", specs.Array((2,), np.float64)),
                ("point/velocity", specs.Array((2,), np.float64)),
                ("extra", specs.Array((1, 3), np.float64))])

    env = Env()
    obs = collections.OrderedDict([("point/position", np.array([1.0, 2.0])),
                                   ("point/velocity", np.array([3.0, 4.0])),
                                   ("extra", np.array([[5.0, 6.0, 7.0]]))])
    cfg = method_config("smerl", r_sac=-1.0, **SMALL)
    agent = DiversityAgent(env.observation_spec(), env.action_spec(), cfg, 0)
    np.testing.assert_array_equal(agent.flatten(obs), [1, 2, 3, 4, 5, 6, 7])
    cfg = method_config("smerl", r_sac=-1.0, observation_keys=("point/velocity",),
                        discriminator_keys=("point/position",), **SMALL)
    agent = DiversityAgent(env.observation_spec(), env.action_spec(), cfg, 0)
    flat = agent.flatten(obs)
    np.testing.assert_array_equal(flat, [3, 4, 1, 2])  # policy keys first, then extra disc keys
    assert agent.policy_net.net[0].in_features == 2 + 5
    assert agent.discriminator.net[0].in_features == 2
    log_q = agent.discriminator_log_prob(flat[None], [0])
    with torch.no_grad():
        ref = torch.log_softmax(agent.discriminator(torch.tensor([[1.0, 2.0]])), -1)[0, 0]
    np.testing.assert_allclose(log_q[0], ref.item(), rtol=1e-6)
    with pytest.raises(ValueError, match="point/position, point/velocity, extra"):
        method_cfg = method_config("sac", observation_keys=("nope",), **SMALL)
        DiversityAgent(env.observation_spec(), env.action_spec(), method_cfg, 0)


def test_update_waits_for_learning_starts_then_returns_stats():
    agent, env = make_agent("smerl", learning_starts=150, env=PointEnv(goal=(10.0, 10.0)))
    ts = env.reset()
    agent.observe_first(ts)
    results = []
    for _ in range(260):
        a = agent.select_action(ts.observation)
        ts = env.step(a)
        agent.observe(a, ts)
        results.append(agent.update())
        if ts.last():
            ts = env.reset()
            agent.observe_first(ts)
    first = next(i for i, r in enumerate(results) if r is not None)
    assert first == 199  # two 100-step episodes complete (the running one waits)
    stats = results[-1]
    assert set(stats) == set(agents.STAT_KEYS)
    assert all(math.isfinite(stats[k]) for k in ("critic_loss", "actor_loss", "temperature",
                                                 "discriminator_loss", "intrinsic_mean"))
    assert agent.num_updates == 260 - 199


def test_same_seed_same_agent_different_seed_different():
    def run(seed):
        agent, env = make_agent("smerl", seed=seed, learning_starts=100)
        EnvironmentLoop(env, agent).run(300)
        return torch.cat([p.detach().flatten() for p in agent.policy_net.parameters()])

    a, b, c = run(0), run(0), run(1)
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_episode_summary_and_device_config():
    agent, env = make_agent("smerl", threshold=-50.0, learning_starts=10)
    episodes = EnvironmentLoop(env, agent).run(250)
    assert len(episodes) >= 2
    ep = episodes[-1]
    for key in ("latent", "task_return", "gate_open", "intrinsic_return",
                "episode_discriminator_accuracy", "critic_loss", "temperature",
                "discriminator_accuracy", "steps_per_second", "env_steps", "episode_length"):
        assert key in ep, key
    assert ep["gate_open"] == (ep["task_return"] >= -50.0)
    assert 0.0 <= ep["episode_discriminator_accuracy"] <= 1.0
    assert ep["intrinsic_return"] <= ep["episode_length"] * math.log(5) + 1e-4
    assert agent.device == torch.device("cpu")
    assert all(p.device.type == "cpu" for p in agent.policy_net.parameters())
    assert method_config("sac").resolved_device().type == (
        "cuda" if torch.cuda.is_available() else "cpu")


def test_bf16_autocast_path_learns_finite():
    agent, env = make_agent("smerl", bf16=True, learning_starts=50, threshold=-1e9)
    episodes = EnvironmentLoop(env, agent).run(200)
    assert all(math.isfinite(episodes[-1][k]) for k in ("critic_loss", "actor_loss",
                                                       "discriminator_loss"))
    assert all(p.dtype == torch.float32 for p in agent.critic.parameters())


def test_non_dict_observation_spec():
    class Env(PointEnv):
        def observation_spec(self):
            return specs.Array((2,), np.float64)

        def reset(self):
            ts = super().reset()
            return ts._replace(observation=ts.observation["point/position"])

        def step(self, action):
            ts = super().step(action)
            return ts._replace(observation=ts.observation["point/position"])

    agent, env = make_agent("sac", env=Env())
    EnvironmentLoop(env, agent).run(120)
    assert agent.buffer.total_added == 120
    assert isinstance(env.step(np.zeros(2)), dm_env.TimeStep)
