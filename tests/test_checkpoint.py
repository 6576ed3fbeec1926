"""Checkpoints: atomic writes, safe loads, clear refusals, bit-identical resume."""

import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from test_agents_helpers import PointEnv

from agents import DiversityAgent, method_config
from smerl_dmc import checkpoint
from smerl_dmc.checkpoint import CheckpointError
from smerl_dmc.loop import EnvironmentLoop
from smerl_dmc.metrics import TIMING_KEYS

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
CFG = dict(hidden_sizes=(16, 16), batch_size=16, max_episode_steps=100, buffer_size=200,
           learning_starts=60, r_sac=-150.0)


def test_round_trip_of_nested_state_with_numpy(tmp_path):
    state = {"t": torch.arange(5.0), "a": np.arange(6, dtype=np.uint32).reshape(2, 3),
             "s": np.float64(2.5), "n": None, "l": [1, 2.0, "x", (True, b"\x00")],
             "empty": np.zeros((0, 3)), "strs": np.array(["1234567890123", "5"]),
             "big": 2 ** 100, "nested": {"g": torch.Generator().manual_seed(3).get_state()}}
    path = tmp_path / "sub" / "ckpt.pt"
    checkpoint.save(path, state)
    out = checkpoint.load(path)
    assert torch.equal(out["t"], state["t"])
    assert out["a"].dtype == np.uint32 and np.array_equal(out["a"], state["a"])
    assert out["s"] == 2.5 and isinstance(out["s"], np.float64)
    assert out["n"] is None and out["l"] == [1, 2.0, "x", (True, b"\x00")]
    assert out["empty"].shape == (0, 3) and list(out["strs"]) == ["1234567890123", "5"]
    assert out["big"] == 2 ** 100
    assert torch.equal(out["nested"]["g"], state["nested"]["g"])
    assert os.listdir(path.parent) == ["ckpt.pt"]  # no temporary file left behind


def test_a_files_bytes_depend_on_its_values_not_on_which_strings_are_shared(tmp_path):
    # One object used twice (an interned literal as a key and as a value, as in a training
    # process), against equal strings that are distinct objects (as when read from JSON).
    shared = "discriminator"
    distinct = "".join(["discri", "minator"])
    assert distinct == shared and distinct is not shared
    checkpoint.save(tmp_path / "a.pt", {shared: 1, "config": {"intrinsic": shared}})
    checkpoint.save(tmp_path / "b.pt", {shared: 1, "config": {"intrinsic": distinct}})
    assert (tmp_path / "a.pt").read_bytes() == (tmp_path / "b.pt").read_bytes()
    assert checkpoint.load(tmp_path / "a.pt") == {shared: 1, "config": {"intrinsic": shared}}


def test_failed_save_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    path = tmp_path / "ckpt.pt"
    checkpoint.save(path, {"x": 1})
    with pytest.raises(CheckpointError, match="object"):
        checkpoint.save(path, {"x": object()})
    assert checkpoint.load(path) == {"x": 1}
    assert os.listdir(tmp_path) == ["ckpt.pt"]


def test_corrupt_truncated_missing_and_foreign_files_are_refused(tmp_path):
    good = tmp_path / "good.pt"
    checkpoint.save(good, {"w": torch.randn(100)})
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:200])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(os.urandom(1000))
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, foreign)
    for path, message in ((truncated, "not a readable"), (garbage, "not a readable"),
                          (foreign, "not a smerl_dmc checkpoint"),
                          (tmp_path / "missing.pt", "no checkpoint file")):
        with pytest.raises(CheckpointError, match=message) as info:
            checkpoint.load(path)
        assert str(path) in str(info.value)


class _Evil:
    def __reduce__(self):
        return (Path.touch, (Path(os.environ["SMERL_EVIL_MARK"]),))


def test_arbitrary_objects_are_never_unpickled(tmp_path, monkeypatch):
    mark = tmp_path / "pwned"
    monkeypatch.setenv("SMERL_EVIL_MARK", str(mark))
    evil = tmp_path / "evil.pt"
    torch.save({"format": checkpoint.FORMAT, "version": checkpoint.VERSION,
                "state": {"x": _Evil()}}, evil)
    with pytest.raises(CheckpointError, match="never unpickled"):
        checkpoint.load(evil)
    plain_pickle = tmp_path / "plain.pkl"
    plain_pickle.write_bytes(pickle.dumps(_Evil(), protocol=2))
    with pytest.raises(CheckpointError):
        checkpoint.load(plain_pickle)
    assert not mark.exists()


def _make(seed=0, method="smerl", **overrides):
    env = PointEnv(start_noise=0.5, seed=seed)
    cfg = method_config(method, **{**CFG, **overrides})
    agent = DiversityAgent(env.observation_spec(), env.action_spec(), cfg, seed=seed)
    return EnvironmentLoop(env, agent)


def _params(agent):
    state = agent.state_dict()
    return {f"{net}.{k}": v for net in ("policy", "critic", "target_critic", "discriminator")
            for k, v in state[net].items()} | {"log_temperature": state["log_temperature"]}


