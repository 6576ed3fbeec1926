"""Report: from synthetic run directories, PNGs and tables exist, numbers equal the inputs.

Run records are loaded as launchers.report loads them (``shown``: with the registry's labels,
styles and order, the conditions' axis labels and the task's geometry), except where a test
checks smerl_dmc.report's own defaults."""

import json
import os

import numpy as np
import pytest

from launchers import common, configs, methods
from launchers import report as launchers_report
from smerl_dmc import report

shown = launchers_report.load_run

LEVELS = [0.0, 0.1, 0.2]


def write_run(root, name, *, task, method, seed, reported, select_means, alpha=10.0, eps=0.1,
              perturbation="obstacle", paths=None, agent=None, config=None):
    wd = os.path.join(root, name)
    os.makedirs(os.path.join(wd, "eval"))
    with open(os.path.join(wd, "config.json"), "w") as f:
        json.dump({"task": task, "method": method, "seed": seed, **(config or {}),
                   "agent": {"alpha": alpha, "eps_fraction": eps, **(agent or {})}}, f)
    per_level = []
    for lv, rep, means in zip(LEVELS, reported, select_means, strict=True):
        per_level.append({"level": lv, "latents": list(range(len(means))),
                          "select_means": means, "selected_latent": int(np.argmax(means)),
                          "reported_return": rep})
    ev = {"levels": LEVELS, "per_level": per_level, "reported_return": list(reported),
          "selected_latent": [p["selected_latent"] for p in per_level],
          "unperturbed_select_means": select_means[0]}
    with open(os.path.join(wd, "eval", f"{perturbation}.json"), "w") as f:
        json.dump(ev, f)
    if paths is not None:
        os.makedirs(os.path.join(wd, "recordings"))
        np.savez(os.path.join(wd, "recordings", "x.paths.npz"),
                 **{f"latent_{k}": v for k, v in paths.items()})
    return wd


@pytest.fixture
def runs(tmp_path):
    rng = np.random.default_rng(0)
    dirs = []
    for method in ("sac", "smerl"):
        for seed in range(3):
            rep = (rng.normal(size=3) * 10 - (0 if method == "smerl" else 20)).round(3).tolist()
            k = 1 if method == "sac" else 5
            means = rng.normal(size=(3, k)).round(3).tolist()
            paths = {z: rng.normal(size=(10, 3)) for z in range(k)} if seed == 0 else None
            dirs.append(write_run(tmp_path / "runs", f"nav2d-{method}-s{seed}", task="nav2d",
                                  method=method, seed=seed, reported=rep, select_means=means,
                                  paths=paths, perturbation="wall"))
    for alpha in (0.5, 1.0):  # sweep points beside the three seeds of alpha = 10
        dirs.append(write_run(tmp_path / "runs", f"nav2d-smerl-a{alpha}", task="nav2d",
                              method="smerl", seed=0, reported=[1.0, 2.0, 3.0],
                              select_means=[[0.0] * 5] * 3, alpha=alpha, perturbation="wall"))
    return [shown(d) for d in dirs]


def test_tables_equal_input_means_and_figures_exist(runs, tmp_path):
    out = tmp_path / "report"
    written = report.make_report(runs, str(out), reps=50)
    for p in written["png"]:
        assert os.path.getsize(p) > 1000, p
    names = {os.path.basename(p) for p in written["png"]}
    assert {"robustness_nav2d_wall.png", "suboptimality_nav2d_wall.png",
            "sensitivity_nav2d_wall_alpha.png", "paths_nav2d_nav2d-smerl-s0.png",
            "paths_nav2d_nav2d-sac-s0.png"} <= names
    text = open(out / "report.md").read()
    lines = text.splitlines()
    head = next(line for line in lines if line.startswith("| level |"))
    columns = [c.strip() for c in head.strip("|").split("|")]
    assert columns == ["level", "SAC (1 Policy) (n=3)", "SMERL (α=0.5) (n=1)",
                       "SMERL (α=1) (n=1)", "SMERL (α=10) (n=3)"]
    rows = lines[lines.index(head) + 2:lines.index(head) + 5]
    agg = report.aggregate(runs, "nav2d", "wall")
    sac = np.array([r["evals"]["wall"]["reported_return"] for r in runs if r["method"] == "sac"])
    smerl = np.array([r["evals"]["wall"]["reported_return"] for r in runs
                      if r["method"] == "smerl" and r["alpha"] == 10.0])
    assert len(smerl) == 3
    np.testing.assert_allclose(agg["sac"]["mean"], sac.mean(0))
    np.testing.assert_allclose(agg["smerl[agent.alpha=10]"]["mean"], smerl.mean(0))
    for j, line in enumerate(rows):
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert float(cells[1].split()[0]) == pytest.approx(sac[:, j].mean(), abs=0.05)
        assert float(cells[2].split()[0]) == pytest.approx([1.0, 2.0, 3.0][j], abs=0.05)
        assert float(cells[4].split()[0]) == pytest.approx(smerl[:, j].mean(), abs=0.05)


