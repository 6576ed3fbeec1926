"""Few-shot evaluation of a trained run on a perturbation grid (the paper's protocol).

    python -m launchers.evaluate --workdir=DIR --perturbation=force_sustained   # or =all

``--perturbation`` names an evaluation condition (the task's protocol row in
launchers/configs.py, ``PROTOCOLS[task].eval_conditions``: a perturbation with its options,
e.g. ``force_pulse`` / ``force_sustained``), ``all`` (every condition of the task) or, by
default, the run's ``config.eval.perturbations``; the plain name ``force`` means
``force_<config.eval.force_mode>``. For each level, each latent runs ``n_select`` deterministic
episodes; the best latent (highest mean) then runs ``n_report`` fresh episodes, whose mean is
the reported return. Also measures every latent on the unperturbed task (for the
sub-optimality figure). Writes ``DIR/eval/<condition>.json`` (atomically); levels are spread over
every core. Defaults come from the run's ``config.eval``; the level grids are the task's
(``tasks.levels``, its spec's).

Budgeted selection (opt-in; docs/protocol.md, "Budgeted selection"):

    python -m launchers.evaluate --workdir=DIR --perturbation=wall --selection=halving --budget=10

spends at most ``--budget`` selection episodes in all (default K × n_select, the default
protocol's), chosen by ``--selection`` (``exhaustive``, ``halving``, ``ucb``), then reports
``n_report`` fresh episodes of the selected latent as usual. It writes
``DIR/eval/budget/<condition>.<selection>-<budget>.json`` (outside ``eval/*.json``, which the
report reads as conditions), with the strategy, the budget, the episodes spent on each latent and
the selected latent per level; without ``--selection`` nothing changes.
"""

from __future__ import annotations

import functools
import os
import sys
import time

from absl import flags

import tasks
from launchers import common, configs, runs
from launchers.progress import LevelLines, format_eta
from smerl_dmc import evaluation, files, metrics

FLAGS = flags.FLAGS


def eval_path(workdir: str, condition: str) -> str:
    return os.path.join(workdir, "eval", f"{condition}.json")


def budget_eval_path(workdir: str, condition: str, selection: str, budget: int) -> str:
    return os.path.join(workdir, "eval", "budget", f"{condition}.{selection}-{int(budget)}.json")


def check_selection(selection, budget, num_latents: int | None = None) -> None:
    """Refuses, in one line naming what is valid, ``--budget`` without ``--selection``, an
    unknown strategy and (given the run's K) a budget the strategy cannot spend."""
    if selection is None:
        if budget is not None:
            raise common.UserError("--budget needs --selection (valid: "
                                   + ", ".join(evaluation.SELECTION_STRATEGIES) + ")")
        return
    try:
        evaluation.check_budget(selection, 1 if budget is None else budget,
                                1 if num_latents is None else num_latents)
    except ValueError as e:
        raise common.UserError(f"--selection={selection} --budget={budget}: {e}") from None


def resolve(config, name: str) -> str:
    """The evaluation condition ``name`` means for this run (UserError naming the valid ones)."""
    try:
        return configs.resolve_condition(config.task, name, config.eval.force_mode)
    except ValueError as e:
        raise common.UserError(str(e)) from None


def selected_conditions(config, name: str | None) -> list[str]:
    """``name`` (a condition or alias), ``'all'`` (every condition of the task) or ``None``
    (the run's ``config.eval.perturbations``), as condition names without repeats."""
    if name == "all":
        return list(configs.eval_conditions(config.task))
    names = [name] if name is not None else list(config.eval.perturbations)
    return list(dict.fromkeys(resolve(config, n) for n in names))


def check_counts(n_select, n_report, workers) -> None:
    """Refuses episode counts below 1 and negative worker counts (0 = every core)."""
    for name, value, low in (("n_select", n_select, 1), ("n_report", n_report, 1),
                             ("workers", workers, 0)):
        if value < low:
            raise common.UserError(f"--{name}={value} is out of range; valid: >= {low}"
                                   + (" (0 = every core)" if name == "workers" else ""))


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity; ``os.cpu_count()`` without one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def resolve_workers(workers: int, levels: int) -> int:
    """The evaluation's worker processes: ``workers`` (0 = every core), at most the cores this
    process may use and at most the levels (one worker evaluates one level at a time; each
    holds its own policy and environments, hundreds of MB for a locomotion run, and more
    workers than cores only share them, slower). A request above that is capped, saying so in
    one line."""
    cores = usable_cores()
    resolved = max(1, min(workers or cores, cores, levels))
    if workers and resolved < workers:
        limits = [f"{cores} core{'s' if cores != 1 else ''} here"] if workers > cores else []
        if workers > levels:
            limits.append(f"{levels} level{'s' if levels != 1 else ''} to evaluate")
        print(f"note: {workers} evaluation workers capped at {resolved} ({' and '.join(limits)})",
              file=sys.stderr, flush=True)
    return resolved


