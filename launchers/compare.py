"""Pairwise comparisons of methods over many seeds, the run as the unit.

    python -m launchers.compare --runs='runs/cheetah_goal/*' --out=runs/cheetah_goal/compare \
        --pairs=smerl:sac,smerl:sac_diayn,sac_diayn:sac

Per evaluation condition and pair X:Y (method names, or ``report.run_groups`` ids where a method
has several configs; default: every pair): each run's level-mean, the difference of the methods'
means and P(X > Y) with bootstrap 95% CIs resampling whole runs, and the two-sided permutation
test over seed labels; for a gated method (SMERL) the share of runs whose gate never opened with
a Clopper-Pearson interval, and the same comparisons among its runs whose gate opened, marked
conditional (smerl_dmc/comparison.py). Writes ``compare.md``, ``compare.json`` and one figure per
condition, ``compare_<task>_<condition>.png`` (the compared methods: every run's curve thin, each
method's mean bold).
The runs must be of one task; ``--conditions`` (default: every condition all of them hold).
"""

from __future__ import annotations

import json
import os
import sys

from absl import flags

from launchers import common
from launchers import report as report_launcher
from smerl_dmc import comparison, files, report

FLAGS = flags.FLAGS


def parse_pairs(items) -> list[tuple[str, str]]:
    """``["smerl:sac", ...]`` -> ``[("smerl", "sac"), ...]``; a malformed item is refused."""
    out = []
    for item in items or ():
        x, sep, y = item.partition(":")
        if not sep or not x or not y or ":" in y:
            raise common.UserError(f"--pairs: {item!r} is not X:Y (two method names)")
        out.append((x, y))
    return out


def make(run_dirs, out: str, *, pairs=None, conditions=None,
         reps: int = comparison.BOOTSTRAP_REPS) -> dict:
    """Loads the runs, analyses them (``comparison.analyse``) and writes the files into ``out``;
    returns the analysis."""
    records = report_launcher.load_runs_for(run_dirs, out, reps)
    task_names = sorted({r["task"] for r in records})
    if len(task_names) != 1:
        raise common.UserError(f"--runs hold runs of {', '.join(task_names)}; compare the runs "
                               "of one task at a time")
    task = task_names[0]
    held = [set(r["evals"]) for r in records if r["evals"]]
    if not held:
        raise common.UserError("none of the runs has been evaluated (no eval/*.json); run "
                               "launchers.evaluate first")
    if conditions:
        missing = [c for c in conditions if not any(c in h for h in held)]
        if missing:
            raise common.UserError(f"--conditions: no run was evaluated on {', '.join(missing)}")
    else:
        conditions = sorted(set.intersection(*held))
        if not conditions:
            raise common.UserError("the runs share no evaluation condition; name some with "
                                   "--conditions")
    try:
        result = comparison.analyse(records, task, list(conditions), pairs or None, reps=reps)
    except ValueError as e:
        raise common.UserError(str(e)) from None
    os.makedirs(out, exist_ok=True)
    shown = {g for pair in result["pairs"] for g in pair}
    figures = []
    for c in result["conditions"]:  # the compared methods only
        agg = {g: a for g, a in result["aggs"][c].items() if g in shown}
        figures.append(report.robustness_plot(agg, task, c,
                                              os.path.join(out, f"compare_{task}_{c}.png")))
    with files.atomic_open(os.path.join(out, "compare.json"), "w") as f:
        json.dump(comparison.to_json(result), f, indent=1)
    text = comparison.markdown(result)
    with files.atomic_open(os.path.join(out, "compare.md"), "w") as f:
        f.write(text)
    print(text)
    print(f"compare: {len(figures)} figures, compare.md and compare.json in {out}",
          file=sys.stderr)
    return result


def define_flags() -> None:
    """Command-line flags; defined only when this module is the program (not when imported)."""
    flags.DEFINE_list("runs", None, "run directories or globs (comma separated)")
    flags.DEFINE_string("out", None, "output directory")
    flags.DEFINE_list("pairs", None, "X:Y method pairs (default: every pair)")
    flags.DEFINE_list("conditions", None, "evaluation conditions (default: every one all the "
                      "runs hold)")
    flags.DEFINE_integer("bootstrap_reps", comparison.BOOTSTRAP_REPS,
                         "bootstrap resamples of each interval")


def main(argv):
    del argv
    if not FLAGS.runs or not FLAGS.out:
        raise common.UserError("--runs and --out are required")
    make(report_launcher.expand_runs(FLAGS.runs), FLAGS.out, pairs=parse_pairs(FLAGS.pairs),
         conditions=FLAGS.conditions, reps=FLAGS.bootstrap_reps)


if __name__ == "__main__":
    define_flags()
    common.main_with_errors(main)
