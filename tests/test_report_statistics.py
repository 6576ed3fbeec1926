"""Report statistics whose unit is the run (seed), and SMERL's gate health.

Run records are synthetic dicts (no run directories, no training) except where a test reads a
committed run or a metrics.csv it writes."""

import glob
import itertools
import json
import math
import os

import numpy as np
import pytest

from smerl_dmc import report

LEVELS = [0.0, 0.5, 1.0]
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def record(method, seed, returns, *, featured=None, gated=None, training=None, task="t"):
    """A run record: ``returns`` is {condition: [reported return per level]}."""
    gated = method == "smerl" if gated is None else gated
    return {
        "workdir": f"/runs/{method}-s{seed}", "label": f"{method}-s{seed}", "task": task,
        "method": method, "seed": seed, "alpha": None, "eps_fraction": 0.1, "r_sac": -10.0,
        "config": {"task": task, "method": method, "seed": seed,
                   "agent": {"gate": gated, "r_sac": -10.0, "eps_fraction": 0.1}},
        "evals": {c: {"levels": LEVELS, "reported_return": list(map(float, r)),
                      "per_level": [{"level": lv, "latents": [0], "select_means": [float(x)],
                                     "selected_latent": 0, "reported_return": float(x)}
                                    for lv, x in zip(LEVELS, r, strict=True)]}
                  for c, r in returns.items()},
        "paths": None, "recordings": [], "final": None, "training": training,
        "featured": method == "smerl" if featured is None else featured,
    }


def health(over_all, over_last=None):
    return {"threshold": -11.0, "episodes": 100, "episodes_last": 20, "over_all": over_all,
            "over_last": over_all if over_last is None else over_last,
            "opened": over_all > 0}


# ------------------------------------------------------------------ permutation test
def test_permutation_p_of_a_known_three_against_three_example():
    # fully separated: only the observed labelling and its swap reach |Δ| = 3 of 20
    t = report.permutation_test([4.0, 5.0, 6.0], [1.0, 2.0, 3.0])
    assert t == {"diff": 3.0, "p": 0.1, "exact": True, "relabellings": 20, "min_p": 0.1}
    # by hand: x = {1, 2, 6}, y = {3, 4, 5}: Δ = 3 − 4 = −1; |Δ| ≥ 1 in 14 of 20 relabellings
    x, y = [1.0, 2.0, 6.0], [3.0, 4.0, 5.0]
    pooled = x + y
    by_hand = [abs(np.mean([pooled[i] for i in c])
                   - np.mean([pooled[i] for i in range(6) if i not in c])) >= 1 - 1e-12
               for c in itertools.combinations(range(6), 3)]
    assert sum(by_hand) == 14
    t = report.permutation_test(x, y)
    assert t["p"] == pytest.approx(0.7) and t["diff"] == pytest.approx(-1.0) and t["exact"]
    # the same as scipy's exact two-sided permutation test of the difference of means
    from scipy import stats
    ref = stats.permutation_test((x, y), lambda a, b: np.mean(a) - np.mean(b),
                                 permutation_type="independent", n_resamples=np.inf,
                                 alternative="two-sided")
    assert t["p"] == pytest.approx(ref.pvalue)
    # unequal sizes: no swap symmetry, the smallest p is 1 / C(5, 2)
    t = report.permutation_test([10.0, 11.0], [1.0, 2.0, 3.0])
    assert t["relabellings"] == 10 and t["min_p"] == pytest.approx(0.1) and t["p"] == 0.1


def test_permutation_test_draws_fixed_seed_relabellings_when_there_are_too_many():
    rng = np.random.default_rng(1)
    x, y = rng.normal(0.5, 1, 10), rng.normal(0, 1, 10)  # C(20, 10) = 184756 relabellings
    t = report.permutation_test(x, y)
    assert not t["exact"] and t["relabellings"] == 10_000 and t["min_p"] == 1 / 10_001
    assert report.permutation_test(x, y) == t  # a fixed seed: reproducible
    exact = report.permutation_test(x, y, max_exact=math.comb(20, 10))
    assert exact["exact"] and abs(t["p"] - exact["p"]) < 0.02


