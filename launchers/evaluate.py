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

import dataclasses
import math
import os
import re
import sys
import time

from absl import flags

import tasks
from launchers import common, configs, runs
from launchers.progress import LevelLines, format_eta
from smerl_dmc import evaluation, files, metrics
from tasks import detour, navigation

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


@dataclasses.dataclass(frozen=True)
class Condition:
    """An evaluation condition of one's own, read from a small JSON file
    (``read_condition_file``): ``perturbation`` (None: the world itself, one level 0) over
    ``levels`` (None: the perturbation's whole grid), with ``options``, the tasks.load options of
    the perturbation and of the world (nav2d: ``boxes``, ``start``)."""

    name: str
    perturbation: str | None
    options: dict
    levels: tuple[float, ...] | None
    path: str

    def describe(self) -> dict:
        return {"name": self.name, "perturbation": self.perturbation, "options": self.options,
                "levels": None if self.levels is None else list(self.levels),
                "file": os.path.abspath(self.path)}


CONDITION_KEYS = ("name", "perturbation", "options", "levels")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def read_condition_file(path: str, task: str) -> Condition:
    """The condition ``path`` defines for ``task``, checked before any episode: a JSON object
    ``{"name": N, "perturbation": P, "levels": [...], "options": {...}}`` (only ``name`` is
    required; docs/protocol.md, "Conditions of one's own"). The name becomes the file
    ``eval/<name>.json`` and may not be one of the task's protocol conditions; the options and
    levels are checked by building the environment of the first and of the last level. Any
    mistake is a UserError (exit 2) naming the file."""
    data = common.read_json(path, "the condition file", "see docs/protocol.md, 'Conditions "
                            "of one's own'")
    where = f"condition file {path}"
    if not isinstance(data, dict):
        raise common.UserError(f"{where}: expected a JSON object with keys "
                               f"{', '.join(CONDITION_KEYS)}")
    unknown = sorted(set(data) - set(CONDITION_KEYS))
    if unknown:
        raise common.UserError(f"{where}: unknown key(s) {', '.join(unknown)}; valid: "
                               f"{', '.join(CONDITION_KEYS)}")
    name = data.get("name")
    if not isinstance(name, str) or not _NAME.match(name):
        raise common.UserError(f"{where}: 'name' must be a file name of letters, digits, '_', "
                               f"'-' and '.', got {name!r}")
    protocol = configs.eval_conditions(task)
    if name in protocol or name in ("all", "force"):
        raise common.UserError(f"{where}: {name!r} is a condition of the {task} protocol; "
                               "give the file's condition a name of its own")
    perturbation = data.get("perturbation")
    if perturbation is not None and perturbation not in tasks.PERTURBATIONS.get(task, ()):
        raise common.UserError(f"{where}: {task} has no perturbation {perturbation!r}; valid: "
                               + ", ".join(tasks.PERTURBATIONS.get(task, ())))
    options = data.get("options") or {}
    if not isinstance(options, dict):
        raise common.UserError(f"{where}: 'options' must be an object of tasks.load options")
    for key in ("backend", "robot"):
        if key in options:
            raise common.UserError(f"{where}: option {key!r} is the run's (config.env), not "
                                   "the condition's")
    levels = data.get("levels")
    if levels is not None:
        if perturbation is None:
            raise common.UserError(f"{where}: 'levels' needs a 'perturbation' (without one the "
                                   "condition is the world itself, one level)")
        if (not isinstance(levels, list) or not levels
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                           for x in levels)):
            raise common.UserError(f"{where}: 'levels' must be a non-empty list of numbers")
        levels = tuple(float(x) for x in levels)
    return Condition(name, perturbation, dict(options), levels, path)


def condition_levels(config, condition: Condition) -> list[float]:
    if condition.perturbation is None:
        return [0.0]
    if condition.levels is not None:
        return list(condition.levels)
    robot = config.env.get("robot", "dm")
    return [float(x) for x in tasks.levels(config.task, condition.perturbation, robot)]


