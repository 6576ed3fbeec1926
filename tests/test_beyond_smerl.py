"""The options beyond SMERL (docs/beyond_smerl.md): a Lagrange multiplier per latent, one
temperature per latent, an online R* from latent 0; each a config of the one DiversityAgent,
each also in a population."""

import math

import numpy as np
import pytest
import torch
from test_agents_helpers import PointEnv

from agents import DiversityAgent, method_config
from agents.config import needs_r_sac
from agents.population import Population
from smerl_dmc.loop import EnvironmentLoop

BASE = dict(hidden_sizes=(32, 32), batch_size=64, max_episode_steps=100, buffer_episodes=20,
            learning_starts=100, eps_fraction=0.05)


def _agent(method="smerl", seed=0, steps=0, **overrides):
    env = PointEnv()
    agent = DiversityAgent(env.observation_spec(), env.action_spec(),
                           method_config(method, **{**BASE, **overrides}), seed=seed)
    if steps:
        EnvironmentLoop(env, agent).run(steps)
    return agent


def _end_episode(agent, latent, task_return):
    """Feeds the agent's constraint one finished episode of ``latent``; its summary fields."""
    agent.constraint_state, summary = agent.constraint.end_episode(agent.constraint_state,
                                                                   latent, task_return)
    agent.refresh_coefficients()
    return summary


def test_lagrange_multiplier_rises_below_and_fades_above_the_threshold():
    agent = _agent("smerl_lagrange", r_sac=-10.0, dual_lr=0.1, dual_window=1)  # R̂: last only
    thr, eps = agent.threshold, 0.05 * 10.0
    assert thr == pytest.approx(-10.5)
    assert agent.coefficients["gate_always"] and agent.coefficients["threshold"] == -math.inf
    s = _end_episode(agent, 2, thr - 0.5 * eps)        # half an eps short: += 0.1 * 0.5
    assert s["multiplier"] == pytest.approx(0.05)
    _end_episode(agent, 2, thr - 30 * eps)             # far short: the step is clipped at 1
    assert agent.multipliers[2] == pytest.approx(0.15)
    assert float(agent.coefficients["latent_weight"][2]) == pytest.approx(1 / 1.15)
    assert agent.multipliers[:2] == [0.0, 0.0]         # other latents untouched
    _end_episode(agent, 2, thr + 10 * eps)             # above: down by at most 0.1, never < 0
    _end_episode(agent, 2, thr + 10 * eps)
    assert agent.multipliers[2] == 0.0
    assert float(agent.coefficients["latent_weight"][2]) == 1.0


def test_lagrange_weights_the_intrinsic_reward_of_each_transition_by_its_latent():
    agent = _agent("smerl_lagrange", r_sac=-10.0, steps=400)
    batch = agent.buffer.sample(64, torch.Generator().manual_seed(0))
    agent.multipliers = [0.0] * 5
    _, plain, gate = agent.training_reward(batch)
    assert torch.all(gate == 1.0)                      # the multiplier replaces the gate
    agent.multipliers = [0.0, 1.0, 3.0, 0.0, 9.0]
    reward, weighted, _ = agent.training_reward(batch)
    w = torch.tensor([1.0, 0.5, 0.25, 1.0, 0.1])[batch.latent]
    torch.testing.assert_close(weighted, plain * w)
    torch.testing.assert_close(reward, batch.reward + plain * w)


def test_latent_temperature_learns_one_coefficient_per_latent_from_its_own_transitions():
    agent = _agent("smerl", r_sac=-10.0, latent_temperature=True, steps=400)
    assert agent.log_temperature.shape == (5,)
    batch = agent.buffer.sample(64, torch.Generator().manual_seed(0))
    batch = batch._replace(latent=torch.full_like(batch.latent, 3))  # latent 3 only
    before = agent.log_temperature.detach().clone()
    agent.sgd_step(batch, torch.randn(2, 64, 2, generator=torch.Generator().manual_seed(1)))
    grad = agent.log_temperature.grad
    assert grad[3] != 0 and torch.all(grad[[0, 1, 2, 4]] == 0)
    assert agent.log_temperature.detach()[3] != before[3]  # (the others move by momentum)


