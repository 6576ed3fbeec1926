"""The paper's whole protocol for one task: ``python -m launchers.reproduce --task=nav2d``.

1. train SAC (seed 0) and measure R_SAC: the mean return of its final policy in
   ``config.r_sac_episodes`` (20) fresh stochastic episodes on the training task, the kind of
   episode SMERL's gate judges (``runs.r_sac_record``; docs/protocol.md);
2. train every method × seed (SMERL's threshold = R_SAC − ε, ε = eps_fraction·|R_SAC|), two runs
   side by side on two cores;
3. evaluate every run on every evaluation condition of the task (the few-shot selection of the
   official SMERL repository), each run as soon as it is trained (in the slot it trained in,
   so a long grid's finished runs have their results while the rest trains); this stage then
   evaluates what is left;
4. record every latent of SMERL seed 0 on the training task and on one perturbed level;
5. report: robustness curves, per-latent tables, sub-optimality figure, latent paths.

Reproduce is a preset of the sweep machinery (launchers/sweep.py ``run_grid``, launchers/grid.py)
plus its R_SAC stage: stages 1 and 2-3 are grids of runs run, logged, evaluated and recorded in
``ROOT/sweep.json`` the way a sweep's are, on the local pool (``--parallel`` runs at a time) or on
Ray (``--backend=ray``), one reproduce or sweep at a time per root (``ROOT/.sweep.lock``). Runs
sit at the preset's point, so their names are ``ROOT/<method>-s<seed>`` (grid.run_name without a
task or a grid point); logs ``ROOT/logs/<name>.log`` and ``<name>.eval-<condition>.log``.

Resumable: finished stages are skipped (finished runs are not retrained, killed runs resume from
their checkpoints, existing evaluations and recordings are kept). ``--preset=demo`` is the small
budget of ``make demo``; ``--preset=paper`` the paper's budgets.

``--config.X=...`` is passed to every training run (SAC seed 0 included) whose method's config has
the key, and wins over the preset's value (``--config.total_steps=5000`` replaces the demo's
budget); since the run's config.json holds the evaluation settings, ``--config.eval.X`` reaches
the evaluation stage too. Every override is checked against the config of each method to train
before anything runs: a key that no such method has, or a bad value, ends in one error line.
``task``, ``method``, ``seed`` (use the flags), ``agent.r_sac`` and ``agent.threshold`` (reproduce
measures R_SAC itself; SMERL's threshold follows from it) are refused. A run directory that holds
a run trained with another value of an overridden key is refused too.
"""

from __future__ import annotations

import dataclasses
import os
import shlex
import sys
import time

import numpy as np
from absl import flags

import tasks
from launchers import backends, common, configs, grid, progress, runs, sweep

FLAGS = flags.FLAGS

# Per task: demo budgets that finish the whole pipeline in about 10 minutes on 2 cores.
# Every method on 3 seeds, so that the demo's conclusion is a claim across seeds, not one seed's
# float rounding; trained as populations (launchers.population: one process for SAC seeds 1-2,
# one for the twelve K = 5 runs, about 2x the agent-steps per CPU-second of standalone runs
# here) unless --trainer is given; 10k env steps each, evaluated on the barrier from one
# side, so that the whole demo, install included, ends within 10 minutes on a 2-core machine
# (both sides took 9m50s: results/demo_nav2d/README.md).
DEMO = {
    "nav2d": dict(total_steps=10_000, seeds=(0, 1, 2),
                  methods=("sac", "sac_k", "diayn", "sac_diayn", "smerl"),
                  eval={}, conditions=("barrier_plus",),
                  record=("barrier_plus", 0.1), population_size=15),
}
#: ``reproduce(population_size=PRESET)``: the preset's trainer (the demo's populations; the
#: paper preset's one process per run)
PRESET = "preset"
PAPER_SEEDS = (0, 1, 2)
# Config keys reproduce sets itself: a --config override of them is refused.
FIXED_KEYS = {
    "task": "use --task", "method": "use --methods", "seed": "use --seeds",
    "agent.r_sac": "reproduce measures R_SAC itself (stage 1)",
    "agent.threshold": "SMERL's threshold is R_SAC - eps_fraction*|R_SAC| with the measured R_SAC",
}