def check_condition_builds(config, condition: Condition) -> None:
    """Builds the condition's environment at its first and last level (a bad option, box,
    start or level is one UserError naming the file, before any episode)."""
    levels = condition_levels(config, condition)
    for level in dict.fromkeys((levels[0], levels[-1])):
        try:
            runs.make_env(config, perturbation=condition.perturbation, level=level, seed=0,
                          **condition.options)
        except (ValueError, TypeError, KeyError) as e:
            raise common.UserError(f"condition file {condition.path}: {e}") from None


def world_reference_returns(config, condition: Condition, levels,
                            label: str | None = None) -> dict | None:
    """The exact best returns of the condition's worlds where ``tasks.detour`` solves them
    (nav2d, static boxes): per level, the best return of a path from the world's start into the
    goal that passes every box untouched (``passing_optimum``) and the best without the boxes
    from the same start (``train_optimum``); the same fields as ``tasks.reference_returns``."""
    if config.task != "nav2d":
        return None
    kw = None
    passing = []
    for i, level in enumerate(levels):
        if label is not None:
            print(f"[eval {label}] exact passing cost of world {i + 1}/{len(levels)} (level "
                  f"{level:g}; tasks.detour trajectory optimisation, tens of seconds to "
                  "minutes per world)", file=sys.stderr, flush=True)
        env = runs.make_env(config, perturbation=condition.perturbation, level=level, seed=0,
                            **condition.options)
        task = env.task
        kw = dict(start=task.start, goal=task.goal, goal_radius=task.goal_radius,
                  radius=task.robot.radius, bound=navigation.BOUND)
        boxes = task.built_boxes
        passing.append(detour.best_return(boxes, **kw).best_return if boxes else math.nan)
    free = detour.best_return([], **kw).best_return
    passing = [free if math.isnan(x) else x for x in passing]
    return {"train_optimum": free, "passing_optimum": passing,
            "source": "tasks/detour.py trajectory optimisation (1 mm clearance), from the "
                      "condition's start"}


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