def test_latent_table_marks_selected_latent(runs):
    run = next(r for r in runs if r["method"] == "smerl")
    table = report.latent_table(run, "wall")
    for pl in run["evals"]["wall"]["per_level"]:
        z = pl["selected_latent"]
        assert f"**{pl['select_means'][z]:.1f}**" in table


def test_std_band_is_population_std_and_ci_brackets_mean(runs):
    agg = report.aggregate(runs, "nav2d", "wall")["sac"]
    np.testing.assert_allclose(agg["std"], agg["per_seed"].std(axis=0, ddof=0))
    assert np.all(agg["ci_lo"] <= agg["mean"] + 1e-9) and np.all(agg["mean"] <= agg["ci_hi"] + 1e-9)


def test_suboptimality_points(runs):
    xs, ys = report.suboptimality_points(runs, "nav2d", "wall")
    assert len(xs) == len(ys) > 0 and np.all(xs >= 0)


def test_not_a_run_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a run directory"):
        report.load_run(str(tmp_path))


def test_force_conditions_and_old_force_files_are_labelled_and_loaded(tmp_path):
    """New runs evaluate force in both modes (eval/force_pulse.json, eval/force_sustained.json);
    older run directories hold eval/force.json: all load, keyed by file stem, and read well."""
    root = tmp_path / "runs"
    new = write_run(root, "cheetah-smerl-s0", task="cheetah_goal", method="smerl", seed=0,
                    reported=[1.0, 2.0, 3.0], select_means=[[0.0] * 5] * 3,
                    perturbation="force_pulse")
    with open(os.path.join(new, "eval", "force_pulse.json")) as f:
        ev = json.load(f)
    ev["reported_return"] = [-1.0, -2.0, -3.0]
    with open(os.path.join(new, "eval", "force_sustained.json"), "w") as f:
        json.dump(ev, f)
    old = write_run(root, "cheetah-smerl-s1", task="cheetah_goal", method="smerl", seed=1,
                    reported=[4.0, 5.0, 6.0], select_means=[[0.0] * 5] * 3, perturbation="force")
    runs = [shown(d) for d in (new, old)]
    assert set(runs[0]["evals"]) == {"force_pulse", "force_sustained"}
    assert set(runs[1]["evals"]) == {"force"}
    assert report.condition_label("force_pulse") == "force (pulse)"
    assert report.condition_label("force_sustained") == "force (sustained)"
    assert report.condition_label("force") == "force"
    assert report.condition_label("obstacle") == "obstacle"
    xlabel = launchers_report.condition_xlabel
    assert xlabel("force_sustained") == configs.PERTURBATION_XLABEL["force"]
    assert xlabel("wall") == xlabel("wall_offset") == configs.PERTURBATION_XLABEL["wall"]
    assert xlabel("unknown_thing") == "unknown_thing"
    assert runs[0]["xlabels"] == {c: configs.PERTURBATION_XLABEL["force"]
                                  for c in ("force_pulse", "force_sustained")}
    assert report.aggregate(runs, "cheetah_goal", "force_sustained")["smerl"]["xlabel"] \
        == configs.PERTURBATION_XLABEL["force"]
    out = tmp_path / "report"
    written = report.make_report(runs, str(out), reps=50)
    names = {os.path.basename(p) for p in written["png"]}
    assert {f"robustness_cheetah_goal_{c}.png"
            for c in ("force_pulse", "force_sustained", "force")} <= names
    text = open(out / "report.md").read()
    assert "### cheetah_goal + force (pulse): reported return" in text
    assert "### cheetah_goal + force (sustained): reported return" in text
    assert "### cheetah_goal + force: reported return" in text
    # Tables 4-5 for every condition, both force modes included: SMERL seed 0's latents
    for c in ("force_pulse", "force_sustained"):
        assert str(out / f"latents_cheetah_goal_{c}_cheetah-smerl-s0.md") in written["md"]
        assert (f"### cheetah-smerl-s0: per-latent return, cheetah_goal + "
                f"{report.condition_label(c)}") in text
    assert "### cheetah-smerl-s1: per-latent return, cheetah_goal + force\n" in text
    # each condition aggregates its own files: sustained's numbers are not pulse's
    assert report.aggregate(runs, "cheetah_goal", "force_sustained")["smerl"]["mean"].tolist() \
        == [-1.0, -2.0, -3.0]
    assert report.aggregate(runs, "cheetah_goal", "force")["smerl"]["mean"].tolist() \
        == [4.0, 5.0, 6.0]


