"""The Figure-5 table: SMERL's rank and probability of improvement per (task, condition) cell."""

import json
import math
import pathlib

import numpy as np
import pytest

from launchers import common
from launchers import figure5 as launcher
from smerl_dmc import figure5

REPORT = pathlib.Path(__file__).resolve().parents[1] / "results" / "cheetah_goal_dm" / "report"
DM_CONDITIONS = ("obstacle", "force_sustained", "motor")


def test_rank_counts_ties_half_and_one_is_the_largest():
    assert figure5.rank_of([1.0, 2.0, 3.0], 2) == 1.0
    assert figure5.rank_of([1.0, 2.0, 3.0], 0) == 3.0
    assert figure5.rank_of([3.0, 1.0, 3.0], 0) == 1.5
    assert figure5.rank_of([5.0, 5.0, 5.0, 5.0], 3) == 2.5


def test_the_rank_interval_resamples_runs():
    # the first group's every run is above every run of the others: rank 1 in every resample
    sep = figure5.level_mean_rank([[10, 11, 12], [0, 1, 2], [-5, -4, -3]], 0, reps=500)
    assert sep["point"] == 1.0 and sep["ci95"] == [1.0, 1.0]
    # overlapping groups: the interval spans ranks
    mix = figure5.level_mean_rank([[0, 10, 20], [9, 10, 11]], 0, reps=500)
    assert mix["ci95"][0] == 1.0 and mix["ci95"][1] == 2.0
    # a group with one run has no interval
    one = figure5.level_mean_rank([[1.0], [0.0, 2.0]], 0, reps=100)
    assert one["point"] == 1.5 and all(math.isnan(x) for x in one["ci95"])


def test_a_cell_reads_the_reports_numbers():
    agg = json.loads((REPORT / "aggregate_cheetah_goal_obstacle.json").read_text())
    c = figure5.cell(agg, "smerl", reps=500)
    smerl = [g for g in agg["groups"] if g["id"] == "smerl"][0]
    assert c["mean_rank"] == smerl["mean_rank"] and c["methods"] == len(agg["groups"])
    assert c["seeds"] == [0, 1, 2] and c["levels"] == len(agg["levels"])
    assert c["gate_never_opened"] == 1 and c["gated_runs"] == 3
    poi = {p["y"]: p for p in agg["rliable"]["probability_of_improvement"] if p["x"] == "smerl"}
    assert {e["over"] for e in c["improvement"]} == set(poi)
    for e in c["improvement"]:
        assert e["point"] == poi[e["over"]]["point"] and e["ci95"] == poi[e["over"]]["ci95"]
        assert e["p"] == poi[e["over"]]["permutation"]["p"]
    means = [np.mean(g["level_mean"]["per_seed"]) for g in agg["groups"]]
    k = [g["id"] for g in agg["groups"]].index("smerl")
    assert c["level_mean_rank"]["point"] == 1 + sum(m > means[k] for m in means)
    lo, hi = c["level_mean_rank"]["ci95"]
    assert 1 <= lo <= c["level_mean_rank"]["point"] <= hi <= len(means)
    with pytest.raises(ValueError, match="no 'domino' runs"):
        figure5.cell(agg, "domino")


def test_the_table_has_every_cell_and_says_which_are_not_run(tmp_path):
    cells = launcher.make([str(REPORT)], str(tmp_path / "out"), conditions=DM_CONDITIONS,
                          reps=200)
    assert set(cells) == {("cheetah_goal", c) for c in DM_CONDITIONS}
    text = (tmp_path / "out" / "figure5.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| ") and "---" not in line]
    assert len(rows) == 1 + 9  # the header, three tasks × three conditions
    assert sum("not run" in r for r in rows) == 6
    assert "| cheetah_goal | obstacle | 3 | 2.50 of 6 |" in text
    assert "P(SMERL > SAC+DIAYN)" in text and "1 of 3 |" in text
    saved = json.loads((tmp_path / "out" / "figure5.json").read_text())
    assert len(saved["cells"]) == 3 and saved["reps"] == 200


def test_bad_inputs_are_refused_in_one_line(tmp_path):
    with pytest.raises(common.UserError, match="is not a directory"):
        launcher.make([str(tmp_path / "missing")], str(tmp_path / "out"))
    with pytest.raises(common.UserError, match="is in two reports"):
        launcher.make([str(REPORT), str(REPORT)], str(tmp_path / "out"),
                      conditions=DM_CONDITIONS)
    with pytest.raises(common.UserError, match="none of --reports holds"):
        launcher.make([str(REPORT)], str(tmp_path / "out"), conditions=("force_constant",))
    with pytest.raises(common.UserError, match="out of range"):
        launcher.make([str(REPORT)], str(tmp_path / "out"), reps=0)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "aggregate_cheetah_goal_obstacle.json").write_text('{"groups": []}')
    with pytest.raises(common.UserError, match="not a condition's aggregate with smerl runs"):
        launcher.make([str(bad)], str(tmp_path / "out"))


def test_the_command_line_writes_the_table_and_refuses_missing_flags(tmp_path):
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "-m", "launchers.figure5"]
    proc = subprocess.run(cmd, cwd=root, capture_output=True, text=True)
    assert proc.returncode == 2 and "--reports and --out are required" in proc.stderr
    proc = subprocess.run(cmd + [f"--reports={REPORT}", f"--out={tmp_path}",
                                 "--conditions=obstacle", "--tasks=cheetah_goal",
                                 "--bootstrap_reps=100"],
                          cwd=root, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "| cheetah_goal | obstacle | 3 |" in proc.stdout
    assert "1 of 1 cells" in proc.stderr and (tmp_path / "figure5.md").exists()


def test_a_cell_of_one_run_per_method_has_no_intervals():
    def group(gid, x):
        return {"id": gid, "label": gid, "seeds": [0], "mean_rank": 1.0,
                "level_mean": {"per_seed": [x], "mean": x, "ci95": None}, "gate": [],
                "gate_never_opened": []}

    agg = {"levels": [0, 1], "groups": [group("smerl", 2.0), group("sac", 1.0)],
           "rliable": {"probability_of_improvement": [
               {"x": "smerl", "y": "sac", "point": 1.0, "ci95": None,
                "permutation": {"p": 1.0, "exact": True}}]}}
    c = figure5.cell(agg, "smerl", reps=100)
    assert c["level_mean_rank"]["point"] == 1.0
    assert all(math.isnan(x) for x in c["level_mean_rank"]["ci95"] + c["level_mean"]["ci95"]
               + c["improvement"][0]["ci95"])
    row = [r for r in figure5.markdown({("hopper_velocity", "motor"): c}).splitlines()
           if r.startswith("| hopper_velocity | motor")][0]
    assert row == "| hopper_velocity | motor | 1 | 1.00 of 2 | 1.0 | 1.00 (1.00) | - |"