def training_overrides(task: str, methods, preset: dict, user: dict,
                       budget: int | None = None) -> dict[str, dict]:
    """Per method: the ``--config`` overrides of its training runs, the preset's and then the
    user's (a user value wins over the preset's), checked against that method's config.
    ``budget``: the task's budget in env steps instead of the paper's; each method trains it
    times its budget factor (RARL 5x), as ``total_steps`` (refused beside a
    ``--config.total_steps``).

    A user key is passed to the methods whose config has it (a note names the others); a key that
    none of ``methods`` has, a bad value, or a key in ``FIXED_KEYS`` raises UserError."""
    if budget is not None:
        if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
            raise common.UserError(f"--budget={budget!r} is out of range; valid: a number of "
                                   "env steps >= 1")
        if "total_steps" in user:
            raise common.UserError("--budget and --config.total_steps both set the budget: "
                                   "give one (--budget scales with each method's budget "
                                   "factor, --config.total_steps sets every run's)")
    for key in user:
        if key in FIXED_KEYS:
            raise common.UserError(f"reproduce does not take --config.{key}: {FIXED_KEYS[key]}")
    methods = tuple(dict.fromkeys(methods))
    base = {m: configs.get_config(task, m) for m in methods}
    for key, text in user.items():
        if not any(common.has_key(c, key) for c in base.values()):
            common.apply_overrides(configs.get_config(task, methods[0]), {key: text})  # raises
    out = {}
    for m in methods:
        overrides = {k: str(v) for k, v in preset.items()}
        if budget is not None:
            from launchers import methods as methods_

            overrides["total_steps"] = str(budget * methods_.get(m).budget_factor)
        overrides.update({k: v for k, v in user.items() if common.has_key(base[m], k)})
        try:
            config = common.apply_overrides(base[m], overrides)
            runs.check_config(config)  # ranges and the agent's config, as train checks them
        except (common.UserError, ValueError, TypeError) as e:
            raise common.UserError(f"{e} (in the {m} runs)") from None
        out[m] = overrides
    for key in user:
        missing = [m for m in methods if not common.has_key(base[m], key)]
        if missing:
            print(f"note: config.{key} does not exist for {', '.join(missing)}; not passed to "
                  "their runs", file=sys.stderr)
    return out


def _default_methods() -> tuple[str, ...]:
    from launchers import methods

    return methods.PAPER_METHODS


def plan(task: str, preset: str, methods=None, seeds=None) -> dict:
    if preset == "demo":
        if task not in DEMO:
            raise common.UserError(f"no demo preset for {task}; valid: {', '.join(DEMO)}")
        p = DEMO[task]
        overrides = {"total_steps": p["total_steps"]}
        overrides.update({f"eval.{k}": v for k, v in p["eval"].items()})
        default_methods, default_seeds, rec = p["methods"], p["seeds"], p["record"]
        conditions, size = p["conditions"], p.get("population_size")
    else:
        size = None
        overrides, default_methods = {}, _default_methods()
        default_seeds, rec = PAPER_SEEDS, configs.PROTOCOLS[task].record
        conditions = tuple(configs.eval_conditions(task))
    methods = tuple(methods or default_methods)
    for m in methods:
        common.check_choice("method", m, configs.ALL_METHODS)
    try:
        seeds = tuple(int(s) for s in (seeds or default_seeds))
    except ValueError:
        raise common.UserError(f"--seeds must be integers, got {seeds}") from None
    return {"overrides": overrides, "methods": methods, "seeds": seeds, "record": rec,
            "conditions": conditions, "population_size": size}


def grid_runs(root: str, task: str, pairs, overrides: dict, *, r_sac: float | None = None,
              conditions=()) -> list[grid.Run]:
    """The runs of (method, seed) ``pairs`` at the preset's point (no grid axis: the names are
    ``<method>-s<seed>``), each with its method's overrides; ``agent.r_sac`` for the non-RARL
    ones once R_SAC is known."""
    out = []
    for method, seed in pairs:
        out += grid.expand([((task,), (method,), ())], [seed], root=root,
                           fixed=overrides[method], evaluate=conditions,
                           r_sac=None if r_sac is None else {task: r_sac},
                           task_in_name=False, needs_r_sac=r_sac is not None)
    return out


