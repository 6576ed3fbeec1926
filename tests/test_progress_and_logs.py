"""What a researcher reads: live progress of reproduce / sweep / evaluate, their end summaries,
TensorBoard events (per-latent returns, the gate, evaluations), and one-line flag errors.

In-process checks first (the level-order printer, the metrics tail reader, the TensorBoard
writer read back with tensorboard's EventAccumulator), then tiny nav2d commands whose captured
output is checked line by line."""

import csv
import io
import json
import os
import random
import re

import pytest
import test_launchers

from launchers import progress
from smerl_dmc import metrics

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# A tiny nav2d run: 100-step episodes, updates from step 100, one episode per selection.
TINY = {"total_steps": 400, "checkpoint_every": 400, "log_every": 100, "r_sac_episodes": 2,
        "final_episodes": 1, "agent.learning_starts": 100, "agent.batch_size": 32,
        "eval.n_select": 1, "eval.n_report": 1, "eval.workers": 1}


def launch(module, *args, config=None, timeout=600):
    """The launcher in this process (test_launchers.launch: its output captured, its exit
    code), not checked: ``check`` checks it."""
    return test_launchers.launch(module, *args, config=config, check=False, timeout=timeout)


def check(proc):
    assert proc.returncode == 0, f"exit {proc.returncode}:\n{proc.stderr[-3000:]}"
    return proc


