"""The paper's Figure 5 as one table, from the grids' reports.

    python -m launchers.figure5 --reports=results/cheetah_goal/report,\
results/walker_velocity/report,results/hopper_velocity/report --out=results/figure5

Per (task, condition) cell (default: the three locomotion tasks × obstacle, force_constant,
motor), SMERL's mean rank over the levels, the rank of its level-mean with a bootstrap CI over
runs, its probability of improvement over each other method with the report's CI and
permutation p, and its gate's never-opened count (smerl_dmc/figure5.py). Each cell is read from
the ``aggregate_<task>_<condition>.json`` a report wrote (``launchers.report``); a cell no
report holds reads "not run". Writes ``figure5.md`` and ``figure5.json`` into ``--out``.
"""

from __future__ import annotations

import json
import os
import sys

from absl import flags

from launchers import common, methods
from smerl_dmc import figure5, files

FLAGS = flags.FLAGS


def find_cells(reports, tasks, conditions) -> dict[tuple[str, str], str]:
    """{(task, condition): the aggregate JSON's path} over the report directories; refuses a
    directory that is not there and a cell that two reports hold."""
    found: dict[tuple[str, str], str] = {}
    for d in reports:
        if not os.path.isdir(d):
            raise common.UserError(f"--reports: {d} is not a directory (a launchers.report "
                                   "--out)")
        for task in tasks:
            for cond in conditions:
                p = os.path.join(d, f"aggregate_{task}_{cond}.json")
                if not os.path.exists(p):
                    continue
                if (task, cond) in found:
                    raise common.UserError(f"{task} + {cond} is in two reports: "
                                           f"{found[(task, cond)]} and {p}; give one")
                found[(task, cond)] = p
    if not found:
        raise common.UserError(f"none of --reports holds an aggregate_<task>_<condition>.json "
                               f"for tasks {', '.join(tasks)} and conditions "
                               f"{', '.join(conditions)}")
    return found


def make(reports, out: str, *, tasks=figure5.TASKS, conditions=figure5.CONDITIONS,
         reps: int = figure5.BOOTSTRAP_REPS) -> dict:
    """Reads the cells, writes ``figure5.md`` and ``figure5.json`` into ``out``; returns the
    cells."""
    if reps < 1:
        raise common.UserError(f"--bootstrap_reps={reps} is out of range (at least 1)")
    try:
        files.check_output_dir(out)
    except files.NotADirectory as e:
        raise common.UserError(f"--out: {e}") from None
    featured = [m.name for m in methods.METHODS.values() if m.featured][0]
    cells = {}
    for key, path in find_cells(reports, tasks, conditions).items():
        agg = common.read_json(path, "a report's aggregate",
                               "run launchers.report again to write it")
        try:
            cells[key] = figure5.cell(agg, featured, reps=reps)
        except (KeyError, TypeError, ValueError) as e:
            raise common.UserError(f"{path}: not a condition's aggregate with {featured} runs "
                                   f"({e})") from None
        cells[key]["source"] = path
    labels = {m.name: m.label for m in methods.METHODS.values()}
    text = figure5.INTRO + "\n" + figure5.markdown(cells, tasks, conditions, labels)
    os.makedirs(out, exist_ok=True)
    with files.atomic_open(os.path.join(out, "figure5.md"), "w") as f:
        f.write(text)
    with files.atomic_open(os.path.join(out, "figure5.json"), "w") as f:
        json.dump({"reps": reps, "cells": [dict(task=t, condition=c, **v)
                                           for (t, c), v in cells.items()]}, f, indent=1)
    print(text)
    print(f"figure5: {len(cells)} of {len(tasks) * len(conditions)} cells, figure5.md and "
          f"figure5.json in {out}", file=sys.stderr)
    return cells


def define_flags() -> None:
    """Command-line flags; defined only when this module is the program (not when imported)."""
    flags.DEFINE_list("reports", None, "report directories (launchers.report --out), comma "
                      "separated")
    flags.DEFINE_string("out", None, "output directory")
    flags.DEFINE_list("tasks", list(figure5.TASKS), "the table's tasks, in order")
    flags.DEFINE_list("conditions", list(figure5.CONDITIONS), "the table's conditions, in order")
    flags.DEFINE_integer("bootstrap_reps", figure5.BOOTSTRAP_REPS,
                         "bootstrap resamples of the rank interval")


def main(argv):
    del argv
    if not FLAGS.reports or not FLAGS.out:
        raise common.UserError("--reports and --out are required")
    make(FLAGS.reports, FLAGS.out, tasks=FLAGS.tasks, conditions=FLAGS.conditions,
         reps=FLAGS.bootstrap_reps)


if __name__ == "__main__":
    define_flags()
    common.main_with_errors(main)
