"""Tables and figures like the paper's from several evaluated runs.

    python -m launchers.report --runs='runs/nav2d/*' --out=runs/nav2d/report

``--runs`` takes run directories and/or globs, comma separated; ``--conditions`` (comma separated)
keeps only those evaluation conditions of the runs (default: every one they hold). Writes
``report.md`` (robustness tables with bootstrap CIs, SMERL's per-latent tables),
``robustness_*.png`` (Figure 5), ``latents_*.md`` (Tables 4-9), ``suboptimality_*.png``
(Figure 8), ``sensitivity_*.png`` (Figures 6-7, when runs vary α or ε) and ``paths_*.png``
(latent paths from recordings); per evaluation condition, level-means, ranks, each run's
level-mean with SMERL's gate health, and rliable's IQM and probability of improvement with the
permutation p, and per task the same over its conditions, in ``report.md`` and
``aggregate_*.json``. The unit of every statistic is the run (seed): a run's score on a
condition is its level-mean and every interval resamples whole runs (docs/protocol.md,
"Aggregation"). Runs are grouped by task, method and the config values that differ between
them; only seeds are averaged (``--bootstrap_reps``: the resamples of each rliable estimate).

smerl_dmc.report draws what the run records say; ``load_run`` adds how each run is shown: its
method's label, style and order (launchers/methods.py), each condition's level axis label
(configs.PERTURBATION_XLABEL) and the task's path geometry (``_task_geometry``).
"""

from __future__ import annotations

import glob
import os
import sys

from absl import flags

import tasks
from launchers import common, configs, methods
from smerl_dmc import files, report

FLAGS = flags.FLAGS


def expand_runs(patterns) -> list[str]:
    dirs = []
    for pattern in patterns:
        matches = sorted(glob.glob(pattern)) if any(c in pattern for c in "*?[") else [pattern]
        for d in matches:
            if os.path.isdir(d) and os.path.exists(os.path.join(d, "config.json")):
                dirs.append(d)
            elif not any(c in pattern for c in "*?["):
                raise common.UserError(f"{d} is not a run directory (no config.json)")
    if not dirs:
        raise common.UserError(f"no run directories match {', '.join(patterns)}")
    return dirs


def condition_xlabel(name: str) -> str:
    """The level axis of a condition: its perturbation's (``force_sustained`` -> force's,
    ``wall_offset`` -> wall's); a name the table does not know is itself."""
    table = configs.PERTURBATION_XLABEL
    if name in table:
        return table[name]
    return table.get(name.partition("_")[0], name)


def _task_geometry(task: str) -> tuple[bool, tuple[float, float, float, float] | None]:
    """(planar, extent) of the task's path figures, from its spec: whether its robot moves in
    the x-y plane (paths drawn from above) and the (x0, x1, y0, y1) world window to draw."""
    spec = tasks.spec(task)
    return spec.planar, (tuple(spec.extent) if spec.planar else None)


def load_run(workdir: str) -> dict:
    """``smerl_dmc.report.load_run``'s record, with how the report shows the run: its method's
    ``method_label``, ``method_style``, ``method_order``, ``featured`` and ``latent_tables``,
    ``xlabels`` of its conditions, and
    the task's ``planar`` and ``extent``. A method the registry does not know keeps the
    report's defaults (its name, matplotlib's style)."""
    record = report.load_run(workdir)
    method = methods.METHODS.get(record["method"])
    if method is not None:
        record.update(method_label=method.label, method_style=dict(method.style),
                      method_order=methods.order(method.name), featured=method.featured,
                      latent_tables=method.latent_tables)
    record["xlabels"] = {c: condition_xlabel(c) for c in record["evals"]}
    record["planar"], record["extent"] = _task_geometry(record["task"])
    return record


def check_run_files(workdir: str) -> None:
    """Refuses, in one line naming the file and what to do, a run whose final.json or
    eval/<condition>.json is not valid JSON (or not a JSON object)."""
    from launchers import runs

    if runs.is_finished(workdir):
        runs.read_final(workdir)
    eval_dir = os.path.join(workdir, "eval")
    for path in sorted(glob.glob(os.path.join(eval_dir, "*.json"))):
        condition = os.path.splitext(os.path.basename(path))[0]
        advice = (f"run launchers.evaluate --workdir={workdir} --perturbation={condition} "
                  "--force to write it again")
        if not isinstance(common.read_json(path, "an evaluation", advice), dict):
            raise common.UserError(f"{path} is not an evaluation (a JSON object); {advice}")