def check_output_dir(directory: str) -> None:
    """Refuses, before any episode runs, an output directory that cannot be written: one under
    a file (UserError, exit 2), or a read-only or unwritable one (OSError naming it, exit 1)."""
    try:
        files.check_output_dir(directory)
    except files.NotADirectory as e:
        raise common.UserError(f"cannot write the evaluation: {e}") from None


def evaluate(workdir: str, condition: str, *, n_select=None, n_report=None, workers=None,
             force: bool = False, progress: bool = True, selection: str | None = None,
             budget: int | None = None) -> dict:
    """Evaluates the finished run in ``workdir`` on one evaluation condition (or the alias
    ``force``) and writes ``eval/<condition>.json``; an existing file is returned unless
    ``force``. With ``selection`` (and ``budget``, default K × n_select), the budgeted
    selection phase instead, written to ``eval/budget/<condition>.<selection>-<budget>.json``."""
    config = runs.load_run_config(workdir)
    runs.read_final(workdir)  # refuses unfinished runs
    condition = resolve(config, condition)
    perturbation, cond_options = configs.eval_conditions(config.task)[condition]
    check_selection(selection, budget)
    agent = None
    if selection is None:
        path = eval_path(workdir, condition)
    else:  # the budget's default and its check need the run's K
        agent = runs.load_policy(workdir)
        k = int(agent.num_latents)
        n = int(config.eval.n_select if n_select is None else n_select)
        budget = k * n if budget is None else int(budget)
        check_selection(selection, budget, k)
        path = budget_eval_path(workdir, condition, selection, budget)
    if os.path.exists(path) and not force:
        out = common.read_json(path, f"the {condition} evaluation",
                               "evaluate again with --force (it replaces the file)")
        if not isinstance(out, dict):
            raise common.UserError(f"{path} is not an evaluation (a JSON object); evaluate "
                                   "again with --force (it replaces the file)")
        if progress:
            print(f"{path} exists: kept (--force evaluates again)", file=sys.stderr)
        return out
    check_output_dir(os.path.dirname(path))  # before the work, not after it
    n_select = int(config.eval.n_select if n_select is None else n_select)
    n_report = int(config.eval.n_report if n_report is None else n_report)
    workers = int(config.eval.workers if workers is None else workers)
    check_counts(n_select, n_report, workers)
    robot = config.env.get("robot", "dm")  # the run's robot (tasks.load option)
    levels = [float(x) for x in tasks.levels(config.task, perturbation, robot)]
    workers = resolve_workers(workers, len(levels))
    options = {**tasks.options(config.task, perturbation), **cond_options}
    options.pop("backend")  # the run's config.env decides the backend (and the robot)
    options.pop("robot", None)
    make_env = runs.eval_env_factory(config, perturbation, **cond_options)
    make_policy = functools.partial(runs.load_policy, workdir)
    # Loaded here first: an unreadable policy.pt is one clear error, not one per worker process.
    agent = agent or runs.load_policy(workdir)
    label = f"{config.task}/{config.method}/s{config.seed} {condition}"
    if selection is not None:
        label += f" ({selection}, budget {budget})"
    t0 = time.perf_counter()
    if progress:  # the first line, before the workers take their time to start
        episodes = (f"{budget} selection episodes in all" if selection is not None
                    else f"{n_select} selection episode{'s' if n_select != 1 else ''} per latent")
        print(f"[eval {label}] {len(levels)} levels x {int(agent.num_latents)} latents "
              f"({episodes}, then {n_report} reported); starting {workers} worker "
              f"process{'es' if workers != 1 else ''} (each loads the policy and builds its "
              "environments first)", file=sys.stderr, flush=True)
    report = LevelLines(label, levels, workers) if progress else None

    out = evaluation.evaluate_perturbation(
        make_env, levels, make_policy=make_policy, n_select=n_select, n_report=n_report,
        seed=int(config.eval.seed), workers=workers, progress=report,
        **({} if selection is None else {"selection": selection, "budget": budget}))
    # Every latent on the unperturbed task: sub-optimality of the selected latents (Figure 8).
    if progress:
        print(f"[eval {label}] every latent on the unperturbed task ({n_select} episode"
              f"{'s' if n_select != 1 else ''} each, for the sub-optimality figure)",
              file=sys.stderr, flush=True)
    base = evaluation.evaluate_level(runs.eval_env_factory(config, None), agent, 0.0,
                                     evaluation.UNPERTURBED_LEVEL,
                                     n_select=n_select, n_report=1, seed=int(config.eval.seed))
    out.update({
        "task": config.task, "method": config.method, "seed": int(config.seed),
        "condition": condition, "perturbation": perturbation, "perturbation_options": options,
        # exact best returns behind the level grid, where the task knows them (nav2d barrier)
        "reference_returns": tasks.reference_returns(config.task, perturbation, levels),
        "unperturbed_select_means": base["select_means"],
        "unperturbed_select_returns": base["select_returns"],
    })
    if selection is not None:
        os.makedirs(os.path.dirname(path), exist_ok=True)
    common.atomic_write_json(path, out)
    events = _write_tensorboard(workdir, path, out)
    if progress:
        returns = out["reported_return"]
        print(f"[eval {label}] wrote {path}: level-mean reported return "
              f"{sum(returns) / len(returns):.2f} over {len(returns)} levels "
              f"({out['env_steps']} env steps, {out['env_steps_per_second']:.0f} steps/s, "
              f"{format_eta(time.perf_counter() - t0)})"
              + (f"; TensorBoard: {events}" if events else ""), file=sys.stderr, flush=True)
    return out