def evaluate(workdir: str | runs.Run, condition: str | Condition, *, n_select=None, n_report=None,
             workers=None, force: bool = False, progress: bool = True, selection: str | None = None,
             budget: int | None = None) -> dict:
    """Evaluates the finished run in ``workdir`` on one evaluation condition (or the alias
    ``force``, or a ``Condition`` of one's own) and writes ``eval/<condition>.json``; an
    existing file is returned unless ``force``. With ``selection`` (and ``budget``, default
    K × n_select), the budgeted selection phase instead, written to
    ``eval/budget/<condition>.<selection>-<budget>.json``. ``workdir`` may be a ``runs.Run``
    already open (its config checked once for several conditions)."""
    # config.json read and checked once, for every condition and every worker
    run = workdir if isinstance(workdir, runs.Run) else runs.Run.open(workdir)
    workdir, config = run.workdir, run.config
    runs.read_final(workdir)  # refuses unfinished runs
    own = condition if isinstance(condition, Condition) else None
    if own is not None:  # a condition of one's own (read_condition_file)
        check_condition_builds(config, own)
        condition, perturbation, cond_options = own.name, own.perturbation, own.options
    else:
        condition = resolve(config, condition)
        perturbation, cond_options = configs.eval_conditions(config.task)[condition]
    check_selection(selection, budget)
    agent = None
    if selection is None:
        path = eval_path(workdir, condition)
    else:  # the budget's default and its check need the run's K
        agent = run.policy()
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
    if own is not None:
        levels = condition_levels(config, own)
        options = dict(cond_options)
    else:
        levels = [float(x) for x in tasks.levels(config.task, perturbation, robot)]
        options = {**tasks.options(config.task, perturbation), **cond_options}
        options.pop("backend")  # the run's config.env decides the backend (and the robot)
        options.pop("robot", None)
    workers = resolve_workers(workers, len(levels))
    make_env = run.env_factory(perturbation, **cond_options)
    make_policy = run.policy  # (a worker process gets the Run, its config checked here)
    # Loaded here first: an unreadable policy.pt is one clear error, not one per worker process.
    agent = agent or run.policy()
    label = f"{config.task}/{config.method}/s{config.seed} {condition}"
    if selection is not None:
        label += f" ({selection}, budget {budget})"
    t0 = time.perf_counter()
    if progress:  # the first line, before the workers take their time to start
        episodes = (f"{budget} selection episodes in all" if selection is not None
                    else f"{n_select} selection episode{'s' if n_select != 1 else ''} per latent")
        print(f"[eval {label}] {len(levels)} levels x {int(agent.num_latents)} latents "
              f"({episodes}, then {n_report} reported); "
              + ("in this process" if workers == 1 else
                 f"starting {workers} worker processes (each loads the policy and builds its "
                 "environments first)"), file=sys.stderr, flush=True)
    report = LevelLines(label, levels, workers) if progress else None

    import torch

    torch.set_num_threads(1)  # as in a worker process: the same episodes either way
    # One worker: the levels run in this process, which holds the policy already (a spawned
    # worker would import and load everything again first, seconds per evaluation).
    where = dict(policy=agent) if workers == 1 else dict(make_policy=make_policy)
    out = evaluation.evaluate_perturbation(
        make_env, levels, **where, n_select=n_select, n_report=n_report,
        seed=int(config.eval.seed), workers=workers, progress=report,
        **({} if selection is None else {"selection": selection, "budget": budget}))
    # Every latent on the unperturbed task: sub-optimality of the selected latents (Figure 8).
    if progress:
        print(f"[eval {label}] every latent on the unperturbed task ({n_select} episode"
              f"{'s' if n_select != 1 else ''} each, for the sub-optimality figure)",
              file=sys.stderr, flush=True)
    base = evaluation.evaluate_level(run.env_factory(None), agent, 0.0,
                                     evaluation.UNPERTURBED_LEVEL,
                                     n_select=n_select, n_report=1, seed=int(config.eval.seed))
    out.update({
        "task": config.task, "method": config.method, "seed": int(config.seed),
        "condition": condition, "perturbation": perturbation, "perturbation_options": options,
        # exact best returns behind the level grid, where the task knows them (nav2d barrier;
        # a condition of one's own on nav2d: solved here for its worlds)
        "reference_returns": (world_reference_returns(config, own, levels,
                                                      label if progress else None)
                              if own is not None
                              else tasks.reference_returns(config.task, perturbation, levels)),
        "unperturbed_select_means": base["select_means"],
        "unperturbed_select_returns": base["select_returns"],
    })
    if own is not None:
        out["condition_file"] = own.describe()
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
    flags.DEFINE_string("condition_file", None,
                        "a condition of one's own: a JSON file naming it, a perturbation, its "
                        "levels and the world's options (nav2d: boxes, start); written to "
                        "eval/<name>.json (docs/protocol.md, 'Conditions of one's own')")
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
    run = runs.Run.open(FLAGS.workdir)
    config = run.config
    check_counts(*(1 if v is None else v for v in (FLAGS.n_select, FLAGS.n_report)),
                 0 if FLAGS.workers is None else FLAGS.workers)
    check_selection(FLAGS.selection, FLAGS.budget)
    if FLAGS.condition_file is not None:
        if FLAGS.perturbation is not None:
            raise common.UserError("give --perturbation or --condition_file, not both")
        chosen = [read_condition_file(FLAGS.condition_file, config.task)]
    else:
        chosen = selected_conditions(config, FLAGS.perturbation)
    for p in chosen:
        evaluate(run, p, n_select=FLAGS.n_select, n_report=FLAGS.n_report,
                 workers=FLAGS.workers, force=FLAGS.force, selection=FLAGS.selection,
                 budget=FLAGS.budget)


if __name__ == "__main__":
    define_flags()
    common.main_with_errors(main)