# ------------------------------------------------------------------ rliable, runs as runs
def condition_runs():
    """SMERL, SAC and SAC-K, three runs each, on conditions a and b."""
    smerl = {"a": [[10, 20, 30], [11, 21, 31], [12, 22, 32]], "b": [[5, 5, 5], [0, 0, 0],
                                                                    [9, 9, 9]]}
    sac = {"a": [[0, 0, 0], [1, 1, 1], [2, 2, 2]], "b": [[1, 1, 1], [2, 2, 2], [3, 3, 3]]}
    sac_k = {"a": [[11, 0, 0], [9, 25, 1], [0, 0, 40]], "b": [[4, 4, 4], [6, 6, 6], [8, 8, 8]]}
    return [record(m, s, {c: rows[c][s] for c in rows})
            for m, rows in (("smerl", smerl), ("sac", sac), ("sac_k", sac_k)) for s in range(3)]


def test_rliable_score_matrix_is_runs_by_one_condition_of_level_means():
    from rliable import library as rly
    from rliable import metrics

    agg = report.aggregate(condition_runs(), "t", "a")
    stats = report.rliable_statistics(agg, reps=300, seed=3)
    # one row per run, one column per condition: each run's level-mean, not runs × levels
    np.testing.assert_allclose(stats["scores"]["smerl"], [[20.0], [21.0], [22.0]])
    np.testing.assert_allclose(stats["scores"]["sac_k"], [[11 / 3], [35 / 3], [40 / 3]])
    assert {k: v.shape for k, v in stats["scores"].items()} == {g: (3, 1) for g in agg}
    # P(SMERL > SAC-K) over (SMERL run, SAC-K run) pairs of level-means: every pair wins
    assert stats["poi"][("smerl", "sac_k")][0] == 1.0
    # the numbers are rliable's own, on that matrix, with the same resamples
    np.random.seed(3)
    point, ci = rly.get_interval_estimates(
        {"x": [stats["scores"]["smerl"], stats["scores"]["sac"]]},
        lambda x, y: np.array([metrics.probability_of_improvement(x, y)]), reps=300)
    assert stats["poi"][("smerl", "sac")] == pytest.approx(
        (point["x"][0], ci["x"][0, 0], ci["x"][1, 0]))
    # IQM of three level-means (scipy trims none of three): their mean
    assert stats["iqm"]["smerl"][0] == pytest.approx(21.0)
    # the permutation p beside it: 3 vs 3 fully separated level-means
    assert stats["permutation"][("smerl", "sac_k")]["p"] == pytest.approx(0.1)
    # reproducible, and numpy's global generator is left as it was
    state = np.random.get_state()[1].copy()
    assert report.rliable_statistics(agg, reps=300, seed=3)["iqm"] == stats["iqm"]
    np.testing.assert_array_equal(np.random.get_state()[1], state)


def test_over_the_conditions_the_matrix_is_runs_by_conditions_and_resamples_whole_runs():
    from rliable import library as rly
    from rliable import metrics

    # SMERL's runs trade one condition for the other: each run's mean over conditions is 0.5
    # after normalisation, so any resample of whole runs has IQM 0.5; resampling runs per
    # condition (rliable's stratified bootstrap) mixes runs and spreads it
    runs = [record("smerl", 0, {"a": [0] * 3, "b": [10] * 3}),
            record("smerl", 1, {"a": [10] * 3, "b": [0] * 3}),
            record("sac", 0, {"a": [5] * 3, "b": [5] * 3}),
            record("sac", 1, {"a": [5] * 3, "b": [5] * 3})]
    cross = report.condition_statistics(runs, "t", ["a", "b"], reps=200)
    assert cross["scores"]["smerl"].shape == (2, 2)  # runs × conditions
    np.testing.assert_allclose(cross["scores"]["smerl"], [[0.0, 1.0], [1.0, 0.0]])
    np.testing.assert_allclose(cross["scores"]["sac"], [[0.5, 0.5], [0.5, 0.5]])
    assert cross["iqm"]["smerl"] == (0.5, 0.5, 0.5)
    np.random.seed(0)
    _, stratified = rly.get_interval_estimates(
        {"x": cross["scores"]["smerl"]}, lambda s: np.array([metrics.aggregate_iqm(s)]),
        reps=200)
    assert stratified["x"][0, 0] < 0.5 < stratified["x"][1, 0]
    assert cross["poi"][("smerl", "sac")][0] == pytest.approx(
        metrics.probability_of_improvement(cross["scores"]["smerl"], cross["scores"]["sac"]))
    assert cross["permutation"][("smerl", "sac")]["p"] == 1.0  # equal mean scores
    # with one condition there is nothing to aggregate over
    assert report.condition_statistics(runs, "t", ["a"], reps=20) is None