def _strip_timing(rows):
    """Rows without wall-clock columns, values as repr (exact for floats, and NaN == NaN)."""
    return [{k: repr(v) for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


def test_agent_refuses_a_checkpoint_of_a_different_agent():
    state = _make().agent.state_dict()
    other = _make(hidden_sizes=(8, 8)).agent
    with pytest.raises(CheckpointError, match="hidden_sizes"):
        other.load_state_dict(state)
    with pytest.raises(CheckpointError, match="DiversityAgent"):
        other.load_state_dict({"kind": "something else"})
    with pytest.raises(CheckpointError, match="EnvironmentLoop"):
        _make().load_state_dict(state)


RESUME_SCRIPT = textwrap.dedent("""
    import sys
    sys.path[:0] = [{tests!r}, {repo!r}]
    import json, math
    import torch
    from test_checkpoint import _make, _strip_timing
    from smerl_dmc import checkpoint
    loop = _make(seed=7)
    loop.load_state_dict(checkpoint.load(sys.argv[1]))
    rows = loop.run(int(sys.argv[2]))
    checkpoint.save(sys.argv[3], {{"loop": loop.state_dict(), "rows": _strip_timing(rows)}})
""")


def test_resume_in_a_new_process_is_bit_identical(tmp_path):
    """N steps straight == N/2 steps, checkpoint, new process, load, N/2 steps: parameters,
    optimiser, replay buffer, RNG, environment and per-episode metrics all equal. N/2 falls
    mid-episode and after the replay buffer (200 transitions) has wrapped."""
    n = 560
    straight = _make(seed=7)
    rows_straight = straight.run(n)

    first = _make(seed=7)
    rows_first = first.run(n // 2)
    assert first._timestep is not None and first._timestep.mid()  # resume mid-episode
    assert first.agent.buffer.total_added > first.agent.buffer.capacity  # buffer wrapped
    ckpt = tmp_path / "half.pt"
    checkpoint.save(ckpt, first.state_dict())
    out = tmp_path / "final.pt"
    script = tmp_path / "resume.py"
    script.write_text(RESUME_SCRIPT.format(tests=str(TESTS), repo=str(REPO)))
    subprocess.run([sys.executable, str(script), str(ckpt), str(n - n // 2), str(out)],
                   check=True, timeout=300, cwd=tmp_path)
    result = checkpoint.load(out)
    resumed = _make(seed=7)
    resumed.load_state_dict(result["loop"])

    a, b = _params(straight.agent), _params(resumed.agent)
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    sa, sb = straight.agent.state_dict(), resumed.agent.state_dict()
    for key in ("data", "latent", "episode", "episode_return", "episode_complete"):
        assert torch.equal(sa["replay"][key], sb["replay"][key]), key
    for key in ("train", "latent", "eval"):
        assert torch.equal(sa["rng"][key], sb["rng"][key])
    opt_a, opt_b = sa["optimizer"]["state"], sb["optimizer"]["state"]
    for idx in opt_a:
        for key in opt_a[idx]:
            assert torch.equal(opt_a[idx][key], opt_b[idx][key])
    assert sa["counters"] == sb["counters"]
    env_a, env_b = straight.env.get_state(), resumed.env.get_state()
    assert all(np.array_equal(env_a[k], env_b[k]) for k in env_a)
    rows = _strip_timing(rows_straight)
    assert rows == _strip_timing(rows_first) + result["rows"]
    assert any(np.isfinite(r["critic_loss"]) for r in rows_straight)


def test_resume_with_the_nav2d_task_if_available(tmp_path):
    tasks = pytest.importorskip("tasks")
    try:
        env = tasks.load("nav2d", seed=3)
    except Exception as err:  # the task suite is not ready
        pytest.skip(f"tasks.load('nav2d') unavailable: {err}")

    def make():
        env = tasks.load("nav2d", seed=3)
        cfg = method_config("smerl", **CFG)
        return EnvironmentLoop(env, DiversityAgent(env.observation_spec(), env.action_spec(),
                                                   cfg, seed=3))

    del env
    straight = make()
    rows = _strip_timing(straight.run(330))
    first = make()
    rows_first = _strip_timing(first.run(150))
    checkpoint.save(tmp_path / "c.pt", first.state_dict())
    second = make()
    second.load_state_dict(checkpoint.load(tmp_path / "c.pt"))
    rows_second = _strip_timing(second.run(180))
    assert rows == rows_first + rows_second
    a, b = _params(straight.agent), _params(second.agent)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_policy_state_dict_round_trip_and_refusals(tmp_path):
    trained = _make(seed=1)
    trained.run(150)
    agent = trained.agent
    path = tmp_path / "policy.pt"
    checkpoint.save(path, agent.policy_state_dict())
    state = checkpoint.load(path)
    assert set(state) == {"kind", "config", "observation_size", "action_size", "policy",
                          "discriminator"}  # no buffer, no optimizer
    fresh = _make(seed=2).agent
    fresh.load_policy_state_dict(state)
    obs = np.random.default_rng(0).normal(size=(7, 2)).astype(np.float32)
    z = np.arange(7) % 5
    np.testing.assert_array_equal(fresh.act(obs, z), agent.act(obs, z))
    np.testing.assert_array_equal(fresh.discriminator_log_prob(obs, z),
                                  agent.discriminator_log_prob(obs, z))
    with pytest.raises(CheckpointError, match="policy"):
        fresh.load_policy_state_dict(agent.state_dict())
    with pytest.raises(CheckpointError, match="num_latents"):
        _make(num_latents=3).agent.load_policy_state_dict(state)
