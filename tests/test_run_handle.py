"""``runs.Run``: a run directory whose config.json is read and checked once, and what a worker
process receives (it reads no config.json of its own)."""

import json
import pickle

import numpy as np
import pytest
from test_launchers import TINY, launch

from launchers import common, runs


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    wd = str(tmp_path_factory.mktemp("runs") / "sac-s0")
    launch("train", "--task=nav2d", "--method=sac", "--seed=0", f"--workdir={wd}", config=TINY)
    return wd


def test_a_pickled_run_builds_envs_and_loads_its_policy_without_reading_config_json(
        finished, tmp_path):
    run = runs.Run.open(finished)
    assert (run.config.task, run.config.method, run.config.seed) == ("nav2d", "sac", 0)
    blob = pickle.dumps(run.env_factory("wall"))
    policy_blob = pickle.dumps(run.policy)
    path = runs.config_path(finished)
    saved = open(path).read()
    try:
        with open(path, "w") as f:
            f.write("{not json")  # a worker that read it now would fail
        make_env = pickle.loads(blob)
        agent = pickle.loads(policy_blob)()
        env = make_env(0.5, 3)
        obs = agent.flatten(env.reset().observation)[None]
        action = agent.act(obs, np.zeros(1, dtype=np.int64))
        assert action.shape == (1, *env.action_spec().shape)
    finally:
        with open(path, "w") as f:
            f.write(saved)
    # the worker's agent is the parent's: the same actions
    parent = run.policy()
    assert np.array_equal(parent.act(obs, np.zeros(1, dtype=np.int64)), action)


def test_open_refuses_a_bad_config_once_in_one_line(finished, tmp_path):
    import shutil

    wd = tmp_path / "edited"
    shutil.copytree(finished, wd)
    cfg = json.load(open(wd / "config.json"))
    json.dump({**cfg, "method": "smerl"}, open(wd / "config.json", "w"))
    with pytest.raises(common.UserError, match="is not a smerl agent"):
        runs.Run.open(str(wd))
    assert repr(runs.Run.open(finished)).endswith(": nav2d/sac/s0)")