# ------------------------------------------------------------------ intervals at small n
def test_small_sample_intervals_state_their_coverage():
    assert report.minmax_coverage(3) == pytest.approx(0.75)
    assert report.minmax_coverage(2) == pytest.approx(0.5)
    assert [report.bootstrap_ci_is_range(n) for n in (1, 2, 3, 4)] == [False, True, True, False]
    assert report.bootstrap_ci([1.0, 4.0, 2.0]) == (1.0, 4.0)  # a 3-run CI is [min, max]
    agg = report.aggregate(condition_runs(), "t", "a")
    text = report.robustness_table(agg, "t", "a") + report.aggregate_tables(
        agg, "t", "a", report.rliable_statistics(agg, reps=50))
    assert "1 − 2·0.5^3 = 75%, not 95%" in text
    assert "smallest possible two-sided p is 0.10" in text
    row = next(line for line in text.splitlines() if line.startswith("| smerl | sac |"))
    assert row.endswith("| 0.100 (exact, 20 relabellings) |")


def test_the_smallest_p_sentence_follows_the_seed_counts():
    runs = condition_runs()[:6] + [record("sac_k", 0, {"a": [1, 1, 1]})]  # 3 vs 1
    agg = report.aggregate(runs, "t", "a")
    text = report.aggregate_tables(agg, "t", "a", report.rliable_statistics(agg, reps=50))
    assert "With 3 vs 3 runs there are C(6, 3) = 20 relabellings" in text
    assert "With 3 vs 1 runs there are C(4, 3) = 4 relabellings" in text
    assert "smallest possible two-sided p is 0.25" in text


def test_a_group_of_one_run_prints_no_interval(tmp_path):
    runs = [record("smerl", 0, {"a": [-11.1, -11.1, -11.1]}),
            record("sac", 0, {"a": [-20.0, -21.0, -22.0]}),
            record("sac", 1, {"a": [-30.0, -31.0, -32.0]})]
    agg = report.aggregate(runs, "t", "a")
    stats = report.rliable_statistics(agg, reps=50)
    table = report.robustness_table(agg, "t", "a")
    text = table + report.aggregate_tables(agg, "t", "a", stats)
    assert "[-11.1, -11.1]" not in text and "| 0 | -25.0 [-30.0, -20.0] | -11.1 |" in table
    assert "| smerl | 1 | -11.1 | 1.00 |" in text  # level-mean, the value alone
    assert "intervals need ≥ 2 runs" in text
    assert np.isnan(stats["iqm"]["smerl"][1]) and not np.isnan(stats["iqm"]["sac"][1])
    data = report.aggregate_json(agg, stats)
    by_id = {g["id"]: g for g in data["groups"]}
    assert by_id["smerl"]["level_mean"]["ci95"] is None and by_id["smerl"]["iqm"]["ci95"] is None
    assert by_id["sac"]["level_mean"]["ci95"] is not None
    assert data["rliable"]["probability_of_improvement"][0]["ci95"] is None
    json.dumps(data)  # no NaN left to write
    written = report.make_report(runs, str(tmp_path / "out"), reps=20)
    assert "[-11.1, -11.1]" not in open(written["md"][0]).read()


# ------------------------------------------------------------------ gate health
def write_metrics(path, returns, thresholds=None):
    rows = ["row,episode,env_steps,task_return,latent,gate_open"
            + (",threshold" if thresholds is not None else "")]
    for i, ret in enumerate(returns):
        extra = f",{thresholds[i]}" if thresholds is not None else ""
        rows.append(f"episode,{i + 1},{(i + 1) * 100},{ret},{i % 2},0{extra}")
    rows.append("interval,,1000,,,,")
    path.write_text("\n".join(rows) + "\n")


