"""Report: from synthetic run directories, PNGs and tables exist, numbers equal the inputs."""

import json
import os
import re

import numpy as np
import pytest

from smerl_dmc import report

LEVELS = [0.0, 0.1, 0.2]


def write_run(root, name, *, task, method, seed, reported, select_means, alpha=10.0, eps=0.1,
              perturbation="obstacle", paths=None):
    wd = os.path.join(root, name)
    os.makedirs(os.path.join(wd, "eval"))
    with open(os.path.join(wd, "config.json"), "w") as f:
        json.dump({"task": task, "method": method, "seed": seed,
                   "agent": {"alpha": alpha, "eps_fraction": eps}}, f)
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
    for alpha in (0.5, 10.0):
        dirs.append(write_run(tmp_path / "runs", f"nav2d-smerl-a{alpha}", task="nav2d",
                              method="smerl", seed=0, reported=[1.0, 2.0, 3.0],
                              select_means=[[0.0] * 5] * 3, alpha=alpha, perturbation="wall"))
    return [report.load_run(d) for d in dirs]


def test_tables_equal_input_means_and_figures_exist(runs, tmp_path):
    out = tmp_path / "report"
    written = report.make_report(runs, str(out))
    for p in written["png"]:
        assert os.path.getsize(p) > 1000, p
    names = {os.path.basename(p) for p in written["png"]}
    assert {"robustness_nav2d_wall.png", "suboptimality_nav2d_wall.png",
            "sensitivity_nav2d_wall_alpha.png", "paths_nav2d_nav2d-smerl-s0.png",
            "paths_nav2d_nav2d-sac-s0.png"} <= names
    text = open(out / "report.md").read()
    rows = [line for line in text.splitlines() if re.match(r"\| [0-9.]+ \|", line)]
    agg = report.aggregate(runs, "nav2d", "wall")
    sac = np.array([r["evals"]["wall"]["reported_return"] for r in runs if r["method"] == "sac"])
    np.testing.assert_allclose(agg["sac"]["mean"], sac.mean(0))
    for j, line in enumerate(rows[:3]):
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert float(cells[1].split()[0]) == pytest.approx(sac[:, j].mean(), abs=0.05)
        smerl = np.array([r["evals"]["wall"]["reported_return"][j] for r in runs
                          if r["method"] == "smerl"])
        assert float(cells[2].split()[0]) == pytest.approx(smerl.mean(), abs=0.05)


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
    runs = [report.load_run(d) for d in (new, old)]
    assert set(runs[0]["evals"]) == {"force_pulse", "force_sustained"}
    assert set(runs[1]["evals"]) == {"force"}
    assert report.condition_label("force_pulse") == "force (pulse)"
    assert report.condition_label("force_sustained") == "force (sustained)"
    assert report.condition_label("force") == "force"
    assert report.condition_label("obstacle") == "obstacle"
    assert report.condition_xlabel("force_sustained") == report.PERTURBATION_XLABEL["force"]
    assert report.condition_xlabel("wall") == report.PERTURBATION_XLABEL["wall"]
    assert report.condition_xlabel("unknown_thing") == "unknown_thing"
    out = tmp_path / "report"
    written = report.make_report(runs, str(out))
    names = {os.path.basename(p) for p in written["png"]}
    assert {f"robustness_cheetah_goal_{c}.png"
            for c in ("force_pulse", "force_sustained", "force")} <= names
    text = open(out / "report.md").read()
    assert "### cheetah_goal + force (pulse): reported return" in text
    assert "### cheetah_goal + force (sustained): reported return" in text
    assert "### cheetah_goal + force: reported return" in text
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
    runs = [report.load_run(d) for d in dirs]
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
    written = report.make_report(runs, str(tmp_path / "out"))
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
    run = report.load_run(str(tmp_path / "run"))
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
    assert s["latents"][0] == {"episodes": 1, "mean_return": -8.0, "gate_open_fraction": 1.0}
    assert s["latents"][1] == {"episodes": 1, "mean_return": -9.0, "gate_open_fraction": 0.0}
