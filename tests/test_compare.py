"""Pairwise comparisons over runs (smerl_dmc/comparison.py, launchers.compare): the numbers are
the runs' level-means and statistics of them, the gate's failures are counted with an exact
binomial interval, and the conditional rows leave out exactly the runs whose gate never opened."""

import json
import os

import numpy as np
import pytest

from launchers import common
from launchers import compare as compare_launcher
from launchers import report as report_launcher
from smerl_dmc import comparison

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DM_GRID = os.path.join(ROOT, "results", "cheetah_goal_dm")


def test_p_greater_counts_pairs_of_runs_and_ties_half():
    assert comparison.prob_greater([3, 4], [1, 2]) == 1.0
    assert comparison.prob_greater([1, 2], [3, 4]) == 0.0
    # pairs (1,1) tie, (1,2) lose, (3,1) win, (3,2) win
    assert comparison.prob_greater([1, 3], [1, 2]) == pytest.approx((0.5 + 0 + 1 + 1) / 4)


def test_a_comparison_of_separated_runs():
    x, y = [10.0, 11.0, 12.0], [1.0, 2.0, 3.0]
    c = comparison.compare(x, y, reps=2000)
    assert c["diff"] == pytest.approx(9.0)
    assert c["p_greater"] == 1.0
    lo, hi = c["diff_ci"]
    # a resampled difference lies between the extremes: min(x) - max(y) ... max(x) - min(y)
    assert 7.0 <= lo <= 9.0 <= hi <= 11.0
    assert c["p_greater_ci"] == (1.0, 1.0)
    assert c["permutation"]["exact"] and c["permutation"]["p"] == pytest.approx(0.1)


def test_one_run_on_a_side_has_no_interval():
    c = comparison.compare([1.0], [0.0, 2.0], reps=100)
    assert all(np.isnan(v) for v in c["diff_ci"] + c["p_greater_ci"])
    with pytest.raises(ValueError):
        comparison.compare([], [1.0])


def test_holm_adjusts_step_down_and_keeps_the_order():
    # sorted 0.01, 0.02, 0.04, 0.5 -> x4, x3, x2, x1 = 0.04, 0.06, 0.08, 0.5
    assert comparison.holm([0.04, 0.5, 0.01, 0.02]) == pytest.approx([0.08, 0.5, 0.04, 0.06])
    # monotone: a larger p never gets a smaller adjusted p; capped at 1
    assert comparison.holm([0.03, 0.02, 0.9]) == pytest.approx([0.06, 0.06, 0.9])
    assert comparison.holm([0.6, 0.7]) == pytest.approx([1.0, 1.0])


def test_clopper_pearson_at_its_closed_forms():
    # k = 0: [0, 1 - (alpha/2)^(1/n)]; k = n: [(alpha/2)^(1/n), 1]
    for n in (3, 10):
        assert comparison.clopper_pearson(0, n) == pytest.approx((0.0, 1 - 0.025 ** (1 / n)))
        assert comparison.clopper_pearson(n, n) == pytest.approx((0.025 ** (1 / n), 1.0))
    lo, hi = comparison.clopper_pearson(1, 10)
    assert 0 < lo < 0.1 < hi < 0.5
    with pytest.raises(ValueError):
        comparison.clopper_pearson(4, 3)


def _level_mean(run):
    with open(os.path.join(DM_GRID, run, "eval", "obstacle.json")) as f:
        return float(np.mean(json.load(f)["reported_return"]))


def test_the_committed_dm_grid_compared(tmp_path):
    """On the committed dm cheetah grid, whose SMERL seed 2 never opened its gate: the scores
    are each run's level-mean read from its eval JSON, the gate row says 1 of 3, and the
    conditional rows are the comparisons without that run."""
    dirs = report_launcher.expand_runs([os.path.join(DM_GRID, "*-s*")])
    result = compare_launcher.make(dirs, str(tmp_path / "out"), reps=200,
                                   pairs=[("smerl", "sac"), ("sac_diayn", "sac")],
                                   conditions=["obstacle"])
    pc = result["per_condition"]["obstacle"]
    smerl = [_level_mean(f"smerl-s{s}") for s in range(3)]
    sac = [_level_mean(f"sac-s{s}") for s in range(3)]
    np.testing.assert_allclose(pc["scores"]["smerl"]["scores"], smerl)
    first = pc["pairs"][0]
    assert (first["x"], first["y"]) == ("smerl", "sac")
    assert first["diff"] == pytest.approx(np.mean(smerl) - np.mean(sac))
    ps = [e["permutation"]["p"] for e in pc["pairs"]]
    assert [e["holm_p"] for e in pc["pairs"]] == pytest.approx(comparison.holm(ps))
    assert all("holm_p" not in e for e in pc["conditional"])
    gate = result["gate"]["smerl"]
    assert gate["never_opened"] == [2] and gate["runs"] == [0, 1, 2]
    assert gate["ci"] == pytest.approx(comparison.clopper_pearson(1, 3))
    # only the pair with a gated side is repeated, without seed 2
    assert [(e["x"], e["y"]) for e in pc["conditional"]] == [("smerl", "sac")]
    assert pc["conditional"][0]["n_x"] == 2
    assert pc["conditional"][0]["mean_x"] == pytest.approx(np.mean(smerl[:2]))
    out = tmp_path / "out"
    assert sorted(os.listdir(out)) == ["compare.json", "compare.md",
                                       "compare_cheetah_goal_obstacle.png"]
    saved = json.loads((out / "compare.json").read_text())
    assert saved["gate"]["smerl"]["never_opened"] == [2]
    text = (out / "compare.md").read_text()
    assert "1 of 3 (seeds: 2)" in text and "Conditional on the gate having opened" in text


def test_what_compare_refuses(tmp_path):
    with pytest.raises(common.UserError, match="is not X:Y"):
        compare_launcher.parse_pairs(["smerl-sac"])
    dirs = [os.path.join(DM_GRID, "smerl-s0"), os.path.join(DM_GRID, "sac-s0")]
    with pytest.raises(common.UserError, match="no run of domino"):
        compare_launcher.make(dirs, str(tmp_path / "o"), pairs=[("domino", "sac")], reps=10)
    nav = os.path.join(ROOT, "results", "nav2d_paper", "smerl-s0")
    with pytest.raises(common.UserError, match="of one task at a time"):
        compare_launcher.make(dirs + [nav], str(tmp_path / "o"), reps=10)
    with pytest.raises(common.UserError, match="--conditions: no run was evaluated on wall"):
        compare_launcher.make(dirs, str(tmp_path / "o"), conditions=["wall"], reps=10)
