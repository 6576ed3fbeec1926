"""Sweeps: a grid of ordinary training runs, on a local process pool or on a Ray cluster.

    python -m launchers.sweep --root=runs/sweeps/demo --tasks=nav2d --methods=sac,smerl \\
        --seeds=0,1,2 --grid=agent.alpha=1,10 --r_sac=-6.5 --evaluate=all

expands the grid (tasks × methods × grid points × seeds; syntax and run names: launchers/grid.py)
into runs, each one an ordinary ``launchers.train`` subprocess (then, as soon as it is
trained, ``launchers.evaluate`` per evaluation condition when ``--evaluate`` asks) in its workdir
``ROOT/<task>-<method>[-<key>=<value>...]-s<seed>``, and hands them to a backend
(launchers/backends.py): ``local`` (default: at most ``--parallel`` (= every core) concurrent
runs, one torch thread each) or ``ray``. The sweep is resumable: run the same command again and
finished runs are skipped, killed runs resume from their checkpoints (``train --resume``), missing
evaluations are done. A failing run is reported and does not stop the others. While it runs,
one progress line per running run and one per phase on stderr every ``--progress_every``
seconds (launchers/progress.py). At the end: a summary table on stdout (and each run's
level-mean per evaluated condition) and ``ROOT/sweep.json`` (machine-readable); exit code 1
when a run failed, 2 on bad input (nothing written).

``run_grid`` is the one way a grid of runs is run: ``launchers.reproduce`` runs the paper's
protocol through it too. ``--config.KEY=VALUE`` fixes a key for every run (not part of the run
names). ``--preset=fig6`` (SMERL α/ε on cheetah_goal, Figure 6), ``fig7`` (SAC+DIAYN α, Figure 7)
and ``sensitivity`` (both) are the paper's sensitivity sweeps; see docs/sweeps.md.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import os
import shlex
import signal
import sys
import time

from launchers import backends, common, configs, grid, pool, progress, runs

SWEEP_FORMAT = "smerl_dmc.sweep/1"

# The paper's sensitivity sweeps (appendix B.3). Each preset is a union of blocks; a block is a
# product of tasks × methods × grid axes; seeds and evaluations are the preset's defaults.
FIG6_GRID = ("agent.alpha,agent.eps_fraction="
             "(0.1,0.1),(0.5,0.1),(1,0.1),(10,0.1),(1,0.2),(1,0.3)")
FIG7_GRID = "agent.alpha=0.1,0.5,1,10"
PRESETS = {
    "fig6": dict(blocks=[(("cheetah_goal",), ("smerl",), (FIG6_GRID,))], seeds=("0",),
                 evaluate=("obstacle", "force_pulse")),
    "fig7": dict(blocks=[(("cheetah_goal", "walker_velocity"), ("sac_diayn",), (FIG7_GRID,))],
                 seeds=("0",), evaluate=("obstacle", "force_pulse")),
}
PRESETS["sensitivity"] = dict(blocks=PRESETS["fig6"]["blocks"] + PRESETS["fig7"]["blocks"],
                              seeds=("0",), evaluate=("obstacle", "force_pulse"))
# Beyond SMERL (docs/beyond_smerl.md): SMERL, SMERL-Lagrange, SMERL with one temperature per
# latent and SMERL with an online R*, 5 seeds each, on nav2d's barrier test from both sides.
PRESETS["beyond_nav2d"] = dict(
    blocks=[(("nav2d",), ("smerl", "smerl_lagrange"), ()),
            (("nav2d",), ("smerl",), ("agent.latent_temperature=True",)),
            (("nav2d",), ("smerl",), ("agent.online_r_star=True",))],
    seeds=("0", "1", "2", "3", "4"), evaluate=("barrier_plus", "barrier_minus"))
# DOMiNO (agents/domino.py), 5 seeds, judged against beyond_nav2d's plain SMERL runs
# (docs/beyond_smerl.md, section 5).
PRESETS["domino_nav2d"] = dict(blocks=[(("nav2d",), ("domino",), ())],
                               seeds=("0", "1", "2", "3", "4"),
                               evaluate=("barrier_plus", "barrier_minus"))


# --------------------------------------------------------------------------------------------
# Running a grid of runs


def _last_steps(workdir: str) -> int | None:
    path = os.path.join(workdir, "metrics.csv")
    try:
        with open(path, newline="") as f:
            steps = [int(float(r["env_steps"])) for r in csv.DictReader(f) if r.get("env_steps")]
    except (OSError, ValueError, KeyError):
        return None
    return max(steps) if steps else None


def read_json(path: str) -> dict:
    """The JSON object in ``path``, or {} (missing, unreadable or not an object)."""
    try:
        with open(path) as f:
            data = json.load(f)
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _run_record(run: grid.Run, state: dict) -> dict:
    final = read_json(runs.final_path(run.workdir)) if runs.is_finished(run.workdir) else {}
    return {
        "name": run.name, "workdir": run.workdir, "task": run.task, "method": run.method,
        "seed": run.seed, "point": run.point, "overrides": run.overrides,
        "command": shlex.join(run.train_argv()),
        "status": state.get("status", "pending"),
        "returncode": state.get("returncode"), "seconds": state.get("seconds"),
        "log": state.get("log"),
        "env_steps": final.get("env_steps", _last_steps(run.workdir)),
        "mean_return": final.get("mean_return"), "best_return": final.get("best_return"),
        "latent_returns": final.get("latent_returns"),
        "eval": {p: state.get("eval", {}).get(p, "pending") for p in run.evaluate},
        "eval_files": {p: run.eval_file(p) for p in run.evaluate},
    }


def _write_sweep_json(root: str, header: dict, run_list: list[grid.Run], states: dict) -> dict:
    records = [_run_record(r, states.get(r.name, {})) for r in run_list]
    counts: dict[str, int] = {}
    for rec in records:
        counts[rec["status"]] = counts.get(rec["status"], 0) + 1
    data = {**header, "runs": records, "counts": counts}
    common.atomic_write_json(os.path.join(root, "sweep.json"), data)
    return data


def _num(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def summary_table(records: list[dict]) -> str:
    width = max([len("run")] + [len(r["name"]) for r in records])
    lines = [f"{'run':<{width}}  {'status':<9}  {'steps':>8}  {'return':>9}  {'best':>9}  "
             f"{'time':>6}  eval"]
    for r in records:
        evals = " ".join(f"{p}:{s}" for p, s in r["eval"].items()) or "-"
        secs = "-" if r["seconds"] is None else f"{r['seconds']:.0f}s"
        steps = "-" if r["env_steps"] is None else str(r["env_steps"])
        line = (f"{r['name']:<{width}}  {r['status']:<9}  {steps:>8}  {_num(r['mean_return']):>9}"
                f"  {_num(r['best_return']):>9}  {secs:>6}  {evals}")
        if r["status"] == "FAILED" or "FAILED" in r["eval"].values():
            line += f"   (log: {r['log']})"
        lines.append(line)
    return "\n".join(lines)


def level_mean(path: str) -> float | None:
    """The level-mean of the reported returns in an ``eval/<condition>.json`` (a run's score on
    the condition, docs/protocol.md "Aggregation"); None when the file is missing or holds none."""
    values = read_json(path).get("reported_return")
    try:
        values = [float(v) for v in values if v is not None]
    except (TypeError, ValueError):
        return None
    return sum(values) / len(values) if values else None


def eval_table(records: list[dict]) -> str:
    """Per run and evaluation condition, its level-mean reported return ("" when no run was
    evaluated): the number the report aggregates over seeds."""
    conditions = list(dict.fromkeys(c for r in records for c in r.get("eval_files", {})))
    rows = [(r["name"], [level_mean(r["eval_files"][c]) if c in r["eval_files"] else None
                         for c in conditions]) for r in records]
    if not any(v is not None for _, values in rows for v in values):
        return ""
    width = max([len("run")] + [len(name) for name, _ in rows])
    cols = [max(len(c), 9) for c in conditions]
    lines = ["level-mean reported return per condition (higher is better):",
             f"{'run':<{width}}  " + "  ".join(f"{c:>{w}}" for c, w in zip(conditions, cols,
                                                                             strict=True))]
    for name, values in rows:
        lines.append(f"{name:<{width}}  " + "  ".join(f"{_num(v):>{w}}" for v, w in
                                                      zip(values, cols, strict=True)))
    return "\n".join(lines)


def failed(records: list[dict]) -> list[dict]:
    """The runs whose training or one of whose evaluations failed."""
    return [r for r in records if r["status"] == "FAILED" or "FAILED" in r["eval"].values()]


@contextlib.contextmanager
def holding(root: str):
    """One sweep or reproduce at a time per root: ``ROOT/.sweep.lock`` (``locks.DirLock``: an
    exclusive flock, released by the kernel when the process ends, however it ends; the file
    names the holder's pid while it runs, and a lock left by one that did not release it is
    taken over with a note saying whether that pid is not running or still running)."""
    from launchers import locks

    lock = locks.DirLock(
        root, ".sweep.lock", holder="sweep or reproduce", what="its lock",
        busy=lambda pid: (f"another sweep or reproduce is running on {root} (pid {pid}); "
                          "wait for it to end, or stop it and run this command again"))
    with lock:
        yield


def _say(phase: str, text: str) -> None:
    print(f"== {text}", file=sys.stderr, flush=True)


def _training_jobs(run_list: list[grid.Run], root: str, population_size: int | None, *,
                   write: bool = True) -> list[tuple[pool.Job, list[str]]]:
    """The training jobs and the runs each trains: one ``launchers.train`` per run, or (with a
    ``population_size``) one ``launchers.population`` per group of compatible runs (its member
    list in ROOT/populations/, its log ROOT/logs/population-<id>.log; a run that can join no
    population, and a group of one, stay on train). ``write=False`` writes no member list."""
    if population_size is None:
        return [(pool.Job(run.name, run.train_argv(), run.log()), [run.name])
                for run in run_list]
    from launchers import population, train

    keys = [population.population_key(train.run_config(r.workdir, r.task, r.method, r.seed,
                                                         r.overrides)) for r in run_list]
    out, grouped = [], set()
    for group in population.groups(run_list, keys, population_size):
        if len(group) == 1:
            continue
        names = [r.name for r in group]
        ident = hashlib.sha1(",".join(names).encode()).hexdigest()[:10]
        path = os.path.join(root, "populations", f"{ident}.json")
        if write:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            population.write_members(path, [
                {"workdir": r.workdir, "task": r.task, "method": r.method, "seed": r.seed,
                 "overrides": dict(r.overrides)} for r in group])
        log = os.path.join(root, "logs", f"population-{ident}.log")
        job = pool.Job(f"population[{','.join(names)}]",
                       pool.launcher_argv("population", members=path), log)
        out.append((job, names))
        grouped.update(names)
    out += [(pool.Job(run.name, run.train_argv(), run.log()), [run.name])
            for run in run_list if run.name not in grouped]
    return out


def _eval_job(run: grid.Run, condition: str) -> pool.Job:
    """The ``launchers.evaluate`` job of one (run, condition) pair."""
    return pool.Job(f"{run.name} eval {condition}", run.eval_argv(condition), run.log(condition))


def _record_eval(state: dict, run: grid.Run, condition: str, job: pool.Job) -> None:
    """Marks ``condition`` done in the run's sweep.json state when its evaluation exited 0 and
    wrote its file, FAILED (pointing the run's log at the evaluation's) otherwise."""
    ok = job.returncode == 0 and os.path.exists(run.eval_file(condition))
    state["eval"][condition] = "done" if ok else "FAILED"
    if not ok:
        state["log"] = job.log


def run_grid(run_list: list[grid.Run], root: str, backend, *, header: dict | None = None,
             on_phase=_say, population_size: int | None = None,
             progress_every: float | None = progress.DEFAULT_EVERY) -> dict:
    """Trains (then evaluates) every run on ``backend``; returns sweep.json's content.

    Finished runs are skipped, the others (re)started with ``train --resume``; evaluations of
    finished runs whose ``eval/<condition>.json`` is missing are run (``launchers.evaluate``).
    A run trained by its own process is evaluated as soon as its training ends, in the slot it
    trained in, and finished runs that lack evaluations are evaluated before any training: so
    each run's results exist while the rest of the grid still trains. The evaluate phase then
    runs what is left (population members, and runs whose evaluation could not run inline).
    ``ROOT/sweep.json`` is written at the start, between the phases and at the end;
    ``on_phase(phase, text)`` announces each phase (``train``, ``evaluate``). The caller holds
    the root (``holding``). ``population_size``: train compatible runs as populations of at
    most that many members (``launchers.population``) instead of one process per run.
    ``progress_every``: seconds between the progress reports of the running commands
    (``launchers.progress.GridMonitor``: one line per run, read from its metrics.csv or its
    evaluation's log, and one for the phase; None: only at the end of each phase)."""
    os.makedirs(os.path.join(root, "logs"), exist_ok=True)
    t0 = time.perf_counter()
    header = {"format": SWEEP_FORMAT, "root": os.path.abspath(root), "backend": backend.name,
              "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **(header or {})}
    states: dict[str, dict] = {}
    try:
        # 1. training: finished runs are skipped, the others (re)started with --resume.
        jobs, kinds, members = [], {}, {}
        to_train = []
        for run in run_list:
            if runs.is_finished(run.workdir):
                states[run.name] = {"status": "skipped", "log": run.log()}
                continue
            kinds[run.name] = ("resumed" if os.path.exists(runs.latest_checkpoint(run.workdir))
                               else "trained")
            to_train.append(run)
        by_name = {run.name: run for run in run_list}
        inline: dict[tuple[str, str], pool.Job] = {}  # (run, condition) -> its evaluation job

        def evaluations(run: grid.Run) -> list[pool.Job]:
            out = []
            for p in run.evaluate:
                if not os.path.exists(run.eval_file(p)):
                    inline[run.name, p] = _eval_job(run, p)
                    out.append(inline[run.name, p])
            return out

        # Finished runs missing evaluations first, then each run's training with its own after.
        for run in run_list:
            if run.name in states:
                jobs += evaluations(run)
        training = _training_jobs(to_train, root, population_size)
        for job, names in training:
            members[job.name] = names
            for name in names:
                states[name] = {"status": "running", "log": job.log}
            if len(names) == 1:
                job.then = evaluations(by_name[names[0]])
            jobs.append(job)
        _write_sweep_json(root, {**header, "state": "training"}, run_list, states)
        processes = (f" in {len(training)} processes" if len(training) != len(to_train) else "")
        conditions = sorted({p for run in run_list for p in run.evaluate})
        evaluated = (f"; each evaluated on {', '.join(conditions)} once trained"
                     if conditions else "")
        on_phase("train", f"{len(run_list)} runs in {root}: {len(run_list) - len(to_train)} "
                 f"already finished, {len(to_train)} to train{processes} on "
                 f"{backend.describe()}{evaluated}")
        if jobs:
            with progress.GridMonitor("train", to_train, progress_every), \
                    progress.GridMonitor("evaluate", [(by_name[name], p, job.log)
                                                      for (name, p), job in inline.items()],
                                         progress_every, stage_eta=False):
                backend.run(jobs)
        for job in jobs:
            for name in members.get(job.name, ()):
                ok = runs.is_finished(by_name[name].workdir)  # (a member may fail alone)
                ok = ok and (job.returncode == 0 or len(members[job.name]) > 1)
                states[name].update(status=kinds[name] if ok else "FAILED",
                                    returncode=job.returncode, seconds=job.seconds)

        # 2. evaluations of finished runs that lack them.
        eval_jobs = []
        for run in run_list:
            st = states[run.name]
            st["eval"] = {}
            for p in run.evaluate:
                if st["status"] == "FAILED":
                    st["eval"][p] = "not run"
                elif (run.name, p) in inline and inline[run.name, p].returncode is not None:
                    _record_eval(st, run, p, inline[run.name, p])
                elif os.path.exists(run.eval_file(p)):
                    st["eval"][p] = "skipped"
                else:
                    st["eval"][p] = "running"
                    eval_jobs.append((run, p, _eval_job(run, p)))
        if any(run.evaluate for run in run_list):
            _write_sweep_json(root, {**header, "state": "evaluating"}, run_list, states)
            ran = sum(job.returncode is not None for job in inline.values())
            on_phase("evaluate", f"evaluating: {len(eval_jobs)} (run, condition) pairs"
                     + (f" ({ran} evaluated as their runs finished)" if ran else ""))
            with progress.GridMonitor("evaluate", [(run, p, job.log)
                                                   for run, p, job in eval_jobs],
                                      progress_every):
                backend.run([j for _, _, j in eval_jobs])
            for run, p, job in eval_jobs:
                _record_eval(states[run.name], run, p, job)
        header.update(state="finished", seconds=time.perf_counter() - t0)
        return _write_sweep_json(root, header, run_list, states)
    except BaseException:
        for st in states.values():
            if st.get("status") == "running":
                st["status"] = "interrupted"
        header.update(state="interrupted", seconds=time.perf_counter() - t0)
        _write_sweep_json(root, header, run_list, states)
        raise


def _interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def run_interruptible(fn, root: str):
    """``fn()`` with SIGTERM raising KeyboardInterrupt; an interrupted command exits with code
    130, saying how to resume."""
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        return fn()
    except KeyboardInterrupt:
        print(f"\ninterrupted: re-run the same command to resume ({root}/sweep.json)",
              file=sys.stderr)
        sys.exit(130)


# --------------------------------------------------------------------------------------------
# Command line


def define_flags():
    from absl import flags

    flags.DEFINE_string("root", None, "sweep root: one directory per run, logs/, sweep.json")
    flags.DEFINE_list("tasks", None, "tasks (tasks.TASKS)")
    flags.DEFINE_list("methods", None, "methods: " + ", ".join(configs.ALL_METHODS))
    flags.DEFINE_list("seeds", None, "seeds (default 0, or the preset's)")
    flags.DEFINE_multi_string("grid", None, "a grid axis: KEY=V1,V2,... or "
                              "K1,K2=(a1,b1),(a2,b2),...; repeat for a product of axes")
    flags.DEFINE_enum("preset", None, sorted(PRESETS), "a paper sweep (docs/sweeps.md)")
    flags.DEFINE_float("r_sac", None, "R_SAC for every run (sets agent.r_sac; one task only)")
    flags.DEFINE_list("r_sac_from", None, "reproduce roots (r_sac.json) or finished SAC runs "
                      "to read R_SAC from, one per task")
    flags.DEFINE_list("evaluate", None, "evaluate each run, once trained, on these evaluation "
                      "conditions ('force' = force_<config.eval.force_mode>; 'all' = every "
                      "condition of the task)")
    backends.define_flags(flags, "local: concurrent runs (default every core); local Ray: its "
                          "CPUs")
    flags.DEFINE_float("progress_every", progress.DEFAULT_EVERY,
                       "seconds between progress reports of the running runs (0: only at the end "
                       "of each phase)")
    flags.DEFINE_bool("dry_run", False, "print the runs and their commands; run nothing")
    return flags.FLAGS


def plan_from_flags(FLAGS, overrides: dict[str, str]) -> tuple[list[grid.Run], dict]:
    preset = PRESETS.get(FLAGS.preset) if FLAGS.preset else None
    if preset:
        given = [n for n in ("tasks", "methods", "grid") if FLAGS[n].present]
        if len(preset["blocks"]) > 1:
            if given:
                raise common.UserError(f"--preset={FLAGS.preset} fixes --tasks/--methods/--grid;"
                                       f" drop {', '.join('--' + n for n in given)}")
            blocks = preset["blocks"]
        else:
            b_tasks, b_methods, b_grid = preset["blocks"][0]
            blocks = [(FLAGS.tasks or b_tasks, FLAGS.methods or b_methods,
                       FLAGS.grid if FLAGS["grid"].present else b_grid)]
        seeds = FLAGS.seeds or preset["seeds"]
        evaluate = FLAGS.evaluate if FLAGS["evaluate"].present else preset["evaluate"]
    else:
        if not FLAGS.tasks:
            import tasks as tasks_pkg

            raise common.UserError("--tasks is required; valid: " + ", ".join(tasks_pkg.TASKS))
        if not FLAGS.methods:
            raise common.UserError("--methods is required; valid: "
                                   + ", ".join(configs.ALL_METHODS))
        blocks = [(FLAGS.tasks, FLAGS.methods, FLAGS.grid or ())]
        seeds = FLAGS.seeds or ("0",)
        evaluate = FLAGS.evaluate
    try:
        seeds = [int(s) for s in seeds]
    except ValueError:
        raise common.UserError(f"--seeds must be integers, got {','.join(seeds)}") from None
    all_tasks = list(dict.fromkeys(t for b in blocks for t in b[0]))
    if FLAGS.r_sac is not None and FLAGS.r_sac_from:
        raise common.UserError("give --r_sac or --r_sac_from, not both")
    if FLAGS.r_sac is not None:
        if len(all_tasks) != 1:
            raise common.UserError("--r_sac is one task's return; for several tasks use "
                                   "--r_sac_from=<one reproduce root per task>")
        r_sac = {all_tasks[0]: FLAGS.r_sac}
    else:
        r_sac = grid.read_r_sac(FLAGS.r_sac_from, all_tasks)
    if "agent.r_sac" in overrides and r_sac:
        raise common.UserError("give --config.agent.r_sac or --r_sac/--r_sac_from, not both")
    if FLAGS.backend == "ray":
        backends.import_ray()
    if not FLAGS.root:
        raise common.UserError("--root is required (the sweep's directory)")
    root = os.path.abspath(FLAGS.root)
    if os.path.exists(root) and not os.path.isdir(root):
        raise common.UserError(f"--root={FLAGS.root} exists and is not a directory")
    run_list = grid.expand(blocks, seeds, root=root, fixed=overrides, r_sac=r_sac,
                           evaluate=evaluate)
    previous = read_json(os.path.join(root, "sweep.json"))
    grid.check_existing(run_list, {r["name"]: r for r in previous.get("runs", [])
                                   if isinstance(r, dict) and "name" in r})
    header = {"command": shlex.join(["python", "-m", "launchers.sweep"] + sys.argv[1:]),
              "preset": FLAGS.preset, "blocks": [list(map(list, b)) for b in blocks],
              "seeds": seeds, "fixed_overrides": dict(overrides),
              "r_sac": r_sac, "evaluate": list(evaluate or [])}
    return run_list, header


def main(argv, overrides: dict[str, str]):
    del argv  # (positional arguments are refused by common.main_with_errors)
    run_list, header = plan_from_flags(FLAGS, overrides)
    if FLAGS.dry_run:
        size = backends.population_size(FLAGS)
        if size is None:
            for run in run_list:
                print(f"{run.name}\n  {shlex.join(run.train_argv())}")
                for p in run.evaluate:
                    print(f"  {shlex.join(run.eval_argv(p))}")
        else:  # the training jobs (finished runs are skipped), then the evaluations
            todo = [r for r in run_list if not runs.is_finished(r.workdir)]
            for job, _ in _training_jobs(todo, os.path.abspath(FLAGS.root), size, write=False):
                print(f"{job.name}\n  {shlex.join(job.argv)}")
            for run in run_list:
                for p in run.evaluate:
                    print(f"{run.name}: {shlex.join(run.eval_argv(p))}")
        print(f"{len(run_list)} runs")
        return
    root = os.path.abspath(FLAGS.root)
    backend = backends.from_flags(FLAGS)
    try:
        with holding(root):
            size = backends.population_size(FLAGS)
            result = run_interruptible(
                lambda: run_grid(run_list, root, backend, header=header, population_size=size,
                                 progress_every=FLAGS.progress_every),
                FLAGS.root)
    finally:
        backend.close()
    print(summary_table(result["runs"]))
    evals = eval_table(result["runs"])
    if evals:
        print("\n" + evals)
    bad = failed(result["runs"])
    print(f"\n{len(result['runs'])} runs: " + ", ".join(f"{n} {s}" for s, n in
                                                       sorted(result["counts"].items()))
          + f"; sweep.json: {os.path.join(root, 'sweep.json')}")
    if evals:
        print("tables and figures: python -m launchers.report "
              f"--runs={shlex.quote(os.path.join(root, '*'))} "
              f"--out={shlex.quote(os.path.join(root, 'report'))}")
    print(f"TensorBoard: tensorboard --logdir {shlex.quote(root)}")
    if bad:
        print("FAILED: " + ", ".join(r["name"] for r in bad))
        sys.exit(1)


FLAGS = None

if __name__ == "__main__":
    FLAGS = define_flags()
    common.main_with_errors(main, config_overrides=True)