def scalars(logdir):
    """{tag: [(step, value), ...]} of every scalar in the event files under ``logdir``."""
    accumulator = pytest.importorskip(
        "tensorboard.backend.event_processing.event_accumulator")
    acc = accumulator.EventAccumulator(str(logdir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def level_lines(text, label):
    pattern = re.compile(rf"^\[eval {re.escape(label)}\] level (\d+)/(\d+) \((\S+)\): z=\d+ "
                         r"return \S+ \| (\d+)/(\d+) levels done, \d+s, eta (\S+)$")
    return [m.groups() for m in map(pattern.match, text.splitlines()) if m]


# ------------------------------------------------------------------------------------------
# In-process


def test_level_lines_come_in_level_order_whatever_order_the_workers_finish():
    levels = [-0.25, -0.2, 0.0, 0.1, 0.3, 0.5]
    out = io.StringIO()
    lines = progress.LevelLines("nav2d/smerl/s0 wall", levels, workers=2, out=out)
    order = list(range(len(levels)))
    random.Random(0).shuffle(order)
    for done, i in enumerate(order, start=1):
        lines(done, len(levels), {"level": levels[i], "selected_latent": i % 5,
                                  "reported_return": -float(i)})
    got = level_lines(out.getvalue(), "nav2d/smerl/s0 wall")
    assert [int(g[0]) for g in got] == [1, 2, 3, 4, 5, 6]
    assert [float(g[2]) for g in got] == levels
    assert all(g[1] == "6" and g[4] == "6" for g in got)
    # each line says how many levels were done when it was printed (a level waits for those
    # before it), never fewer than its own position
    done = [int(g[3]) for g in got]
    assert done == sorted(done) and all(d >= int(g[0]) for d, g in zip(done, got, strict=True))
    assert got[-1][3] == "6" and got[-1][5] == "0m00s"


def test_metrics_progress_reads_the_last_complete_row(tmp_path):
    path = tmp_path / "metrics.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["row", "episode", "env_steps", "task_return", "steps_per_second"])
        for i in range(1, 400):
            w.writerow(["episode", i, 100 * i, -1.0, 300.0 + i])
        w.writerow(["interval", 399, 39900, "", 250.0])
        w.writerow(["episode", 400, 40000, -1.0, ""])
    with open(path, "a") as f:
        f.write("episode,401,40")  # a row being written
    assert progress.metrics_progress(str(tmp_path)) == (40000, 250.0)
    assert progress.metrics_progress(str(tmp_path / "nothing")) == (None, None)


def _write_metrics(workdir, steps):
    with open(workdir / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["row", "episode", "env_steps", "task_return", "steps_per_second"])
        for i, n in enumerate(steps, 1):
            w.writerow(["episode", i, n, -1.0, 100.0])


def test_a_run_resumed_from_an_older_checkpoint_never_gives_a_negative_stage_rate(tmp_path):
    # A grid restarted after a stop: the run's metrics.csv reached 800 steps, but its checkpoint
    # holds 500, so training rewinds metrics.csv to 500 and retrains from there.
    from launchers import grid

    workdir = tmp_path / "sac-s1"
    workdir.mkdir()
    (workdir / "config.json").write_text(json.dumps({"total_steps": 1000}))
    _write_metrics(workdir, [100, 200, 500, 800])
    run = grid.Run(name="sac-s1", task="nav2d", method="sac", seed=1, point={}, overrides={},
                   workdir=str(workdir))
    out = io.StringIO()
    monitor = progress.GridMonitor("train", [run], every=None, out=out)
    _write_metrics(workdir, [100, 200, 500])
    monitor.report()
    _write_metrics(workdir, [100, 200, 500, 600])
    monitor.report()
    rates = [float(m) for m in re.findall(r"; (-?[\d.]+) steps/s in all", out.getvalue())]
    assert len(rates) == 2, out.getvalue()
    assert rates[0] == 0.0 and rates[1] > 0.0, out.getvalue()
    assert "500/1000 env steps (50%)" in out.getvalue()


def test_tensorboard_log_writes_latent_returns_and_the_gate_share(tmp_path):
    rows = [{"episode": i + 1, "env_steps": 100 * (i + 1), "latent": i % 3,
             "task_return": float(-i), "gate_open": i % 4 == 0, "critic_loss": float("nan")}
            for i in range(30)]
    log = metrics.TensorboardLog(str(tmp_path / "tb"))
    for r in rows:
        log.episode(r)
    log.close()
    got = scalars(tmp_path / "tb")
    for z in range(3):
        assert got[f"train/return/latent_{z}"] == [(r["env_steps"], r["task_return"])
                                                   for r in rows if r["latent"] == z]
    gate = [sum(r["gate_open"] for r in rows[max(0, i + 1 - metrics.GATE_WINDOW):i + 1])
            / min(i + 1, metrics.GATE_WINDOW) for i in range(len(rows))]
    assert [v for _, v in got["train/gate_open"]] == pytest.approx(gate)
    assert "train/critic_loss" not in got  # NaN is not a point
    assert [v for _, v in got["train/task_return"]] == [r["task_return"] for r in rows]

    # a resumed run refills the gate window from metrics.csv up to its checkpoint
    run = tmp_path / "run"
    run.mkdir()
    with open(run / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, ["row", "env_steps", "gate_open"])
        w.writeheader()
        for r in rows[:25]:
            w.writerow({"row": "episode", "env_steps": r["env_steps"],
                        "gate_open": int(r["gate_open"])})
    resumed = metrics.TensorboardLog(str(run / "tb"), purge_step=rows[19]["env_steps"])
    for r in rows[20:]:
        resumed.episode(r)
    resumed.close()
    assert [v for _, v in scalars(run / "tb")["train/gate_open"]] == pytest.approx(gate[20:])


def test_evaluation_events_hold_each_level_and_the_level_mean(tmp_path):
    result = {"levels": [0.0, 0.1, 0.2], "reported_return": [-7.0, -9.0, -50.0],
              "selected_latent": [0, 3, 4]}
    assert metrics.write_eval_events(str(tmp_path), "wall", result, env_steps=600) == \
        str(tmp_path)
    got = scalars(tmp_path)
    assert got["eval/wall/reported_return"] == [(0, -7.0), (1, -9.0), (2, -50.0)]
    assert got["eval/wall/selected_latent"] == [(0, 0.0), (1, 3.0), (2, 4.0)]
    assert got["eval/wall/level_mean"] == [(600, pytest.approx(-22.0))]


# ------------------------------------------------------------------------------------------
# Flag errors: one line, exit 2


@pytest.mark.parametrize("module,args,message", [
    ("train", ["--task=nav2d", "--metod=sac", "--workdir=W"],
     "Unknown command line flag 'metod'. Did you mean: method ?"),
    ("train", ["--task=nav2d", "--method=sac", "--seed=zero", "--workdir=W"],
     "flag --seed=zero: invalid literal for int()"),
    ("evaluate", ["--workdir=W", "--perturbaton=wall"],
     "Unknown command line flag 'perturbaton'"),
    ("evaluate", ["--workdir=W", "--selection=best"],
     "flag --selection=best: value should be one of <exhaustive|halving|ucb>"),
])
def test_flag_errors_are_one_error_line_and_exit_2(tmp_path, module, args, message):
    args = [a.replace("=W", f"={tmp_path / 'run'}") for a in args]
    proc = launch(module, *args)
    lines = [line for line in proc.stderr.strip().splitlines() if line]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines
    assert f"launchers.{module} --helpshort" in lines[0]
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------------------------------
# Tiny commands, their output captured


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    wd = tmp_path_factory.mktemp("runs") / "smerl-s0"
    # a threshold the tiny run's returns (about -560 ... -760) straddle: the gate opens sometimes
    check(launch("train", "--task=nav2d", "--method=smerl", "--seed=0", f"--workdir={wd}",
                 "--progress=false", config={**TINY, "agent.threshold": -650.0}))
    return wd


def test_training_writes_per_latent_returns_and_the_gate_to_tensorboard(trained):
    with open(trained / "metrics.csv", newline="") as f:
        episodes = [r for r in csv.DictReader(f) if r["row"] == "episode"]
    got = scalars(trained / "tb")
    for z in sorted({int(r["latent"]) for r in episodes}):
        assert got[f"train/return/latent_{z}"] == [
            (int(r["env_steps"]), pytest.approx(float(r["task_return"]))) for r in episodes
            if int(r["latent"]) == z]
    opened = [int(r["gate_open"]) for r in episodes]
    share = [sum(opened[max(0, i + 1 - metrics.GATE_WINDOW):i + 1])
             / min(i + 1, metrics.GATE_WINDOW) for i in range(len(opened))]
    assert got["train/gate_open"] == [(int(r["env_steps"]), pytest.approx(s))
                                      for r, s in zip(episodes, share, strict=True)]


def test_evaluate_says_what_it_starts_then_prints_levels_in_order(trained):
    proc = check(launch("evaluate", f"--workdir={trained}", "--perturbation=barrier_plus",
                        "--workers=2"))
    label = "nav2d/smerl/s0 barrier_plus"
    lines = [line for line in proc.stderr.splitlines() if line.startswith(f"[eval {label}]")]
    assert re.match(rf"\[eval {re.escape(label)}\] \d+ levels x 5 latents \(1 selection "
                    r"episode per latent, then 1 reported\); starting 2 worker processes",
                    lines[0]), lines[0]
    result = json.load(open(trained / "eval" / "barrier_plus.json"))
    got = level_lines(proc.stderr, label)
    n = len(result["levels"])
    assert [int(g[0]) for g in got] == list(range(1, n + 1))  # level order, each once
    assert [float(g[2]) for g in got] == pytest.approx(result["levels"], abs=1e-9)
    assert all(g[5] != "" for g in got) and got[-1][3] == str(n)
    mean = sum(result["reported_return"]) / n
    assert f"wrote {trained / 'eval' / 'barrier_plus.json'}: level-mean reported return " \
           f"{mean:.2f} over {n} levels" in lines[-1]
    # the evaluation in the run's TensorBoard directory
    events = scalars(trained / "tb")
    assert [v for _, v in events["eval/barrier_plus/reported_return"]] == \
        pytest.approx(result["reported_return"])
    assert [s for s, _ in events["eval/barrier_plus/reported_return"]] == list(range(n))
    assert events["eval/barrier_plus/level_mean"] == [(400, pytest.approx(mean))]


def test_sweep_prints_progress_and_the_level_means(tmp_path):
    root = tmp_path / "sweep"
    proc = check(launch("sweep", f"--root={root}", "--tasks=nav2d", "--methods=sac",
                        "--seeds=0", "--evaluate=barrier_plus", "--progress_every=1",
                        config={**TINY, "total_steps": 200}))
    err = proc.stderr.splitlines()
    assert any(re.match(r"^  nav2d-sac-s0  \d+/200 env steps \(\d+%\)  ", ln) for ln in err)
    assert any(ln.startswith("  training: ") and "/200 env steps" in ln for ln in err)
    assert any(re.match(r"^  nav2d-sac-s0 barrier_plus  \d+/\d+ levels  ", ln) for ln in err)
    assert "  evaluation: 1/1 (run, condition) pairs finished" in proc.stderr
    out = proc.stdout.splitlines()
    mean = sweep_level_mean(root / "nav2d-sac-s0" / "eval" / "barrier_plus.json")
    row = out[out.index("level-mean reported return per condition (higher is better):") + 2]
    assert row.split() == ["nav2d-sac-s0", f"{mean:.2f}"]
    assert f"--out={root / 'report'}" in proc.stdout
    assert f"tensorboard --logdir {root}" in proc.stdout


def sweep_level_mean(path):
    values = json.load(open(path))["reported_return"]
    return sum(values) / len(values)


def test_reproduce_prints_progress_then_a_short_summary(tmp_path):
    root = tmp_path / "demo"
    proc = check(launch("reproduce", "--task=nav2d", "--preset=demo", "--methods=smerl",
                        "--seeds=0", f"--root={root}", "--parallel=2", "--progress_every=1",
                        config={**TINY, "total_steps": 200}))
    err = proc.stderr.splitlines()
    assert err[0].startswith("reproduce nav2d (demo preset): 1 methods (smerl) x 1 seeds (0) "
                             f"in {root} on local pool, 2 at a time")
    for name in ("sac-s0", "smerl-s0"):  # stage 1 and stage 2, each with its run's lines
        assert any(re.match(rf"^  {name}  \d+/200 env steps \(\d+%\)", ln) for ln in err), name
    # each run is evaluated as soon as it is trained: within stage 2, before stage 3 begins
    train = [i for i, ln in enumerate(err) if ln.startswith("== 2/5 train")][0]
    stage = [i for i, ln in enumerate(err) if ln.startswith("== 3/5 evaluate")][0]
    assert any(re.match(r"^  smerl-s0 barrier_plus  +\d+/\d+ levels", ln)
               for ln in err[train:stage])
    assert err[stage + 1] == ("  evaluating: 0 (run, condition) pairs (1 evaluated as their runs "
                              "finished)"), err[stage:stage + 2]
    # the end: the level-means of the report's aggregate JSONs, where things are, not report.md
    out = proc.stdout
    report_md = open(root / "report" / "report.md").read()
    assert "# SMERL report" not in out and "| level |" not in out and len(out) < len(report_md)
    lines = out.splitlines()
    header = lines.index(next(ln for ln in lines if ln.startswith("method ")))
    assert lines[header].split()[:3] == ["method", "seeds", "barrier_plus"]
    smerl = lines[header + 1]
    assert smerl.startswith("SMERL ")
    for c in ("barrier_plus",):
        agg = json.load(open(root / "report" / f"aggregate_nav2d_{c}.json"))
        (group,) = agg["groups"]
        assert f"{group['level_mean']['mean']:.1f}" in smerl.split()
    assert f"report:      {root / 'report' / 'report.md'}" in out
    assert f"figures:     {root / 'report'}/" in out
    assert f"rerun {root / 'smerl-s0' / 'recordings' / 'train.rrd'}" in out
    assert "R_SAC = " in out


def _fake_run(root, method, seed, conditions):
    """A finished-looking run directory with eval files: level-mean ``base + seed`` and the
    goal reached (31 steps) up to level ``reach`` (100 steps, the time limit, beyond it)."""
    base, reach = {"smerl": (-10.0, 0.2), "sac": (-150.0, -0.1), "sac_diayn": (-11.0, 0.3)}[
        method]
    d = root / f"{method}-s{seed}"
    (d / "eval").mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"method": method, "seed": seed}))
    levels = [-0.2, -0.1, 0.0, 0.1, 0.2, 0.3]
    for c in conditions:
        per_level = [{"level": lv, "reported_return": base + seed,
                      "report_lengths": [31 if lv <= reach else 100] * 5} for lv in levels]
        (d / "eval" / f"{c}.json").write_text(json.dumps({"per_level": per_level}))
    return str(d)