def output_lock(out: str):
    """One report at a time per output directory: ``OUT/.report.lock`` (``locks.DirLock``);
    a second report into the same ``--out`` is refused while the first runs (their files would
    mix), and a lock left by a report that did not release it is taken over with a note."""
    from launchers import locks

    return locks.DirLock(
        out, ".report.lock", holder="launchers.report", what="its output directory",
        busy=lambda pid: (f"--out {out} is in use by another launchers.report (pid {pid}): two "
                          "reports into one directory would mix their files; wait for it to "
                          "end, or choose another --out"))


def load_runs_for(run_dirs, out: str, reps: int) -> list[dict]:
    """The runs' records (``load_run``) for an analysis that writes into ``out`` with ``reps``
    bootstrap resamples; refuses, in one line each, a ``reps`` below 1, an ``out`` that is not a
    writable directory (checked first: a read-only --out fails now, not after the statistics),
    a directory that is not a run, and a run whose JSON files do not parse."""
    if reps < 1:
        raise common.UserError(f"--bootstrap_reps={reps} is out of range (at least 1)")
    if os.path.exists(out) and not os.path.isdir(out):
        raise common.UserError(f"--out {out} exists and is not a directory")
    try:
        files.check_output_dir(out)
    except files.NotADirectory as e:
        raise common.UserError(f"--out: {e}") from None
    records = []
    for d in run_dirs:
        common.read_run_config(d)  # refuses foreign directories with one clear line
        check_run_files(d)
        records.append(load_run(d))
    return records


def make(run_dirs, out: str, *, reps: int = 2000, conditions=None) -> dict:
    """Loads the runs and writes the report; ``conditions`` (names) restricts it to those
    evaluation conditions, each of which some run must hold. ``out`` is checked writable
    before anything is loaded, and locked (``output_lock``) while the report is written;
    ``report.md`` is written last, atomically (every file is: an OSError names it)."""
    records = load_runs_for(run_dirs, out, reps)
    if conditions:
        held = {c for r in records for c in r["evals"]}
        missing = [c for c in conditions if c not in held]
        if missing:
            raise common.UserError(f"--conditions: no run was evaluated on {', '.join(missing)}"
                                   f"; the runs hold {', '.join(sorted(held)) or 'none'}")
        for r in records:
            r["evals"] = {c: e for c, e in r["evals"].items() if c in conditions}
            r["xlabels"] = {c: x for c, x in r["xlabels"].items() if c in conditions}
    if not any(r["evals"] for r in records):
        raise common.UserError("none of the runs has been evaluated (no eval/*.json); "
                               "run launchers.evaluate first")
    with output_lock(out):
        try:
            written = report.make_report(records, out, reps=reps)
        except ValueError as e:  # runs that cannot be aggregated (same run twice, grids)
            raise common.UserError(str(e)) from None
    print(f"report: {len(written['png'])} figures, {len(written['md'])} tables in {out}",
          file=sys.stderr)
    return written


def define_flags() -> None:
    """Command-line flags; defined only when this module is the program (not when imported)."""
    flags.DEFINE_list("runs", None, "run directories or globs (comma separated)")
    flags.DEFINE_string("out", None, "output directory")
    flags.DEFINE_integer("bootstrap_reps", 2000, "bootstrap resamples of each rliable estimate")
    flags.DEFINE_list("conditions", None, "evaluation conditions to report (default: all the "
                      "runs hold)")


def main(argv):
    del argv  # (positional arguments are refused by common.main_with_errors)
    if not FLAGS.runs or not FLAGS.out:
        raise common.UserError("--runs and --out are required")
    make(expand_runs(FLAGS.runs), FLAGS.out, reps=FLAGS.bootstrap_reps,
         conditions=FLAGS.conditions)


if __name__ == "__main__":
    define_flags()
    common.main_with_errors(main)
