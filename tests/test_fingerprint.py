"""The golden fingerprint: short runs of every method on nav2d and cheetah_goal give exactly the
metrics, final returns, policy weights and evaluations recorded in tests/golden_fingerprint.json
(benchmarks/fingerprint.py). A change that must change a number re-records it in its own commit
(``python -m benchmarks.fingerprint --write``) and says which number changed and why."""

import json

import pytest

from benchmarks import fingerprint


@pytest.mark.slow
def test_short_runs_match_the_golden_fingerprint(tmp_path):
    with open(fingerprint.GOLDEN) as f:
        golden = json.load(f)
    current = fingerprint.fingerprint(str(tmp_path))
    assert fingerprint.compare(golden, current) == []


def test_compare_names_each_changed_part():
    run = {"metrics": "a", "final": "b", "policy": "c", "eval": "d", "readable": {}}
    changed = {**run, "policy": "x"}
    assert fingerprint.compare({"r": run}, {"r": run}) == []
    assert fingerprint.compare({"r": run}, {"r": changed}) == [
        "r: policy differs (golden {}, now {})"]
    assert fingerprint.compare({"r": run}, {}) == ["r: missing now"]