def test_the_end_summary_gives_every_seed_and_only_claims_what_holds_on_every_seed(tmp_path):
    from launchers import reproduce

    conditions = ["barrier_plus", "barrier_minus"]
    dirs = [_fake_run(tmp_path, m, s, conditions)
            for m in ("sac", "sac_diayn", "smerl") for s in (0, 1, 2)]
    text = reproduce.seed_claims(dirs, "nav2d", conditions)
    lines = text.splitlines()
    assert lines[0] == ("every seed: level-mean reported return (passes every level up to D)")
    assert "    smerl      s0 -10.0 (D 0.2), s1 -9.0 (D 0.2), s2 -8.0 (D 0.2)" in lines
    assert "    sac        s0 -150.0 (D -0.1), s1 -149.0 (D -0.1), s2 -148.0 (D -0.1)" in lines
    # SMERL -10..-8 against SAC -150..-148: separated; against SAC+DIAYN -11..-9: overlapping
    assert ("  barrier_plus   sac        level-mean higher on every seed; passes further on "
            "every seed") in lines
    assert ("  barrier_minus  sac_diayn  level-mean seeds overlap; passes less far on every "
            "seed") in lines
    assert "no claim across seeds" not in text
    one = reproduce.seed_claims(dirs[::3], "nav2d", conditions)  # one seed per method
    assert "(1 seed(s): no claim across seeds can be made)" in one