def _write_tensorboard(workdir: str, path: str, out: dict) -> str | None:
    """The evaluation's TensorBoard events in the run's ``DIR/tb`` (``eval/<condition>/...``,
    ``smerl_dmc.metrics.write_eval_events``); the directory, or None when tensorboard is not
    installed or the events cannot be written (a warning: the eval JSON is what counts)."""
    name = os.path.splitext(os.path.relpath(path, os.path.join(workdir, "eval")))[0]
    try:
        env_steps = int(runs.read_final(workdir).get("env_steps") or 0)
        return metrics.write_eval_events(os.path.join(workdir, "tb"), name, out,
                                         env_steps=env_steps)
    except (OSError, ValueError, TypeError, common.UserError) as e:
        print(f"warning: the TensorBoard events of {path} were not written ({e})",
              file=sys.stderr)
        return None


def define_flags() -> None:
    """Command-line flags; defined only when this module is the program (not when imported)."""
    flags.DEFINE_string("workdir", None, "a finished training run directory")
    flags.DEFINE_string("perturbation", None,
                        "evaluation condition (e.g. obstacle, force_pulse, force_sustained, "
                        "motor; 'force' = force_<config.eval.force_mode>), or 'all' (every "
                        "condition of the task); default: the run's config.eval.perturbations")
    flags.DEFINE_integer("n_select", None, "selection episodes per latent (default: config.eval)")
    flags.DEFINE_integer("n_report", None, "reported episodes of the selected latent")
    flags.DEFINE_integer("workers", None, "processes (default: config.eval.workers; 0 = all cores)")
    flags.DEFINE_bool("force", False, "re-evaluate even if eval/<condition>.json exists")
    flags.DEFINE_enum("selection", None, list(evaluation.SELECTION_STRATEGIES),
                      "budgeted selection strategy (default: none, the default protocol); "
                      "writes eval/budget/<condition>.<selection>-<budget>.json")
    flags.DEFINE_integer("budget", None, "selection episodes in all, with --selection "
                         "(default: K × n_select)")


def main(argv):
    del argv  # (positional arguments are refused by common.main_with_errors)
    if not FLAGS.workdir:
        raise common.UserError("--workdir is required")
    config = runs.load_run_config(FLAGS.workdir)
    check_counts(*(1 if v is None else v for v in (FLAGS.n_select, FLAGS.n_report)),
                 0 if FLAGS.workers is None else FLAGS.workers)
    check_selection(FLAGS.selection, FLAGS.budget)
    for p in selected_conditions(config, FLAGS.perturbation):
        evaluate(FLAGS.workdir, p, n_select=FLAGS.n_select, n_report=FLAGS.n_report,
                 workers=FLAGS.workers, force=FLAGS.force, selection=FLAGS.selection,
                 budget=FLAGS.budget)


if __name__ == "__main__":
    define_flags()
    common.main_with_errors(main)