def test_latent_temperature_episode_rows_carry_their_latents_own_coefficient():
    agent = _agent("smerl", r_sac=-10.0, latent_temperature=True, learning_starts=10**6)
    values = [0.1, 0.2, 0.3, 0.4, 0.5]                 # no update runs: they stay put
    with torch.no_grad():
        agent.log_temperature.copy_(torch.log(torch.tensor(values)))
    rows = EnvironmentLoop(PointEnv(), agent).run(1000)
    assert len({r["latent"] for r in rows}) > 1
    for row in rows:
        assert row["latent_temperature"] == pytest.approx(values[row["latent"]])
    plain = EnvironmentLoop(PointEnv(), _agent("smerl", r_sac=-10.0)).run(200)
    assert plain and all("latent_temperature" not in r for r in plain)


def test_online_r_star_comes_from_latent_0_which_gets_no_intrinsic_reward():
    agent = _agent("smerl", online_r_star=True, r_star_window=2)
    assert not needs_r_sac(agent.config.to_dict())
    assert agent.threshold == math.inf                 # shut until latent 0 has a return
    assert agent.coefficients["latent_weight"].tolist() == [0.0, 1.0, 1.0, 1.0, 1.0]
    _end_episode(agent, 3, -5.0)                       # other latents do not define R*
    assert agent.r_star is None
    _end_episode(agent, 0, -10.0)
    _end_episode(agent, 0, -12.0)
    _end_episode(agent, 0, -14.0)                      # window 2: mean of -12, -14
    assert agent.r_star == pytest.approx(-13.0)
    assert agent.threshold == pytest.approx(-13.0 - 0.05 * 13.0)
    assert float(agent.coefficients["threshold"]) == pytest.approx(agent.threshold)


def test_lagrange_with_online_r_star_waits_for_r_star():
    agent = _agent("smerl_lagrange", online_r_star=True)
    assert agent.coefficients["latent_weight"].tolist() == [0.0] * 5
    _end_episode(agent, 1, -50.0)                      # no R*: no multiplier update
    assert agent.multipliers == [0.0] * 5
    _end_episode(agent, 0, -10.0)
    assert agent.coefficients["latent_weight"].tolist() == [0.0, 1.0, 1.0, 1.0, 1.0]
    _end_episode(agent, 1, -50.0)
    assert agent.multipliers[1] > 0


def test_options_need_a_gated_preset_and_latent_0():
    with pytest.raises(ValueError, match="gate"):
        method_config("sac_diayn", lagrange=True)
    with pytest.raises(ValueError, match="num_latents"):
        method_config("smerl", online_r_star=True, num_latents=1)
    with pytest.raises(ValueError, match="dual_lr"):
        method_config("smerl_lagrange", r_sac=-1.0, dual_lr=0.0)


def test_constraint_state_survives_a_checkpoint():
    agent = _agent("smerl_lagrange", online_r_star=True, steps=0)
    for z, r in ((0, -10.0), (1, -30.0), (2, -11.0), (0, -9.0)):
        _end_episode(agent, z, r)
    copy = _agent("smerl_lagrange", online_r_star=True, steps=0)
    copy.load_state_dict(agent.state_dict())
    assert copy.multipliers == agent.multipliers and copy.r_star == agent.r_star
    assert copy.threshold == agent.threshold
    for key, value in agent.coefficients.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(copy.coefficients[key], value), key
        else:
            assert copy.coefficients[key] == value, key


@pytest.mark.parametrize("options", [
    dict(lagrange=True), dict(online_r_star=True), dict(latent_temperature=True)])