def test_exact_passing_costs_become_the_figure8_axis_in_units_of_epsilon(tmp_path):
    ref = {"train_optimum": -6.0, "passing_optimum": [-6.1, -6.5, -7.0]}
    dirs = []
    for method, seed in (("sac", 0), ("smerl", 0), ("smerl", 1)):
        wd = write_run(tmp_path / "runs", f"{method}-s{seed}", task="nav2d", method=method,
                       seed=seed, reported=[-6.2, -6.6, -300.0], select_means=[[-6.2]] * 3,
                       perturbation="barrier_plus")
        path = os.path.join(wd, "eval", "barrier_plus.json")
        ev = json.load(open(path))
        ev["reference_returns"] = ref
        json.dump(ev, open(path, "w"))
        cfg_path = os.path.join(wd, "config.json")
        cfg = json.load(open(cfg_path))
        cfg["agent"].update(r_sac=-8.0, eps_fraction=0.05)
        json.dump(cfg, open(cfg_path, "w"))
        dirs.append(wd)
    runs = [shown(d) for d in dirs]
    np.testing.assert_allclose(report.passing_costs(runs, "nav2d", "barrier_plus"),
                               [0.1, 0.5, 1.0])
    eps, threshold = report.epsilon(runs, "nav2d")
    assert eps == pytest.approx(0.4) and threshold == pytest.approx(-8.4)
    table = report.robustness_table(report.aggregate(runs, "nav2d", "barrier_plus"), "nav2d",
                                    "barrier_plus", report.passing_costs(runs, "nav2d",
                                                                         "barrier_plus"),
                                    (eps, threshold))
    rows = [line for line in table.splitlines() if line.startswith("| 0")]
    assert [row.split("|")[2].strip() for row in rows] == ["0.25", "1.25", "2.50"]
    written = report.make_report(runs, str(tmp_path / "out"), reps=50)
    assert str(tmp_path / "out" / "suboptimality_nav2d_barrier_plus.png") in written["png"]
    # SMERL runs that disagree on R_SAC cannot share one ε
    runs[2]["r_sac"] = -9.0
    with pytest.raises(ValueError, match="different R_SAC"):
        report.epsilon(runs, "nav2d")


def test_planar_paths_figure_draws_the_recorded_boxes(tmp_path):
    rec = tmp_path / "run" / "recordings"
    rec.mkdir(parents=True)
    (tmp_path / "run" / "config.json").write_text(json.dumps(
        {"task": "nav2d", "method": "smerl", "seed": 0, "agent": {}}))
    path = np.array([[0.0, 0.0, 0.3], [1.0, 1.0, 0.3]])
    square = np.array([[1.0, 1.0], [2.0, 1.0], [2.0, 2.0], [1.0, 2.0]])
    np.savez(rec / "train.paths.npz", latent_0=path, condition=np.array("train"),
             level=np.array(0.0))
    np.savez(rec / "barrier_plus_0.1.paths.npz", latent_0=path, outline_0=square,
             condition=np.array("barrier_plus"), level=np.array(0.1))
    run = shown(str(tmp_path / "run"))
    assert [r["name"] for r in run["recordings"]] == ["train", "barrier_plus_0.1"]
    np.testing.assert_array_equal(run["recordings"][1]["outlines"][0], square)
    assert run["recordings"][1]["level"] == 0.1
    out = report.paths_plot(run, str(tmp_path / "paths.png"))
    assert out and os.path.getsize(out) > 0