def reproduce(task: str, *, preset: str = "paper", root: str | None = None, methods=None,
              seeds=None, parallel: int | None = None, config_overrides: dict | None = None,
              backend=None, population_size: int | str | None = PRESET,
              progress_every: float | None = progress.DEFAULT_EVERY,
              budget: int | None = None) -> dict:
    """The protocol (module docstring) on ``backend`` (default: the local pool, ``parallel``
    runs at a time), through the same grid runner as launchers.sweep; ``population_size``:
    stage 2 trains compatible runs as populations (launchers.population) of at most that
    many members (None: one process per run; ``PRESET``: the preset's, populations of 15 for
    the demo, one process per run for the paper preset). ``progress_every``: seconds between
    the progress reports of the running runs (sweep.run_grid). ``budget``: the task's budget
    in env steps instead of the paper's, scaled by each method's budget factor
    (``training_overrides``)."""
    common.check_choice("task", task, tasks.TASKS)
    root = root or os.path.join("runs", task)
    if os.path.exists(root) and not os.path.isdir(root):
        raise common.UserError(f"--root {root} exists and is not a directory")
    if parallel is not None and parallel < 1:
        raise common.UserError(f"--parallel={parallel} is out of range; valid: >= 1 (default: "
                               "every core)")
    p = plan(task, preset, methods, seeds)
    if population_size == PRESET:
        population_size = p["population_size"]
    user_overrides = dict(config_overrides or {})
    overrides = training_overrides(task, ("sac", "smerl") + p["methods"], p["overrides"],
                                   user_overrides, budget=budget)
    pairs = [(m, s) for m in p["methods"] for s in p["seeds"]]
    first = grid_runs(root, task, [("sac", 0)], overrides)
    grid.check_existing(first + grid_runs(root, task, [x for x in pairs if x != ("sac", 0)],
                                          overrides))
    backend = backend or backends.LocalBackend(parallel)
    print(f"reproduce {task} ({preset} preset): {len(p['methods'])} methods "
          f"({', '.join(p['methods'])}) x {len(p['seeds'])} seeds "
          f"({', '.join(map(str, p['seeds']))}) in {root} on {backend.describe()}; conditions "
          f"{', '.join(p['conditions'])}. Stages: SAC seed 0 and R_SAC, training, evaluation, "
          "recordings, report", file=sys.stderr, flush=True)
    with sweep.holding(root):
        return sweep.run_interruptible(
            lambda: _stages(task, preset, root, p, overrides, user_overrides, first, pairs,
                            population_size,
                            backend, progress_every), root)


def _cell(level_mean: dict | None) -> str:
    """A level-mean with its 95% interval over seeds where it has one: ``-25.7 [-30.1, -20.2]``."""
    if not level_mean or level_mean.get("mean") is None:
        return "-"
    text = f"{level_mean['mean']:.1f}"
    ci = level_mean.get("ci95")
    if ci and None not in ci:
        text += f" [{ci[0]:.1f}, {ci[1]:.1f}]"
    return text


def _gate_cell(group: dict) -> str:
    """The group's gate health: the mean share of its runs' training episodes at or above the
    threshold over the last 20% of env steps, and the seeds whose gate never opened."""
    health = [h for h in group.get("gate") or [] if h]
    if not health:
        return "-"
    shares = [h["over_last"] for h in health if h.get("over_last") is not None]
    text = f"{100 * sum(shares) / len(shares):.0f}%" if shares else "?"
    never = group.get("gate_never_opened") or []
    if never:
        text += f", never opened: seed {', '.join(map(str, never))}"
    return text