def test_gate_health_counts_episodes_at_or_above_the_threshold(tmp_path):
    # ten episodes every 100 steps: the last 20% are episodes 9 and 10
    write_metrics(tmp_path / "m.csv", [-20, -11, -12, -10, -5, -30, -30, -30, -11, -40])
    s = report.training_summary(str(tmp_path / "m.csv"), threshold=-11.0)
    assert s["gate"] == {"threshold": -11.0, "episodes": 10, "episodes_last": 2,
                         "over_all": 0.4, "over_last": 0.5, "opened": True}
    write_metrics(tmp_path / "shut.csv", [-20.0, -12.0] * 5)
    shut = report.training_summary(str(tmp_path / "shut.csv"), threshold=-11.0)["gate"]
    assert shut["over_all"] == shut["over_last"] == 0.0 and not shut["opened"]
    # a threshold that moves (online R*) is read per episode
    write_metrics(tmp_path / "moving.csv", [-5.0] * 10, thresholds=["inf"] * 5 + [-6.0] * 5)
    moving = report.training_summary(str(tmp_path / "moving.csv"))["gate"]
    assert moving["over_all"] == 0.5 and moving["over_last"] == 1.0
    assert report.training_summary(str(tmp_path / "shut.csv"))["gate"] is None  # no threshold
    # the run's threshold: final.json's, else R_SAC − ε|R_SAC|; none for an ungated run
    cfg = {"agent": {"gate": True, "r_sac": -10.0, "eps_fraction": 0.1}}
    assert report.run_threshold(cfg) == pytest.approx(-11.0)
    assert report.run_threshold(cfg, {"threshold": -12.5}) == -12.5
    assert report.run_threshold({"agent": {"gate": False, "r_sac": -10.0}}) is None


def test_a_run_whose_gate_never_opened_is_marked_in_tables_and_legends():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ret = {"a": [1, 2, 3], "b": [1, 1, 1]}
    runs = [record("smerl", 0, ret, training={"gate": health(0.3, 0.6), "latents": {}}),
            record("smerl", 1, ret, training={"gate": health(0.0), "latents": {}}),
            record("sac", 0, ret, training={"gate": health(0.0), "latents": {}}),  # ungated
            record("sac", 1, ret)]
    assert [report.gate_never_opened(r) for r in runs] == [False, True, False, False]
    mark = "gate never opened (trained as SAC-K)"
    agg = report.aggregate(runs, "t", "a")
    assert agg["smerl"]["never_opened"] == [1]
    stats = report.rliable_statistics(agg, reps=20)
    tables = report.aggregate_tables(agg, "t", "a", stats)
    assert f"| smerl (n=2; seed 1: {mark}) |" in report.robustness_table(agg, "t", "a")
    assert f"| smerl (seed 1: {mark}) | 2 |" in tables  # level-mean and IQM tables
    assert f"| smerl (seed 1: {mark}) | sac |" in tables  # P(X > Y) with p
    assert "| smerl | 0 | smerl-s0 | 2.0 | 60% / 30% |  |" in tables  # per run: gate health
    assert f"| smerl | 1 | smerl-s1 | 2.0 | 0% / 0% | {mark} |" in tables
    assert "| sac | 0 | sac-s0 | 2.0 | — |  |" in tables
    np.testing.assert_allclose(agg["smerl"]["mean"], [1, 2, 3])  # it stays in the means
    summary = report.run_summary_table(runs)
    assert f"| smerl-s1 ({mark}) | — | 0% / 0% |" in summary
    assert "| smerl-s0 | — | 60% / 30% |" in summary
    cross = report.condition_statistics(runs, "t", ["a", "b"], reps=20)
    assert f"| smerl (seed 1: {mark}) | 2 × 2 |" in report.condition_tables(cross, "t")
    fig, ax = plt.subplots()
    report._curves(ax, agg)
    labels = ax.get_legend_handles_labels()[1]
    plt.close(fig)
    assert f"smerl (n=2; seed 1: {mark})" in labels


