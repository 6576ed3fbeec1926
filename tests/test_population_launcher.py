"""launchers.population end to end on tiny nav2d runs: member directories are ordinary runs, a
killed population resumes exactly (also with members at different steps), a member's checkpoint
continues standalone, and incompatible members are refused before anything is written."""

import json
import os

import pytest
import torch

from launchers import common, population, runs, train
from smerl_dmc import checkpoint

TINY = {"total_steps": "600", "checkpoint_every": "200", "log_every": "200",
        "r_sac_episodes": "2", "final_episodes": "2", "agent.learning_starts": "150",
        "agent.batch_size": "32"}
MEMBERS = (("smerl", 0, {"agent.r_sac": "-10.0"}), ("diayn", 1, {}), ("sac_k", 2, {}))


def _members(root, members=MEMBERS, **extra):
    return [{"workdir": str(root / f"{m}-s{s}"), "task": "nav2d", "method": m, "seed": s,
             "overrides": {**TINY, **o, **extra}} for m, s, o in members]


def _train(members, **kw):
    cfgs = population.member_configs(members)
    return population.train_population(cfgs, [m["workdir"] for m in members], progress=False,
                                       **kw)


def _policy(workdir):
    return checkpoint.load(runs.policy_checkpoint(workdir))


def _same_policy(a, b):
    pa, pb = _policy(a), _policy(b)
    for net in ("policy", "discriminator"):
        for k in pa[net]:
            assert torch.equal(pa[net][k], pb[net][k]), (a, b, net, k)


def _kill_after_checkpoint(members, index, steps, monkeypatch):
    """Trains the population until member ``index`` has written its checkpoint at ``steps``,
    then interrupts it there (as a kill would, before the other members' checkpoints)."""
    real = train.RunWriter.at_stop

    def at_stop(self):
        real(self)
        if self.loop.env_steps == steps and self.workdir == members[index]["workdir"]:
            raise KeyboardInterrupt

    monkeypatch.setattr(train.RunWriter, "at_stop", at_stop)
    with pytest.raises(KeyboardInterrupt):
        _train(members)
    monkeypatch.setattr(train.RunWriter, "at_stop", real)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("pop_ref")
    members = _members(root)
    results = _train(members)
    return root, members, results


def test_members_write_ordinary_run_directories(reference):
    _, members, results = reference
    for m in members:
        wd = m["workdir"]
        for name in ("config.json", "metrics.csv", "code.json", "final.json",
                     "checkpoints/latest.pt", "checkpoints/policy.pt"):
            assert os.path.exists(os.path.join(wd, name)), name
        final = results[wd]
        assert final["env_steps"] == 600 and len(final["latent_returns"]) == 5
        assert runs.load_run_config(wd).method == m["method"]
        state = checkpoint.load(runs.latest_checkpoint(wd))
        assert state["kind"] == train.TRAIN_STATE
        # a standalone training state: the member's Adam moments are in its optimizer state
        assert state["loop"]["agent"]["optimizer"]["state"]


def test_killed_population_resumes_exactly(reference, tmp_path, monkeypatch):
    """Killed right after member 0's checkpoint at step 400, before the others' (so member 0
    resumes at 400, the others at 200): the resumed population ends with the uninterrupted
    one's policies, bit for bit."""
    _, ref_members, _ = reference
    members = _members(tmp_path)
    _kill_after_checkpoint(members, 0, 400, monkeypatch)
    steps = [checkpoint.load(runs.latest_checkpoint(m["workdir"]))["loop"]["counters"]
             ["env_steps"] for m in members]
    assert steps == [400, 200, 200]
    _train(members)
    for m, r in zip(members, ref_members, strict=True):
        _same_policy(m["workdir"], r["workdir"])


def test_member_checkpoint_continues_standalone(reference, tmp_path, monkeypatch):
    """A population killed at step 400; one member then finishes alone with launchers.train:
    close to (float tolerance, not bitwise: other kernels) the population's own result."""
    _, ref_members, _ = reference
    members = _members(tmp_path, members=MEMBERS[:2])
    _kill_after_checkpoint(members, 1, 400, monkeypatch)
    wd = members[1]["workdir"]
    final = train.train(runs.load_run_config(wd), wd, resume=True, progress=False)
    assert final["env_steps"] == 600
    standalone, pooled = _policy(wd), _policy(ref_members[1]["workdir"])
    for k in standalone["policy"]:
        torch.testing.assert_close(standalone["policy"][k], pooled["policy"][k], rtol=1e-3,
                                   atol=1e-4)


def test_finished_members_are_not_retrained(reference):
    _, members, results = reference
    again = _train(members)
    for m in members:
        assert again[m["workdir"]]["wall_time"] == results[m["workdir"]]["wall_time"]


def test_incompatible_members_are_refused_before_writing(tmp_path):
    members = _members(tmp_path, members=(("sac", 0, {}), ("smerl", 1, {"agent.r_sac": "-9"})))
    with pytest.raises(common.UserError, match="cannot share a population"):
        _train(members)
    members = _members(tmp_path, members=(("rarl", 0, {}),))
    for key in ("agent.learning_starts", "agent.batch_size"):  # not RARL's fields
        del members[0]["overrides"][key]
    with pytest.raises(common.UserError, match="not a DiversityAgent"):
        _train(members)
    assert not os.listdir(tmp_path)


def test_groups_split_by_key_and_size():
    items = list("abcdefgh")
    keys = [1, 1, 1, 1, 1, 2, None, 2]
    assert population.groups(items, keys, 15) == [list("abcde"), ["f", "h"]]
    assert population.groups(items, keys, 2) == [["a", "b"], ["c", "d"], ["e"], ["f", "h"]]
    assert population.groups(items, keys, 3) == [["a", "b", "c"], ["d", "e"], ["f", "h"]]


def test_member_file_round_trip(tmp_path):
    path = str(tmp_path / "members.json")
    population.write_members(path, _members(tmp_path))
    assert population.read_members(path) == _members(tmp_path)
    with open(path, "w") as f:
        json.dump([{"task": "nav2d"}], f)
    with pytest.raises(common.UserError, match="no workdir"):
        population.read_members(path)


def test_sweep_trains_compatible_runs_as_one_population(tmp_path):
    """--trainer=population: the K=5 runs share one launchers.population process, the SAC
    runs (K=1) another; every run ends finished and sweep.json says so."""
    from launchers import backends, grid, sweep

    fixed = {k: v for k, v in TINY.items() if not k.startswith("agent.")}
    fixed["total_steps"] = "300"
    run_list = grid.expand([(["nav2d"], ["sac", "sac_k", "smerl"], ["agent.batch_size=32"])],
                           [0, 1], root=str(tmp_path), fixed=fixed, r_sac={"nav2d": -10.0})
    jobs = sweep._training_jobs(run_list, str(tmp_path), population_size=15)
    names = sorted(sorted(n) for _, n in jobs)
    assert names == [sorted(r.name for r in run_list if r.method == "sac"),
                     sorted(r.name for r in run_list if r.method != "sac")]
    result = sweep.run_grid(run_list, str(tmp_path), backends.LocalBackend(2),
                            on_phase=lambda *a: None, population_size=15)
    assert all(r["status"] == "trained" for r in result["runs"]), result["runs"]
    for run in run_list:
        assert runs.is_finished(run.workdir)
    logs = {r["log"] for r in result["runs"] if r["name"].split("-")[1] != "sac"}
    assert len(logs) == 1 and "population-" in logs.pop()
