"""launchers.collect: finished runs' small artefacts are copied (metrics compressed), unfinished
runs and training checkpoints are not, and the report reads the collected directory."""

import gzip
import json
import os

import pytest

from launchers import collect, common
from smerl_dmc import report


def _run(root, name, finished=True):
    wd = root / name
    (wd / "checkpoints").mkdir(parents=True)
    (wd / "eval").mkdir()
    (wd / "tb").mkdir()
    (wd / "config.json").write_text(json.dumps({"task": "nav2d", "method": "sac", "seed": 0,
                                                 "agent": {}}))
    (wd / "metrics.csv").write_text("row,episode,env_steps,task_return,latent,gate_open\n"
                                    "episode,1,100,-7.5,0,0\n")
    (wd / "checkpoints" / "latest.pt").write_bytes(b"replay buffer")
    (wd / "checkpoints" / "policy.pt").write_bytes(b"weights")
    (wd / "tb" / "events").write_bytes(b"tb")
    (wd / "eval" / "barrier_plus.json").write_text(json.dumps(
        {"levels": [0.0], "per_level": [], "reported_return": [-7.0]}))
    if finished:
        (wd / "final.json").write_text(json.dumps({"env_steps": 100, "latent_returns": [-7.0]}))
    return wd


def test_collect_copies_what_a_result_needs_and_nothing_else(tmp_path):
    root = tmp_path / "runs"
    _run(root, "sac-s0")
    _run(root, "sac-s1", finished=False)
    (root / "r_sac.json").write_text('{"r_sac": -7.7}')
    (root / "logs").mkdir()
    (root / "logs" / "sac-s0.log").write_text("log")
    (root / "logs" / "sac-s1.log").write_text("half a log")  # unfinished: not collected
    out = tmp_path / "results"
    got = collect.collect(str(root), str(out))
    assert got["finished"] == ["sac-s0"] and got["unfinished"] == ["sac-s1"]
    files = sorted(os.path.relpath(os.path.join(d, f), out)
                   for d, _, fs in os.walk(out) for f in fs)
    assert files == ["logs/sac-s0.log", "r_sac.json", "sac-s0/checkpoints/policy.pt",
                     "sac-s0/config.json", "sac-s0/eval/barrier_plus.json",
                     "sac-s0/final.json", "sac-s0/metrics.csv.gz"]
    with gzip.open(out / "sac-s0" / "metrics.csv.gz", "rt") as f:
        assert f.read() == (root / "sac-s0" / "metrics.csv").read_text()
    # collecting again writes nothing; the report reads the compressed metrics
    assert collect.collect(str(root), str(out))["written"] == 0
    run = report.load_run(str(out / "sac-s0"))
    assert run["training"]["latents"][0]["mean_return"] == -7.5
    with pytest.raises(common.UserError, match="differ"):
        collect.collect(str(root), str(root))


def test_a_collected_run_put_back_into_a_root_is_collected_as_it_is(tmp_path):
    """A grid continued beside runs collected before (their metrics already compressed) collects
    them again: the compressed metrics are copied byte for byte, nothing is named incomplete."""
    first = tmp_path / "first"
    _run(first, "sac-s0")
    results = tmp_path / "results"
    collect.collect(str(first), str(results))
    root = tmp_path / "runs"  # a new root seeded with the collected run
    root.mkdir()
    os.rename(results / "sac-s0", root / "sac-s0")
    assert not (root / "sac-s0" / "metrics.csv").exists()
    out = tmp_path / "again"
    got = collect.collect(str(root), str(out))
    assert got["finished"] == ["sac-s0"] and got["incomplete"] == {}
    assert (out / "sac-s0" / "metrics.csv.gz").read_bytes() == \
        (root / "sac-s0" / "metrics.csv.gz").read_bytes()
    # a run with neither metrics file is still incomplete
    (root / "sac-s0" / "metrics.csv.gz").unlink()
    got = collect.collect(str(root), str(tmp_path / "third"))
    assert "metrics.csv is missing" in got["incomplete"]["sac-s0"]