def test_robustness_curves_draw_each_run_thin_beside_the_bold_mean():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [record("smerl", s, {"a": [s, s + 1, s + 2]}) for s in range(3)]
    runs += [record("sac", s, {"a": [-s, -s, -s]}) for s in range(2)]
    agg = report.aggregate(runs, "t", "a")
    fig, ax = plt.subplots()
    report._curves(ax, agg)
    drawn = [line for line in ax.get_lines() if len(line.get_xdata())]
    plt.close(fig)
    assert len(drawn) == 2 + 5  # a mean per group and a curve per run
    means = [line for line in drawn if not line.get_label().startswith("_")]
    thin = [line for line in drawn if line.get_label().startswith("_")]
    assert len(means) == 2 and len(thin) == 5
    assert min(m.get_linewidth() for m in means) > max(t.get_linewidth() for t in thin)
    runs_drawn = sorted(tuple(t.get_ydata()) for t in thin)
    assert runs_drawn == sorted(tuple(map(float, r["evals"]["a"]["reported_return"]))
                                for r in runs)


@pytest.mark.parametrize("grid, robot, shut, threshold", [
    ("cheetah_goal_dm", "dm", 2, -46.229),   # dm_control's cheetah: seed 2's best episode -60.3
    ("cheetah_goal", "gym", 1, -113.133),    # Gym's half_cheetah: seed 1 never reached it
])
def test_the_committed_cheetah_run_whose_gate_never_opened_is_found(grid, robot, shut,
                                                                    threshold):
    """The committed cheetah_goal SMERL grids (200k steps, alpha 10, eps 0.1 |R_SAC|): the run
    whose best training episode stayed below the threshold is found as gate-never-opened, and
    the other seeds opened the gate."""
    found = {}
    for cfg_path in sorted(glob.glob(os.path.join(REPO, "results", grid, "smerl-s*",
                                                  "config.json"))):
        cfg = json.load(open(cfg_path))
        if cfg.get("task") == "cheetah_goal" and cfg.get("method") == "smerl" \
                and cfg.get("total_steps") == 200_000 and not cfg["agent"].get("lagrange") \
                and cfg["agent"].get("alpha") == 10.0 and cfg["agent"].get("eps_fraction") == 0.1 \
                and (cfg.get("env") or {}).get("robot", "dm") == robot:
            found[cfg["seed"]] = os.path.dirname(cfg_path)
    if shut not in found:
        pytest.skip(f"the committed {grid} SMERL runs are not in this checkout")
    runs = {s: report.load_run(d) for s, d in found.items() if s in (0, 1, 2)}
    assert report.gate_never_opened(runs[shut])
    assert runs[shut]["training"]["gate"]["over_all"] == 0.0
    assert runs[shut]["training"]["gate"]["threshold"] == pytest.approx(threshold, abs=1e-3)
    for seed, run in runs.items():
        if seed != shut:
            assert not report.gate_never_opened(run) and run["training"]["gate"]["over_all"] > 0


def test_each_methods_training_episode_length_is_reported_beside_its_results(tmp_path):
    """The mean training-episode length (last 20% of env steps, weighted over latents) per run
    and per method: a 20-step sprint leaves a window opening at step 10 half an episode."""
    rows = ["row,episode,env_steps,episode_length,task_return,latent,gate_open"]
    lengths = [500, 500, 500, 500, 500, 500, 500, 500, 20, 40]  # the last 20%: 20 and 40
    steps = 0
    for i, n in enumerate(lengths):
        steps += 100
        rows.append(f"episode,{i + 1},{steps},{n},-10,{i % 2},0")
    (tmp_path / "m.csv").write_text("\n".join(rows) + "\n")
    training = report.training_summary(str(tmp_path / "m.csv"))
    assert {z: t["mean_length"] for z, t in training["latents"].items()} == {0: 20.0, 1: 40.0}
    fast = record("sac", 0, {"c": [1.0] * len(LEVELS)}, training=training)
    slow = record("sac", 1, {"c": [1.0] * len(LEVELS)},
                  training={"latents": {0: {"episodes": 3, "mean_return": -1.0,
                                            "gate_open_fraction": None, "mean_length": 500.0}}})
    assert report.mean_episode_length(fast) == 30.0
    table = report.episode_length_table([fast, slow])
    assert "| 265.0 | sac-s0 30, sac-s1 500 |" in table
    assert "| len |" in report.run_summary_table([fast]) and "| 20 |" in report.run_summary_table(
        [fast])
    assert report.episode_length_table([record("sac", 0, {"c": [1.0] * len(LEVELS)})]) == ""