def results_table(report_dir: str, task: str, conditions) -> str:
    """The table a reproduce ends with, from the report's ``aggregate_<task>_<condition>.json``:
    per method (a report group), its seeds and its level-mean reported return on each
    condition (mean over seeds, with the 95% interval over seeds where there are enough), and
    its gate health; "" when the report holds no condition."""
    groups: dict[str, dict] = {}
    found = []
    for c in conditions:
        path = os.path.join(report_dir, f"aggregate_{task}_{c}.json")
        data = sweep.read_json(path)
        if not data.get("groups"):
            continue
        found.append(c)
        for g in data["groups"]:
            entry = groups.setdefault(g["id"], {"label": g.get("label", g["id"]),
                                                "seeds": g.get("seeds") or [], "cells": {},
                                                "gate": _gate_cell(g)})
            entry["cells"][c] = _cell(g.get("level_mean"))
    if not found:
        return ""
    header = ["method", "seeds", *found, "gate open (last 20%)"]
    rows = [[g["label"], ",".join(map(str, g["seeds"])),
             *[g["cells"].get(c, "-") for c in found], g["gate"]] for g in groups.values()]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    fmt = lambda r: "  ".join(  # noqa: E731
        f"{v:<{w}}" if i in (0, 1, len(r) - 1) else f"{v:>{w}}"
        for i, (v, w) in enumerate(zip(r, widths, strict=True))).rstrip()
    return "\n".join(["level-mean reported return per condition (mean over seeds [95% interval "
                      "over seeds]; higher is better):", fmt(header), *map(fmt, rows)])


def _run_scores(run_dirs, conditions, max_steps: int) -> dict:
    """Per method, per seed, per condition: the level-mean reported return and, from the
    reported episodes' lengths (an episode ending before ``max_steps`` reached the goal), the
    largest level up to which every level was passed (-inf: not even the first; None where the
    file has no lengths), and how many levels were passed."""
    out: dict = {}
    for d in run_dirs:
        config = sweep.read_json(os.path.join(d, "config.json"))
        method, seed = config.get("method"), config.get("seed")
        for c in conditions:
            data = sweep.read_json(os.path.join(d, "eval", f"{c}.json"))
            levels = data.get("per_level") or []
            if not levels:
                continue
            lengths = [lv.get("report_lengths") for lv in levels]
            upto = passed = None
            if all(n is not None for n in lengths):  # (files written before they were kept)
                ok = [all(n < max_steps for n in ns) for ns in lengths]
                passed = sum(ok)
                upto = float("-inf")
                for lv, good in zip(levels, ok, strict=True):
                    if not good:
                        break
                    upto = lv["level"]
            out.setdefault(method, {}).setdefault(seed, {})[c] = {
                "level_mean": float(np.mean([lv["reported_return"] for lv in levels])),
                "passed_up_to": upto, "passed": passed, "levels": len(levels)}
    return out


def _separation(a: list[float], b: list[float], above: str, below: str) -> str:
    """``above`` where every seed of A beats every seed of B, ``below`` where every seed of B
    beats every seed of A, else "seeds overlap"."""
    if min(a) > max(b):
        return f"{above} on every seed"
    if max(a) < min(b):
        return f"{below} on every seed"
    return "seeds overlap"


def seed_claims(run_dirs, task: str, conditions, focus: str = "smerl") -> str:
    """What the runs show across seeds, with every seed's numbers: per condition, each
    method's per-seed level-mean and (nav2d: an episode ends early only at the goal) the level
    up to which every level was passed; then ``focus`` against each other method, "... on
    every seed" only where its worst seed beats the other's best (the one claim 3 seeds allow
    without a model of the noise; an exact permutation test over seed labels gives it
    p = 0.10 with 3 seeds each). "" without evaluations."""
    scores = _run_scores(run_dirs, conditions, tasks.spec(task).episode_steps)
    if not scores:
        return ""
    goal = task == "nav2d" and all(x[c]["passed_up_to"] is not None for by in scores.values()
                                   for x in by.values() for c in x)
    fmt_d = lambda d: "none" if d == float("-inf") else f"{d:g}"  # noqa: E731
    lines = ["every seed: level-mean reported return" + (
        " (passes every level up to D)" if goal else "")]
    for c in conditions:
        lines.append(f"  {c}")
        for method, by_seed in scores.items():
            cells = [f"s{seed} {x[c]['level_mean']:.1f}"
                     + (f" (D {fmt_d(x[c]['passed_up_to'])})" if goal else "")
                     for seed, x in sorted(by_seed.items()) if c in x]
            if cells:
                lines.append(f"    {method:<10} " + ", ".join(cells))
    if focus in scores and len(scores) > 1:
        lines.append(f"{focus} against each method (every seed of one beyond every seed of "
                     "the other, or not):")
        for c in conditions:
            mine = [x[c] for x in scores[focus].values() if c in x]
            for method, by_seed in scores.items():
                theirs = [x[c] for x in by_seed.values() if c in x]
                if method == focus or not mine or not theirs:
                    continue
                text = f"  {c:<14} {method:<10} level-mean " + _separation(
                    [x["level_mean"] for x in mine], [x["level_mean"] for x in theirs],
                    "higher", "lower")
                if goal:
                    text += "; passes " + _separation(
                        [x["passed_up_to"] for x in mine], [x["passed_up_to"] for x in theirs],
                        "further", "less far")
                lines.append(text)
    seeds = {s for by_seed in scores.values() for s in by_seed}
    if len(seeds) < 3:
        lines.append(f"({len(seeds)} seed(s): no claim across seeds can be made)")
    lines.append("Numbers repeat bit for bit only on the same CPU model; what holds on every "
                 "seed is what to expect on another machine.")
    return "\n".join(lines)


