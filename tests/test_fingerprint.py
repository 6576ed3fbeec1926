"""The golden fingerprint: short runs of every method on nav2d and cheetah_goal give exactly the
metrics, final returns, policy weights and evaluations recorded in tests/golden_fingerprint.json
(benchmarks/fingerprint.py). A change that must change a number re-records it in its own commit
(``python -m benchmarks.fingerprint --write``) and says which number changed and why.

Bits are reproducible on one CPU model only: the golden holds one entry per CPU signature it was
recorded on. On a CPU it has no entry for, the test says so in one line (a warning) and compares
with the golden re-recorded from its code commit on this CPU; it never passes without comparing.
"""

import json
import warnings

import pytest

from benchmarks import fingerprint
from smerl_dmc import cpu


@pytest.mark.slow
def test_short_runs_match_the_golden_fingerprint(tmp_path):
    golden = fingerprint.load_golden()
    expected, source = fingerprint.expected_runs(golden, cpu.signature(), log=warnings.warn)
    current = fingerprint.fingerprint(str(tmp_path))
    assert fingerprint.compare(expected, current) == [], f"against the {source}"


def test_compare_names_each_changed_part():
    run = {"metrics": "a", "final": "b", "policy": "c", "eval": "d", "readable": {}}
    changed = {**run, "policy": "x"}
    assert fingerprint.compare({"r": run}, {"r": run}) == []
    assert fingerprint.compare({"r": run}, {"r": changed}) == [
        "r: policy differs (golden {}, now {})"]
    assert fingerprint.compare({"r": run}, {}) == ["r: missing now"]


def test_the_golden_names_its_code_commit_and_cpus():
    golden = fingerprint.load_golden()
    assert len(golden["code_commit"]) == 40
    assert golden["entries"], "the golden holds at least one CPU's runs"
    for entry in golden["entries"]:
        assert set(entry["cpu"]) == {"model", "isa", "machine"}
        assert set(entry["runs"]) == {f"{t}/{m}" for t in fingerprint.TASKS
                                      for m in fingerprint.METHODS}


def test_a_cpu_without_an_entry_re_records_from_the_code_commit(tmp_path, monkeypatch):
    """Another CPU's entry is never used: the runs come from fingerprinting code_commit here,
    and the one line says which CPUs the golden was recorded on."""
    here = cpu.signature()
    other = {**here, "model": "Some Other CPU", "isa": ["avx512f"]}
    golden = {"code_commit": "a" * 40, "entries": [{"cpu": other, "runs": {"r": "theirs"}}]}
    calls, lines = [], []
    monkeypatch.setattr(fingerprint, "CACHE", str(tmp_path))

    def fake_commit(commit):
        calls.append(commit)
        return {"r": "mine"}

    monkeypatch.setattr(fingerprint, "fingerprint_commit", fake_commit)
    runs, source = fingerprint.expected_runs(golden, here, log=lines.append)
    assert runs == {"r": "mine"} and calls == ["a" * 40]
    assert len(lines) == 1 and "Some Other CPU" in lines[0] and cpu.describe(here) in lines[0]
    assert "re-recorded" in source
    runs, _ = fingerprint.expected_runs(golden, here, log=lines.append)  # cached
    assert runs == {"r": "mine"} and calls == ["a" * 40]
    # this CPU's own entry is used as it is
    golden["entries"].append({"cpu": here, "runs": {"r": "recorded here"}})
    assert fingerprint.expected_runs(golden, here, log=lines.append)[0] == {"r": "recorded here"}


def test_the_cpu_signature_reads_model_and_isa(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse4_2 avx fma avx2\n"
                    "processor\t: 1\nmodel name\t: AMD EPYC\nflags\t\t: fpu\n")
    sig = cpu.signature(str(info))
    assert sig["model"] == "AMD EPYC" and sig["isa"] == ["sse4_2", "avx", "fma", "avx2"]
    assert not cpu.has_native_bf16(sig)
    assert cpu.has_native_bf16({**sig, "isa": ["avx512f", "avx512_bf16"]})
    assert json.loads(json.dumps(sig)) == sig  # recordable as it is