def test_training_summary_counts_gate_openings_of_the_last_steps(tmp_path):
    path = tmp_path / "metrics.csv"
    rows = ["row,episode,env_steps,task_return,latent,gate_open"]
    for i in range(10):  # episodes every 100 steps: the last 20% are steps > 800
        rows.append(f"episode,{i + 1},{(i + 1) * 100},{-i},{i % 2},{int(i >= 8 and i % 2 == 0)}")
    rows.append("interval,,1000,,,")
    path.write_text("\n".join(rows) + "\n")
    s = report.training_summary(str(path))
    assert s["since_env_steps"] == 800
    # (no episode_length column: no mean length)
    assert s["latents"][0] == {"episodes": 1, "mean_return": -8.0, "gate_open_fraction": 1.0,
                               "mean_length": None}
    assert s["latents"][1] == {"episodes": 1, "mean_return": -9.0, "gate_open_fraction": 0.0,
                               "mean_length": None}


def _records(tmp_path, specs, perturbation="obstacle", task="cheetah_goal"):
    """Runs from (name, method, seed, reported, agent overrides[, top-level config])."""
    dirs = []
    for name, method, seed, reported, agent, *config in specs:
        k = 1 if method == "sac" else 5
        dirs.append(write_run(tmp_path / "runs", name, task=task, method=method, seed=seed,
                              reported=reported, select_means=[[float(z) for z in range(k)]] * 3,
                              perturbation=perturbation, agent=agent,
                              config=config[0] if config else None))
    return [shown(d) for d in dirs]


def test_grouping_keeps_sweep_points_apart_and_averages_only_seeds(tmp_path):
    gated = {"gate": True, "r_sac": -100.0}
    specs = [  # SMERL: three seeds at (α=1, ε=0.1) and one seed at each other point
        ("smerl-a1-e0.1-s0", "smerl", 0, [1.0, 2.0, 3.0], {"alpha": 1.0, **gated}),
        ("smerl-a1-e0.1-s1", "smerl", 1, [3.0, 4.0, 5.0], {"alpha": 1.0, **gated}),
        ("smerl-a1-e0.1-s2", "smerl", 2, [5.0, 6.0, 7.0], {"alpha": 1.0, **gated}),
        ("smerl-a0.1-e0.1-s0", "smerl", 0, [100.0] * 3, {"alpha": 0.1, **gated}),
        ("smerl-a1-e0.2-s0", "smerl", 0, [-100.0] * 3, {"alpha": 1.0, "eps_fraction": 0.2,
                                                         **gated}),
        # SAC: seed 0 measured R_SAC (none recorded), seeds 1-2 record it unused; threads,
        # device and evaluation workers differ: one experiment, three seeds
        ("sac-s0", "sac", 0, [0.0, 0.0, 0.0], {"gate": False, "r_sac": None, "num_threads": 1}),
        ("sac-s1", "sac", 1, [3.0, 3.0, 3.0], {"gate": False, "r_sac": -100.0,
                                               "num_threads": 2, "device": "cuda"},
         {"eval": {"workers": 4}, "log_every": 7}),
        ("sac-s2", "sac", 2, [6.0, 6.0, 6.0], {"gate": False, "r_sac": -100.0}),
        # SAC+DIAYN: the hidden sizes differ, so two groups
        ("sd-s0", "sac_diayn", 0, [1.0] * 3, {"alpha": 0.5, "hidden_sizes": [32, 32]}),
        ("sd-big-s0", "sac_diayn", 0, [2.0] * 3, {"alpha": 0.5, "hidden_sizes": [64, 64]}),
    ]
    runs = _records(tmp_path, specs)
    groups = report.run_groups(runs, "cheetah_goal")
    assert [(g["id"], g["label"], [r["seed"] for r in g["runs"]]) for g in groups] == [
        ("sac", "SAC (1 Policy)", [0, 1, 2]),
        ("sac_diayn[agent.hidden_sizes=32+32]", "SAC+DIAYN (hidden_sizes=32+32)", [0]),
        ("sac_diayn[agent.hidden_sizes=64+64]", "SAC+DIAYN (hidden_sizes=64+64)", [0]),
        ("smerl[agent.alpha=0.1,agent.eps_fraction=0.1]", "SMERL (α=0.1, ε=0.1)", [0]),
        ("smerl[agent.alpha=1,agent.eps_fraction=0.1]", "SMERL (α=1, ε=0.1)", [0, 1, 2]),
        ("smerl[agent.alpha=1,agent.eps_fraction=0.2]", "SMERL (α=1, ε=0.2)", [0]),
    ]
    assert groups[4]["identity"] == {"agent.alpha": 1.0, "agent.eps_fraction": 0.1}
    agg = report.aggregate(runs, "cheetah_goal", "obstacle")
    main = agg["smerl[agent.alpha=1,agent.eps_fraction=0.1]"]
    np.testing.assert_allclose(main["mean"], [3.0, 4.0, 5.0])  # its three seeds only
    assert main["seeds"] == [0, 1, 2] and main["per_seed"].shape == (3, 3)
    assert np.all(main["ci_hi"] <= 7.0) and np.all(main["ci_lo"] >= 1.0)  # no sweep point inside
    np.testing.assert_allclose(agg["sac"]["mean"], [3.0, 3.0, 3.0])
    # one group per method: plain labels
    alone = report.run_groups(runs[:3] + runs[5:8], "cheetah_goal")
    assert [(g["id"], g["label"]) for g in alone] == [("sac", "SAC (1 Policy)"),
                                                      ("smerl", "SMERL")]
    # a run twice (same identity and seed) is refused, never averaged as two seeds
    dup = _records(tmp_path / "dup", [specs[0], ("copy", *specs[0][1:])])
    with pytest.raises(ValueError, match="are the same run"):
        report.run_groups(dup)


