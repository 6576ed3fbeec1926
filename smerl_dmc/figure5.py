"""The paper's Figure 5 as one table: SMERL's standing in every (task, condition) cell.

Figure 5 of the paper has one panel per locomotion task (HalfCheetah-Goal, Walker-Velocity,
Hopper-Velocity) and perturbation (obstacle, force, motor failure): nine cells. This module
reads each cell from the ``aggregate_<task>_<condition>.json`` that ``launchers.report`` writes
and puts, per cell:

- SMERL's **mean rank** over the condition's levels (at each level the methods are ranked by
  their mean reported return, 1 = best), of the number of methods;
- the **rank of SMERL's level-mean** among the methods' level-means (a run's level-mean is the
  mean over the levels of its reported return; a method's is the mean of its runs'), with a
  percentile bootstrap 95% interval that resamples whole runs of every method independently
  (``arch``'s IndependentSamplesBootstrap, as ``smerl_dmc.comparison`` does), ties counted half;
- SMERL's **probability of improvement** over each other method, P(SMERL run > other run) on the
  runs' level-means, with the report's bootstrap CI over runs and its exact permutation p over
  seed labels (as the report computed them: nothing is recomputed);
- how many SMERL runs' gate never opened (k of n: such a run trained as SAC-K).

A cell whose report is not there reads "not run". Inputs are the parsed JSON dicts; the
launcher (``launchers.figure5``) finds and reads the files.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

BOOTSTRAP_REPS = 10_000
BOOTSTRAP_SEED = 0
LEVEL = 0.95

TASKS = ("cheetah_goal", "walker_velocity", "hopper_velocity")
CONDITIONS = ("obstacle", "force_constant", "motor")  # Figure 5's columns, the force as tested

INTRO = """# Figure 5 as a table: SMERL in every (task, condition) cell

Per cell: SMERL's mean rank over the condition's levels (at each level the methods ranked by
their mean reported return, 1 = best); the rank of SMERL's level-mean among the methods' (a
run's level-mean is the mean over the levels of its reported return), with a 95% bootstrap
interval resampling whole runs of every method; SMERL's probability of improvement over each
method, P(a SMERL run's level-mean > the other's), with its 95% bootstrap interval over runs
and, in parentheses, the exact two-sided permutation p over seed labels (with 3 runs against 3
the smallest possible p is 0.10); and how many SMERL runs' gate never opened (such a run
trained as SAC-K; it stays in every number).
"""


def rank_of(values: Sequence[float], k: int) -> float:
    """The rank of ``values[k]`` among ``values`` (1 = the largest), ties counted half."""
    v = np.asarray(values, float)
    return float(1 + np.sum(v > v[k]) + 0.5 * (np.sum(v == v[k]) - 1))


def level_mean_rank(per_seed: Sequence[Sequence[float]], k: int, *,
                    reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> dict:
    """The rank of group ``k``'s mean level-mean among the groups' (``per_seed[g]``: group g's
    runs' level-means), with a percentile bootstrap 95% CI resampling every group's runs
    independently; the CI is (nan, nan) where some group has a single run."""
    arrays = [np.asarray(x, float) for x in per_seed]
    point = rank_of([a.mean() for a in arrays], k)
    if min(len(a) for a in arrays) < 2:
        return {"point": point, "ci95": [float("nan"), float("nan")]}
    from arch.bootstrap import IndependentSamplesBootstrap

    bs = IndependentSamplesBootstrap(*arrays, seed=seed)
    ci = bs.conf_int(lambda *xs: np.array([rank_of([x.mean() for x in xs], k)]), reps=reps,
                     method="percentile", size=LEVEL)
    return {"point": point, "ci95": [float(ci[0, 0]), float(ci[1, 0])]}


def cell(aggregate: dict, featured: str = "smerl", *, reps: int = BOOTSTRAP_REPS) -> dict:
    """One cell from a condition's aggregate JSON (``report.aggregate_json``'s): the featured
    group's mean rank, level-mean and its rank, its probability of improvement over each other
    group, and its gate's never-opened count. ValueError where the featured group is absent."""
    groups = aggregate["groups"]
    ids = [g["id"] for g in groups]
    if featured not in ids:
        raise ValueError(f"no {featured!r} runs in this aggregate (its groups: {', '.join(ids)})")
    k = ids.index(featured)
    me = groups[k]
    poi = {p["y"]: p for p in aggregate.get("rliable", {}).get("probability_of_improvement", [])
           if p["x"] == featured}
    gate = me.get("gate") or []
    return {
        "featured": featured,
        "methods": len(groups),
        "seeds": list(me["seeds"]),
        "levels": len(aggregate["levels"]),
        "mean_rank": float(me["mean_rank"]),
        "level_mean": {"mean": float(me["level_mean"]["mean"]),
                       "ci95": _interval(me["level_mean"]["ci95"]),
                       "per_seed": [float(x) for x in me["level_mean"]["per_seed"]]},
        "level_mean_rank": level_mean_rank([g["level_mean"]["per_seed"] for g in groups], k,
                                           reps=reps),
        "improvement": [{"over": g["id"], "label": g["label"],
                         "point": poi[g["id"]]["point"], "ci95": _interval(poi[g["id"]]["ci95"]),
                         "p": poi[g["id"]]["permutation"]["p"],
                         "exact": poi[g["id"]]["permutation"]["exact"]}
                        for g in groups if g["id"] != featured and g["id"] in poi],
        "gate_never_opened": len(me.get("gate_never_opened") or []),
        "gated_runs": len(gate) if gate else 0,
    }


def _interval(ci) -> list[float]:
    """A report's CI as [lo, hi]; [nan, nan] where it has none (a group with one run)."""
    return [float("nan")] * 2 if ci is None else [float(x) for x in ci]


def _ci(ci, fmt: str) -> str:
    lo, hi = ci
    return "" if np.isnan(lo) else f" [{lo:{fmt}}, {hi:{fmt}}]"


def markdown(cells: dict, tasks: Sequence[str] = TASKS,
             conditions: Sequence[str] = CONDITIONS, labels: dict | None = None) -> str:
    """The table: one row per (task, condition) in that order, ``cells[(task, condition)]`` or
    "not run". The baselines' columns are the union of every cell's, in their first order."""
    labels = labels or {}
    others: list[str] = []
    for c in cells.values():
        for e in c["improvement"]:
            if e["over"] not in others:
                others.append(e["over"])
                labels.setdefault(e["over"], e["label"])
    head = (["task", "condition", "runs", "mean rank (levels)", "rank of level-mean [95% CI]"]
            + [f"P(SMERL > {labels.get(o, o)}) [95% CI] (p)" for o in others]
            + ["gate never opened"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task in tasks:
        for cond in conditions:
            c = cells.get((task, cond))
            if c is None:
                lines.append("| " + " | ".join([task, cond] + ["not run"]
                                               + [""] * (len(head) - 3)) + " |")
                continue
            r = c["level_mean_rank"]
            imp = {e["over"]: e for e in c["improvement"]}
            row = [task, cond, str(len(c["seeds"])),
                   f"{c['mean_rank']:.2f} of {c['methods']}",
                   f"{r['point']:.1f}{_ci(r['ci95'], '.1f')}"]
            for o in others:
                e = imp.get(o)
                row.append("-" if e is None else
                           f"{e['point']:.2f}{_ci(e['ci95'], '.2f')} ({e['p']:.2f})")
            row.append(f"{c['gate_never_opened']} of {c['gated_runs']}" if c["gated_runs"]
                       else "-")
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"