def _stages(task, preset, root, p, overrides, user_overrides, first, pairs, population_size,
            backend, progress_every=progress.DEFAULT_EVERY) -> dict:
    t0 = time.perf_counter()
    stage = lambda s: print(f"\n== {s} ({time.perf_counter() - t0:.0f}s)", file=sys.stderr,
                            flush=True)
    header = {"command": shlex.join(["python", "-m", "launchers.reproduce"] + sys.argv[1:]),
              "preset": preset, "task": task, "fixed_overrides": user_overrides}

    # 1. SAC seed 0 -> R_SAC
    stage("1/5 train SAC seed 0 and measure R_SAC")
    done = sweep.run_grid(first, root, backend, header=header, on_phase=lambda *a: None,
                          progress_every=progress_every)
    if sweep.failed(done["runs"]):
        raise common.UserError(f"SAC training failed; see {first[0].log()}")
    sac_dir = first[0].workdir
    eps = common.apply_overrides(configs.get_config(task, "smerl"),
                                 overrides["smerl"]).agent.eps_fraction
    record_ = runs.r_sac_record(runs.read_final(sac_dir), task, eps, sac_dir)
    if record_["episodes"] < runs.R_SAC_MIN_EPISODES:
        print(f"warning: R_SAC from {record_['episodes']} stochastic episodes (fewer than "
              f"{runs.R_SAC_MIN_EPISODES}: config.r_sac_episodes was lowered)", file=sys.stderr)
    r_sac = record_["r_sac"]
    common.atomic_write_json(os.path.join(root, "r_sac.json"), record_)
    print(f"R_SAC = {r_sac:.3f} (mean of {record_['episodes']} stochastic episodes; median "
          f"{record_['stochastic_median']:.3f}, std {record_['stochastic_std']:.3f}; "
          f"deterministic {record_['deterministic_return']:.3f}); SMERL threshold = "
          f"{record_['threshold']:.3f}", file=sys.stderr)

    # 2. every method x seed (SAC seed 0 as trained in stage 1), 3. evaluated on every condition
    conditions = list(p["conditions"])
    run_list = [dataclasses.replace(first[0], evaluate=tuple(conditions)) if pair == ("sac", 0)
                else grid_runs(root, task, [pair], overrides, r_sac=r_sac,
                               conditions=conditions)[0] for pair in pairs]
    titles = {"train": f"2/5 train {len(p['methods'])} methods x {len(p['seeds'])} seeds "
                       "(each evaluated as soon as it is trained)",
              "evaluate": f"3/5 evaluate the finished runs on {', '.join(conditions)}"}
    result = sweep.run_grid(run_list, root, backend, header={**header, "r_sac": {task: r_sac}},
                            on_phase=lambda phase, text: (stage(titles[phase]),
                                                          print(f"  {text}", file=sys.stderr)),
                            population_size=population_size, progress_every=progress_every)
    failed = sweep.failed(result["runs"])
    run_dirs = [run.workdir for run in run_list if runs.is_finished(run.workdir)]

    # 4. recordings of SMERL seed 0 (or the first latent method)
    stage("4/5 record every latent")
    from launchers import record

    rec_dir = next((d for d in run_dirs if os.path.basename(d).startswith("smerl-")),
                   run_dirs[0] if run_dirs else None)
    recordings = []
    if rec_dir is not None:
        for pert, level in ((None, 0.0), p["record"]):
            path = record.default_path(rec_dir, pert, level)
            if not os.path.exists(path):
                record.record(rec_dir, pert, level)
            recordings.append(path)

    # 5. report
    stage("5/5 report")
    from launchers import report

    out = os.path.join(root, "report")
    written = report.make(run_dirs, out)
    summary = {"task": task, "preset": preset, "root": root, "r_sac": r_sac,
               "config_overrides": user_overrides,
               "runs": run_dirs, "failed": [r["name"] for r in failed], "report": out,
               "figures": written["png"], "recordings": recordings,
               "seconds": time.perf_counter() - t0}
    common.atomic_write_json(os.path.join(root, "reproduce.json"), summary)
    # The end summary: what the user came for, and where the rest is (not report.md itself).
    seconds = time.perf_counter() - t0
    print(f"\n{task} ({preset} preset): {len(run_dirs)} runs, seeds "
          f"{', '.join(map(str, p['seeds']))}; R_SAC = {r_sac:.3f} (SMERL threshold "
          f"{record_['threshold']:.3f}); {progress.format_eta(seconds)}")
    table = results_table(out, task, conditions)
    if table:
        print("\n" + table)
    claims = seed_claims(run_dirs, task, conditions)
    if claims:
        print("\n" + claims)
    if failed:
        print("\nFAILED runs: " + ", ".join(f"{r['name']} (log {r['log']})" for r in failed))
    figures = sorted({os.path.basename(f).split("_")[0] + "_*" for f in written["png"]})
    print(f"\nreport:      {os.path.join(out, 'report.md')} (every table: per level, per "
          "latent, statistics)")
    print(f"figures:     {out}/ ({len(written['png'])} .png: {', '.join(figures)})")
    for i, path in enumerate(recordings):
        print(f"{'recordings:' if i == 0 else '':<12} rerun {path}")
    print(f"TensorBoard: tensorboard --logdir {root}")
    return summary