def test_rank_table_and_level_means(tmp_path):
    runs = _records(tmp_path, [
        ("smerl-s0", "smerl", 0, [3.0, 2.0, 1.0], {}),
        ("smerl-s1", "smerl", 1, [5.0, 4.0, 1.0], {}),
        ("sac_k-s0", "sac_k", 0, [1.0, 2.0, 3.0], {}),
        ("sac_k-s1", "sac_k", 1, [1.0, 2.0, 5.0], {}),
        ("sac-s0", "sac", 0, [2.0, 2.0, 2.0], {}), ("sac-s1", "sac", 1, [2.0, 2.0, 2.0], {})])
    agg = report.aggregate(runs, "cheetah_goal", "obstacle")
    assert list(agg) == ["sac", "sac_k", "smerl"]
    # means over seeds: sac [2, 2, 2], sac_k [1, 2, 4], smerl [4, 3, 1]
    rt = report.rank_table(agg)
    np.testing.assert_array_equal(rt["ranks"], [[2, 3, 1], [2.5, 2.5, 1], [2, 1, 3]])
    np.testing.assert_allclose(rt["mean_rank"], [6.5 / 3, 6.5 / 3, 5 / 3])
    lm = report.level_means(agg)
    np.testing.assert_allclose(lm["smerl"]["per_seed"], [2.0, 10 / 3])
    assert lm["smerl"]["mean"] == pytest.approx(8 / 3)
    assert lm["smerl"]["ci_lo"] >= 2.0 and lm["smerl"]["ci_hi"] <= 10 / 3
    assert lm["sac"]["ci_lo"] == lm["sac"]["ci_hi"] == 2.0
    table = report.aggregate_tables(agg, "cheetah_goal", "obstacle", None)
    assert "| SMERL | 2 | 2.7 [" in table and "| 0.1 | 2.5 | 2.5 | 1 |" in table
    assert "| mean rank | 2.17 | 2.17 | 1.67 |" in table