def test_population_member_equals_standalone_with_each_option(options):
    """A population mixing plain SMERL with an option (or, for the temperature, only option
    members: its shape differs) updates each member as its standalone twin does."""
    plain = {} if options.get("latent_temperature") else None
    specs = [("smerl", 0, {**options, "r_sac": -300.0}), ("smerl", 1, {**options,
                                                                        "r_sac": -300.0})]
    if plain is None:
        specs.append(("smerl", 2, {"r_sac": -300.0}))
    members = [_agent(m, s, 400, **o) for m, s, o in specs]
    twins = [_agent(m, s, 400, **o) for m, s, o in specs]
    if options.get("lagrange"):  # distinct weights per latent
        for a in (members[0], twins[0]):
            a.multipliers = [0.0, 1.0, 3.0, 0.0, 9.0]
    pop = Population(members)
    g = torch.Generator().manual_seed(5)
    batches = [a.buffer.sample(64, g) for a in members]
    noise = [torch.randn((2, 64, 2), generator=g) for _ in members]
    from smerl_dmc.replay import Batch
    stacked = Batch(*(torch.stack(f) for f in zip(*batches, strict=True)))
    stats = pop.sgd_step(stacked, torch.stack(noise), torch.ones(len(members)))
    for i, twin in enumerate(twins):
        np.testing.assert_allclose(stats[i].numpy(), twin.sgd_step(batches[i], noise[i]).numpy(),
                                   equal_nan=True, rtol=2e-4, atol=2e-6)
        for a, b in zip(members[i].nets.parameters(), twin.nets.parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=2e-4, atol=2e-6)


def test_a_run_saved_before_the_options_existed_still_resumes(tmp_path):
    """config.json written by code without the new agent fields: the same command (with its
    overrides) is still the same config, and the old policy still loads."""
    import json

    from launchers import common, configs, runs, train

    config = configs.get_config("nav2d", "smerl")
    config = common.apply_overrides(config, {"agent.r_sac": "-7.5", "total_steps": "600"})
    saved = runs.config_to_json(config)
    for key in ("lagrange", "dual_lr", "dual_window", "latent_temperature", "online_r_star",
                "r_star_window"):
        del saved["agent"][key]
    wd = tmp_path / "smerl-s0"
    wd.mkdir()
    (wd / "config.json").write_text(json.dumps(saved))
    again = train.run_config(str(wd), "nav2d", "smerl", 0,
                             {"agent.r_sac": "-7.5", "total_steps": "600"})
    assert runs.config_to_json(again) == runs.completed(saved)
    assert not again.agent.lagrange