def define_flags() -> None:
    """Command-line flags; defined only when this module is the program (not when imported)."""
    flags.DEFINE_string("task", None, "task name")
    flags.DEFINE_enum("preset", "paper", ["paper", "demo"], "budgets: the paper's, or the demo's")
    flags.DEFINE_string("root", None, "directory holding every run (default runs/<task>)")
    flags.DEFINE_list("methods", None, "methods (default: the preset's)")
    flags.DEFINE_list("seeds", None, "seeds (default: the preset's)")
    backends.define_flags(flags, "concurrent runs (default: every core); local Ray: its CPUs")
    flags.DEFINE_integer("budget", None, "the task's budget in env steps instead of the paper's "
                         "(each method trains it times its budget factor: RARL 5x)")
    flags.DEFINE_float("progress_every", progress.DEFAULT_EVERY,
                       "seconds between progress reports of the running runs (0: only at the end "
                       "of each stage)")


def main(argv, overrides: dict[str, str]):
    del argv  # (positional arguments are refused by common.main_with_errors)
    if not FLAGS.task:
        raise common.UserError("--task is required; valid: " + ", ".join(tasks.TASKS))
    backend = None
    if FLAGS.backend == "ray":  # (the local pool is built by reproduce, after every check)
        backend = backends.from_flags(FLAGS)
    try:
        summary = reproduce(FLAGS.task, preset=FLAGS.preset, root=FLAGS.root,
                            methods=FLAGS.methods, seeds=FLAGS.seeds, parallel=FLAGS.parallel,
                            config_overrides=overrides, backend=backend,
                            population_size=(backends.population_size(FLAGS)
                                             if FLAGS["trainer"].present else PRESET),
                            progress_every=FLAGS.progress_every, budget=FLAGS.budget)
    finally:
        if backend is not None:
            backend.close()
    if summary["failed"]:
        sys.exit(1)


if __name__ == "__main__":
    define_flags()
    common.main_with_errors(main, config_overrides=True)