def test_iqm_and_probability_of_improvement_are_rliables_on_run_level_means(tmp_path):
    """rliable's IQM and P(X > Y) take runs as runs: per condition a runs × 1 matrix of the
    runs' level-means (not runs × levels, which would let the bootstrap resample seeds
    independently at each level), and the report carries the same numbers with the
    permutation p beside each P(X > Y)."""
    from rliable import library as rly
    from rliable import metrics

    smerl = [[10.0, 20.0, 30.0], [11.0, 21.0, 31.0], [12.0, 22.0, 32.0]]
    sac = [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [2.0, 2.0, 2.0]]
    sac_k = [[11.0, 0.0, 0.0], [9.0, 25.0, 1.0], [0.0, 0.0, 40.0]]
    specs = [(f"{m}-s{s}", m, s, rows[s], {}) for m, rows in
             (("smerl", smerl), ("sac", sac), ("sac_k", sac_k)) for s in range(3)]
    agg = report.aggregate(_records(tmp_path, specs), "cheetah_goal", "obstacle")
    scores = report.run_scores(agg)
    np.testing.assert_allclose(scores["smerl"], [[20.0], [21.0], [22.0]])
    np.testing.assert_allclose(scores["sac_k"], [[11 / 3], [35 / 3], [40 / 3]])
    stats = report.rliable_statistics(agg, reps=300, seed=3)
    assert set(stats["poi"]) == set(stats["permutation"]) == {("smerl", "sac"),
                                                              ("smerl", "sac_k")}
    # every SMERL run's level-mean beats every SAC and SAC-K run's: P = 1 in every resample
    assert stats["poi"][("smerl", "sac")] == (1.0, 1.0, 1.0)
    assert stats["poi"][("smerl", "sac_k")] == (1.0, 1.0, 1.0)
    for gid, x in scores.items():  # every number is rliable's own, with the same resamples
        np.random.seed(3)
        point, ci = rly.get_interval_estimates(
            {gid: x}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=300)
        assert stats["iqm"][gid] == pytest.approx((point[gid][0], ci[gid][0, 0], ci[gid][1, 0]))
    # the report carries the same numbers
    written = report.make_report(_records(tmp_path / "again", specs), str(tmp_path / "out"),
                                 reps=300)
    data = json.load(open(tmp_path / "out" / "aggregate_cheetah_goal_obstacle.json"))
    assert str(tmp_path / "out" / "aggregate_cheetah_goal_obstacle.json") in written["json"]
    by_id = {g["id"]: g for g in data["groups"]}
    assert by_id["smerl"]["scores"] == [[20.0], [21.0], [22.0]]
    assert by_id["smerl"]["iqm"]["point"] == pytest.approx(stats["iqm"]["smerl"][0])
    assert by_id["smerl"]["iqm"]["ci95"] == pytest.approx(list(stats["iqm"]["smerl"][1:]))
    poi = {(p["x"], p["y"]): p for p in data["rliable"]["probability_of_improvement"]}
    assert poi[("smerl", "sac")]["point"] == 1.0
    assert poi[("smerl", "sac")]["permutation"]["p"] == pytest.approx(0.1)
    text = open(tmp_path / "out" / "report.md").read()
    assert ("| SMERL | SAC (1 Policy) | 1.000 [1.000, 1.000] | 20.0 | 0.100 (exact, 20 "
            "relabellings) |") in text
    assert "smallest possible two-sided p is 0.10" in text


def test_figure7_is_drawn_for_sac_diayn_alpha_sweeps(tmp_path):
    specs = [(f"sd-a{a}-s0", "sac_diayn", 0, [a, 2 * a, 3 * a], {"alpha": a})
             for a in (0.1, 0.5, 1.0, 10.0)]
    specs += [("smerl-s0", "smerl", 0, [1.0, 1.0, 1.0], {})]
    written = report.make_report(_records(tmp_path, specs), str(tmp_path / "out"), reps=20)
    names = {os.path.basename(p) for p in written["png"]}
    assert "sensitivity_cheetah_goal_obstacle_sac_diayn_alpha.png" in names
    assert not {n for n in names if n.startswith("sensitivity_") and "sac_diayn" not in n}
    assert "sensitivity_cheetah_goal_obstacle_sac_diayn_eps.png" not in names


def test_figure6_draws_alpha_and_eps_curves_of_the_smerl_sweep(tmp_path):
    points = [(0.1, 0.1), (0.5, 0.1), (1.0, 0.1), (10.0, 0.1), (1.0, 0.2), (1.0, 0.3)]
    specs = [(f"smerl-a{a}-e{e}-s0", "smerl", 0, [a, e, 1.0], {"alpha": a, "eps_fraction": e})
             for a, e in points]
    runs = _records(tmp_path, specs, perturbation="force_pulse")
    assert len(report.aggregate(runs, "cheetah_goal", "force_pulse")) == 6
    written = report.make_report(runs, str(tmp_path / "out"), reps=20)
    names = {os.path.basename(p) for p in written["png"]}
    assert {"sensitivity_cheetah_goal_force_pulse_alpha.png",
            "sensitivity_cheetah_goal_force_pulse_eps.png"} <= names