def test_the_training_analysis_reads_each_latents_temperature(tmp_path, monkeypatch):
    """benchmarks/beyond_smerl.py: a run whose episode rows carry ``latent_temperature`` gets
    each latent's last value in its table; a run without the column gets none."""
    import csv
    import json

    from benchmarks import beyond_smerl

    def run_dir(name, temps):
        wd = tmp_path / name
        wd.mkdir()
        (wd / "config.json").write_text(json.dumps({
            "method": "smerl", "seed": 0, "total_steps": 400,
            "agent": {"num_latents": 2, "latent_temperature": temps is not None}}))
        (wd / "final.json").write_text(json.dumps({
            "threshold": -10.0, "latent_returns": [-9.0, -12.0],
            "stochastic_returns": [-9.5, -12.5]}))
        keys = ["row", "episode", "env_steps", "latent", "task_return"]
        keys += ["latent_temperature"] if temps is not None else []
        with open(wd / "metrics.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(keys)
            for i in range(4):
                w.writerow(["episode", i, 100 * (i + 1), i % 2, -9.0 - 3 * (i % 2)]
                           + ([temps[i]] if temps is not None else []))
        return beyond_smerl.load(str(wd))

    table = beyond_smerl.summary([run_dir("a", [0.5, 0.25, 0.4, 0.2])])
    (row,) = table["smerl+latent_temperature"]
    assert row["temperatures"] == [0.4, 0.2]
    assert row["within"] == 1
    assert math.isnan(row["late_met"][0]) and row["late_met"][1] == 0.0  # last 20%: step 400
    assert "last temperature" in beyond_smerl.markdown(table)
    plain = beyond_smerl.summary([run_dir("b", None)])
    assert plain["smerl"][0]["temperatures"] == [None, None]
    assert "last temperature" not in beyond_smerl.markdown(plain)
    out = tmp_path / "out"                             # the command: globs, comma separated
    monkeypatch.setattr("sys.argv", ["beyond_smerl", "--runs", f"{tmp_path}/a*,{tmp_path}/b",
                                     "--out", str(out)])
    beyond_smerl.main()
    both = json.loads((out / "training.json").read_text())
    assert sorted(both) == ["smerl", "smerl+latent_temperature"]


def _variant_record(seed, returns, **agent):
    """A run record of one condition ``a`` (``returns``: reported return per level)."""
    levels = [0.0, 0.5, 1.0]
    agent = {"gate": True, "r_sac": -10.0, "eps_fraction": 0.1, "latent_temperature": False,
             "online_r_star": False, **agent}
    name = "smerl" + "".join(f"-{k}" for k, v in agent.items() if v is True and k != "gate")
    return {
        "workdir": f"/runs/{name}-s{seed}", "label": f"{name}-s{seed}", "task": "t",
        "method": "smerl", "method_label": "SMERL", "featured": True, "seed": seed,
        "config": {"task": "t", "method": "smerl", "seed": seed, "agent": agent},
        "evals": {"a": {"levels": levels, "reported_return": [float(x) for x in returns]}},
        "alpha": None, "eps_fraction": 0.1, "r_sac": -10.0, "paths": None, "recordings": [],
        "final": None, "training": None,
    }


def test_against_smerl_takes_the_run_as_the_unit_with_permutation_p_and_no_one_run_interval(
        monkeypatch):
    """benchmarks/beyond_smerl.py --against: P(variant > SMERL) compares runs' level-means (not
    runs × levels), beside the exact permutation p; a group of one run prints its value alone,
    and the small-sample coverage is stated."""
    from benchmarks import beyond_smerl
    from launchers import report as launcher_report

    records = [_variant_record(s, [s + 1] * 3) for s in range(3)]           # 1, 2, 3
    # one run that wins two of three levels but whose level-mean (−3.3) is the lowest
    records.append(_variant_record(0, [10, -30, 10], latent_temperature=True))
    records += [_variant_record(s, [s + 4] * 3, online_r_star=True) for s in range(3)]
    by_dir = {r["workdir"]: r for r in records}
    monkeypatch.setattr(launcher_report, "load_run", lambda d: by_dir[d])
    text = beyond_smerl.against(list(by_dir), "smerl", reps=200)
    rows = {line.split(" | ")[1]: line for line in text.splitlines() if line.startswith("| a |")}
    one = rows["SMERL (latent_temperature=True, online_r_star=False)"]
    # every (variant run, SMERL run) pair of level-means is lost: P = 0, and no interval
    assert one == ("| a | SMERL (latent_temperature=True, online_r_star=False) | 1 vs 3 | "
                   "0.000 | -5.3 | 0.250 (exact, 4 relabellings) |")
    three = rows["SMERL (latent_temperature=False, online_r_star=True)"]
    assert three == ("| a | SMERL (latent_temperature=False, online_r_star=True) | 3 vs 3 | "
                     "1.000 [1.000, 1.000] | 3.0 | 0.100 (exact, 20 relabellings) |")
    assert "nan" not in text
    assert "the run as the unit" in text and "resamples of whole runs" in text
    assert "1 − 2·0.5^3 = 75%, not 95%" in text and "intervals need ≥ 2 runs" in text
    assert "smallest possible two-sided p is 0.10" in text
    assert "stratified" not in text and "runs × levels" not in text
