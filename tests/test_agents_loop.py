"""EnvironmentLoop and the per-episode metrics (smerl_dmc.loop, smerl_dmc.metrics)."""

import math

import numpy as np
import pytest
from test_agents_helpers import PointEnv

from agents import DiversityAgent, method_config
from smerl_dmc.loop import EnvironmentLoop
from smerl_dmc.metrics import TIMING_KEYS, CsvLogger, MeanAccumulator

CFG = dict(hidden_sizes=(16, 16), batch_size=16, max_episode_steps=100, buffer_episodes=5,
           learning_starts=100, threshold=-200.0)


def _loop(seed=0, config=(), **kw):
    env = PointEnv(start_noise=0.2, seed=seed)
    agent = DiversityAgent(env.observation_spec(), env.action_spec(),
                           method_config("smerl", **{**CFG, **dict(config)}), seed=seed)
    return EnvironmentLoop(env, agent, **kw)


def _canon(rows):
    return [{k: repr(v) for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


def test_run_in_pieces_equals_run_at_once():
    whole = _loop().run(333)
    loop = _loop()
    pieces = loop.run(50) + loop.run(171) + loop.run(112)
    assert _canon(whole) == _canon(pieces)
    assert loop.env_steps == 333 and loop.agent.env_steps == 333


def test_episode_rows_carry_the_metrics(tmp_path):
    logger = CsvLogger(tmp_path / "metrics.csv")
    seen = []
    loop = _loop(on_episode=lambda row: (seen.append(row), logger.write(row)),
                 config={"learning_starts": 150})
    rows = loop.run(420)
    assert rows == seen and len(rows) >= 4
    assert [r["episode"] for r in rows] == list(range(1, len(rows) + 1))
    assert sum(r["episode_length"] for r in rows) == rows[-1]["env_steps"]
    first, last = rows[0], rows[-1]
    assert first["updates"] == 0 and math.isnan(first["critic_loss"])  # before learning starts
    assert last["updates"] == last["episode_length"]
    for key in ("critic_loss", "actor_loss", "temperature_loss", "temperature",
                "discriminator_loss", "discriminator_accuracy", "intrinsic_return",
                "episode_discriminator_accuracy", "gate_fraction", "steps_per_second"):
        assert math.isfinite(last[key]), key
    for r in rows:
        assert r["gate_open"] == (r["task_return"] >= -200.0)
        assert 0 <= r["latent"] < 5
        assert r["steps_per_second"] > 0
    # the agent's own return bookkeeping agrees with the loop's
    written = logger.rows()
    assert len(written) == len(rows)
    np.testing.assert_allclose([float(w["task_return"]) for w in written],
                               [r["task_return"] for r in rows])
    assert set(rows[0]) <= set(logger.fieldnames)


def test_csv_logger_widens_header_and_truncates(tmp_path):
    path = tmp_path / "m.csv"
    log = CsvLogger(path)
    log.write({"env_steps": 10, "a": 1.5})
    log.write({"env_steps": 20, "a": 2.5, "b": True})
    log.write({"env_steps": 30, "a": float("nan")})
    again = CsvLogger(path)  # reopening continues with the same header
    assert again.fieldnames == ["env_steps", "a", "b"]
    rows = again.rows()
    assert [r["b"] for r in rows] == ["", "1", ""] and rows[2]["a"] == "nan"
    again.truncate("env_steps", 20)
    assert [r["env_steps"] for r in again.rows()] == ["10", "20"]


def test_mean_accumulator_ignores_nan():
    acc = MeanAccumulator()
    acc.add({"x": 1.0, "y": float("nan")})
    acc.add({"x": 3.0, "y": 2.0})
    assert acc.means(("z",)) == {"x": 2.0, "y": 2.0, "z": pytest.approx(float("nan"),
                                                                            nan_ok=True)}


def test_state_dict_needs_an_environment_state():
    class NoState(PointEnv):
        get_state = None

    env = NoState()
    agent = DiversityAgent(env.observation_spec(), env.action_spec(),
                           method_config("sac", **CFG), seed=0)
    loop = EnvironmentLoop(env, agent)
    loop.run(5)
    with pytest.raises(TypeError, match="get_state"):
        loop.state_dict()