def test_the_demo_preset_trains_every_method_on_three_seeds_as_populations(tmp_path,
                                                                            monkeypatch):
    from launchers import reproduce, runs, sweep

    plan = reproduce.plan("nav2d", "demo")
    assert plan["seeds"] == (0, 1, 2) and plan["population_size"] == 15
    assert reproduce.plan("nav2d", "paper")["population_size"] is None
    seen = []

    def grid(run_list, root, backend, **kw):  # records each stage's runs and trainer
        seen.append((sorted(os.path.basename(r.workdir) for r in run_list),
                     kw.get("population_size")))
        if len(seen) == 2:
            raise KeyboardInterrupt  # (stage 2 seen: stop there)
        return {"runs": []}

    record = {"r_sac": -7.5, "episodes": 20, "stochastic_median": -7.5, "stochastic_std": 0.1,
              "deterministic_return": -7.0, "threshold": -8.0}
    monkeypatch.setattr(sweep, "run_grid", grid)
    monkeypatch.setattr(runs, "read_final", lambda workdir: {})
    monkeypatch.setattr(runs, "r_sac_record", lambda *a: record)
    for size, expected in ((reproduce.PRESET, 15), (None, None), (4, 4)):
        seen.clear()
        with pytest.raises((KeyboardInterrupt, SystemExit)):
            reproduce.reproduce("nav2d", preset="demo", root=str(tmp_path / str(size)),
                                population_size=size, parallel=1, progress_every=0)
        assert seen[0] == (["sac-s0"], None)  # stage 1: SAC seed 0 alone
        names, trainer = seen[1]
        assert trainer == expected
        assert names == sorted(f"{m}-s{s}" for m in plan["methods"] for s in (0, 1, 2))