def test_records_say_how_runs_are_shown_and_the_report_defaults_without_them(tmp_path):
    """launchers.report fills label, style, order, axis labels and geometry from the method
    registry and its tables; a record without them is drawn with neutral defaults: the method's
    name, matplotlib's style, the condition's name, and no planar geometry."""
    specs = [("a-s0", "smerl", 0, [1.0, 2.0, 3.0], {}), ("b-s0", "sac", 0, [0.0] * 3, {})]
    filled = _records(tmp_path / "filled", specs, task="nav2d")
    assert [(r["method_label"], r["method_order"]) for r in filled] == [
        (methods.get(m).label, methods.order(m)) for m in ("smerl", "sac")]
    assert filled[0]["method_style"] == methods.get("smerl").style
    assert filled[0]["planar"] and filled[0]["extent"] == (-1, 4.5, -1, 4.5)
    assert launchers_report._task_geometry("cheetah_goal") == (False, None)
    agg = report.aggregate(filled, "nav2d", "obstacle")
    assert list(agg) == ["sac", "smerl"]  # the registry's order
    assert agg["smerl"]["method_style"] == methods.get("smerl").style
    assert agg["smerl"]["xlabel"] == configs.PERTURBATION_XLABEL["obstacle"]

    raw = [report.load_run(r["workdir"]) for r in filled]
    assert not {"method_label", "method_style", "method_order", "xlabels", "planar"} & set(raw[0])
    agg = report.aggregate(raw, "nav2d", "obstacle")
    assert [(g, a["label"], a["method_style"], a["xlabel"]) for g, a in agg.items()] == [
        ("sac", "sac", {}, "obstacle"), ("smerl", "smerl", {}, "obstacle")]  # by name
    # any method, labelled and ordered by its record
    custom = [{**r, "method_label": f"M{i}", "method_order": -i} for i, r in enumerate(raw)]
    agg = report.aggregate(custom, "nav2d", "obstacle")
    assert [(g, a["label"]) for g, a in agg.items()] == [("sac", "M1"), ("smerl", "M0")]
    written = report.make_report(raw, str(tmp_path / "out"), reps=20)
    assert written["png"]


def test_conditions_flag_keeps_only_the_named_conditions(tmp_path):
    """launchers.report --conditions reports those conditions of the runs and no other; a name
    no run holds is refused in one line that lists what the runs hold."""
    root = tmp_path / "runs"
    dirs = []
    for seed in (0, 1):
        wd = write_run(root, f"cheetah-smerl-s{seed}", task="cheetah_goal", method="smerl",
                       seed=seed, reported=[1.0, 2.0, 3.0], select_means=[[0.0] * 5] * 3,
                       perturbation="obstacle", config={"format": "smerl_dmc.run/1"})
        with open(os.path.join(wd, "eval", "obstacle.json")) as f:
            ev = json.load(f)
        with open(os.path.join(wd, "eval", "motor.json"), "w") as f:
            json.dump(ev, f)
        dirs.append(wd)
    out = tmp_path / "out"
    written = launchers_report.make(dirs, str(out), reps=20, conditions=["obstacle"])
    names = {os.path.basename(p) for p in written["png"]}
    assert "robustness_cheetah_goal_obstacle.png" in names
    assert not {n for n in names if "motor" in n}
    text = open(out / "report.md").read()
    assert "obstacle" in text and "motor" not in text
    with pytest.raises(common.UserError, match="no run was evaluated on force_pulse; the runs "
                                               "hold motor, obstacle"):
        launchers_report.make(dirs, str(tmp_path / "out2"), reps=20,
                              conditions=["force_pulse"])


def test_stratified_bootstrap_keeps_each_stratum_whole():
    """With strata, every resample keeps each stratum's size: two constant strata of equal size
    give a CI of exactly their mean; resampled as one pool, the same values spread."""
    values, strata = [0.0, 0.0, 10.0, 10.0], [0, 0, 1, 1]
    assert report.bootstrap_ci(values, strata=strata) == (5.0, 5.0)
    lo, hi = report.bootstrap_ci(values)
    assert lo < 5.0 < hi
