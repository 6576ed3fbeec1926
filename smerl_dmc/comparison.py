"""Pairwise comparisons of methods over many runs, the run (seed) as the unit of evidence.

What a reader of a grid with more than a handful of seeds per method asks, per evaluation
condition and per pair of methods X, Y:

- each run's score on the condition: its level-mean (the mean over the condition's levels of its
  reported return; ``report.level_means``);
- the difference of the methods' mean scores, with a percentile bootstrap 95% CI that resamples
  whole runs of each method independently (``arch``'s IndependentSamplesBootstrap, the class
  rliable's bootstraps derive from);
- P(X > Y): the probability that a run of X scores above a run of Y, ties counted half (rliable's
  probability of improvement on runs × 1 score matrices; the Mann-Whitney U over n_x·n_y), with
  the same bootstrap CI;
- the two-sided permutation test of the difference of means over relabellings of the seed labels
  (``report.permutation_test``: exact where there are at most ``report.PERMUTATION_EXACT_MAX``
  relabellings, else 10,000 drawn ones), and that p adjusted by Holm's step-down method over
  every (condition, pair) test of the analysis (the conditional ones aside), which holds the
  family-wise error rate at the nominal level across the whole table;

and, for a gated method (SMERL: its agent config has the gate on), how often its gate never
opened (no training episode reached the threshold: the run trained as SAC-K), as k of n runs with
a Clopper-Pearson 95% interval, and the same comparisons among its runs whose gate opened,
marked as conditional on that (runs are chosen by what happened in their training, so such a
comparison answers "when the gate opens", not "what the method gives").

Inputs are ``report.load_run`` records; groups are ``report.run_groups``' (one per method at one
config: its id is the method's name when the method has one config among the runs).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from smerl_dmc import report

BOOTSTRAP_REPS = 10_000
BOOTSTRAP_SEED = 0
LEVEL = 0.95


def prob_greater(x: Sequence[float], y: Sequence[float]) -> float:
    """P(X > Y) over every (x, y) pair of runs, a tie counted half."""
    x, y = np.asarray(x, float)[:, None], np.asarray(y, float)[None, :]
    return float(np.mean((x > y) + 0.5 * (x == y)))


def _bootstrap(x: np.ndarray, y: np.ndarray, func, *, reps: int, seed: int):
    """Percentile bootstrap CI of ``func(x, y)`` resampling the runs of each side independently;
    (nan, nan) where a side has a single run."""
    if min(len(x), len(y)) < 2:
        return float("nan"), float("nan")
    from arch.bootstrap import IndependentSamplesBootstrap

    bs = IndependentSamplesBootstrap(x, y, seed=seed)
    ci = bs.conf_int(lambda a, b: np.array([func(a, b)]), reps=reps, method="percentile",
                     size=LEVEL)
    return float(ci[0, 0]), float(ci[1, 0])


def compare(x: Sequence[float], y: Sequence[float], *, reps: int = BOOTSTRAP_REPS,
            seed: int = BOOTSTRAP_SEED) -> dict:
    """X against Y from their runs' scores: ``{"n_x", "n_y", "mean_x", "mean_y", "diff",
    "diff_ci", "p_greater", "p_greater_ci", "permutation"}`` (module docstring)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) == 0 or len(y) == 0:
        raise ValueError("a comparison needs at least one run on each side")
    return {
        "n_x": len(x), "n_y": len(y),
        "mean_x": float(x.mean()), "mean_y": float(y.mean()),
        "diff": float(x.mean() - y.mean()),
        "diff_ci": _bootstrap(x, y, lambda a, b: a.mean() - b.mean(), reps=reps, seed=seed),
        "p_greater": prob_greater(x, y),
        "p_greater_ci": _bootstrap(x, y, prob_greater, reps=reps, seed=seed),
        "permutation": report.permutation_test(x, y),
    }


def clopper_pearson(k: int, n: int, level: float = LEVEL) -> tuple[float, float]:
    """The exact (Clopper-Pearson) ``level`` interval of a binomial rate from k of n."""
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"a rate needs 0 <= k <= n and n >= 1, got k={k}, n={n}")
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(confidence_level=level, method="exact")
    return float(ci.low), float(ci.high)


def gate_failures(records: Iterable[dict], task: str) -> dict:
    """Per gated group of ``task``: ``{gid: {"label", "never_opened" [seeds], "runs" [seeds],
    "rate", "ci"}}``: how many of its runs' gates never opened (``report.gate_never_opened``),
    with a Clopper-Pearson 95% interval."""
    out = {}
    for g in report.run_groups(records, task):
        gated = [r for r in g["runs"] if report.gate_health(r) is not None]
        if not gated:
            continue
        never = [r["seed"] for r in gated if report.gate_never_opened(r)]
        out[g["id"]] = {"label": g["label"], "never_opened": never,
                        "runs": [r["seed"] for r in gated],
                        "rate": len(never) / len(gated), "ci": clopper_pearson(len(never),
                                                                                len(gated))}
    return out


def holm(ps: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values of ``ps`` (in their order): the i-th smallest p times
    (m − i + 1), made non-decreasing in that order and capped at 1."""
    ps = np.asarray(ps, float)
    m = len(ps)
    order = np.argsort(ps, kind="stable")
    adjusted = np.maximum.accumulate(ps[order] * (m - np.arange(m)))
    out = np.empty(m)
    out[order] = np.minimum(adjusted, 1.0)
    return [float(v) for v in out]


def default_pairs(groups: Sequence[str]) -> list[tuple[str, str]]:
    """Every pair of groups, each once, in the groups' order."""
    return [(x, y) for i, x in enumerate(groups) for y in groups[i + 1:]]


def analyse(records: Iterable[dict], task: str, conditions: Sequence[str],
            pairs: Sequence[tuple[str, str]] | None = None, *, reps: int = BOOTSTRAP_REPS,
            seed: int = BOOTSTRAP_SEED) -> dict:
    """The comparisons of the module docstring for ``task``'s runs on each of ``conditions``:
    ``{"task", "conditions", "groups" {gid: label}, "pairs", "gate" (``gate_failures``),
    "per_condition" {condition: {"scores" {gid: {"seeds", "scores"}}, "pairs" [entry],
    "conditional" [entry]}}, "aggs" {condition: report.aggregate}}``. An entry is
    ``compare``'s dict with ``"x"`` and ``"y"`` (and, unconditional ones, ``"holm_p"``: its
    permutation p adjusted over every condition's unconditional entries, ``holm``);
    ``conditional`` repeats a pair with the runs of a gated side whose gate never opened left
    out, where there are such runs and others remain.
    ``pairs`` default to every pair of the groups evaluated on every condition; a pair naming a
    group that has no runs evaluated on a condition raises ValueError naming it."""
    records = list(records)
    aggs = {c: report.aggregate(records, task, c) for c in conditions}
    for c, agg in aggs.items():
        if not agg:
            raise ValueError(f"no run of {task} was evaluated on {c}")
    common = [g for g in aggs[conditions[0]] if all(g in aggs[c] for c in conditions)]
    pairs = [tuple(p) for p in (pairs or default_pairs(common))]
    for x, y in pairs:
        for g in (x, y):
            missing = [c for c in conditions if g not in aggs[c]]
            if missing:
                known = sorted(set().union(*(set(a) for a in aggs.values())))
                raise ValueError(f"no run of {g} was evaluated on {', '.join(missing)}; the "
                                 f"groups are {', '.join(known)}")
    gate = gate_failures(records, task)
    per_condition = {}
    for c in conditions:
        agg, means = aggs[c], report.level_means(aggs[c])
        scores = {g: {"seeds": list(agg[g]["seeds"]), "scores": means[g]["per_seed"]}
                  for g in agg}
        entries, conditional = [], []
        for x, y in pairs:
            entries.append({"x": x, "y": y, **compare(scores[x]["scores"], scores[y]["scores"],
                                                      reps=reps, seed=seed)})
            keep = {g: _opened(agg[g]) for g in (x, y)}
            if any(not k.all() for k in keep.values()) and all(k.any() for k in keep.values()):
                conditional.append({"x": x, "y": y, **compare(
                    scores[x]["scores"][keep[x]], scores[y]["scores"][keep[y]],
                    reps=reps, seed=seed)})
        per_condition[c] = {"scores": scores, "pairs": entries, "conditional": conditional}
    family = [e for c in conditions for e in per_condition[c]["pairs"]]
    for e, p in zip(family, holm([e["permutation"]["p"] for e in family]), strict=True):
        e["holm_p"] = p
    labels = {g: a["label"] for agg in aggs.values() for g, a in agg.items()}
    return {"task": task, "conditions": list(conditions), "groups": labels, "pairs": pairs,
            "gate": gate, "per_condition": per_condition, "aggs": aggs}


def _opened(a: dict) -> np.ndarray:
    """Per run of an aggregate group, whether it is kept in a conditional comparison: every run
    but those whose gate never opened."""
    never = set(a.get("never_opened") or [])
    return np.array([s not in never for s in a["seeds"]], bool)


# ------------------------------------------------------------------ markdown and JSON
def _ci(lo: float, hi: float, fmt: str) -> str:
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "(one run: no interval)"
    return f"[{lo:{fmt}}, {hi:{fmt}}]"


def _row(e: dict, labels: dict) -> str:
    p = e["permutation"]
    how = "exact" if p["exact"] else f"{p['relabellings']} drawn"
    holm_p = f"{e['holm_p']:.4f}" if "holm_p" in e else "—"
    return (f"| {labels[e['x']]} vs {labels[e['y']]} | {e['mean_x']:.1f} (n={e['n_x']}) | "
            f"{e['mean_y']:.1f} (n={e['n_y']}) | {e['diff']:+.1f} {_ci(*e['diff_ci'], '+.1f')} "
            f"| {e['p_greater']:.3f} {_ci(*e['p_greater_ci'], '.3f')} | {p['p']:.4f} ({how}) "
            f"| {holm_p} |")


def markdown(result: dict) -> str:
    """The analysis as markdown: gate failures, then per condition every run's score and the
    pairwise table (conditional rows after it, marked)."""
    labels = result["groups"]
    lines = [f"# {result['task']}: pairwise comparisons, the run as the unit", "",
             "A run's score on a condition is its level-mean. Differences of means and "
             "P(X > Y) (ties half) carry percentile bootstrap 95% CIs resampling whole runs of "
             "each method; p is the two-sided permutation test of the difference of means over "
             "relabellings of the seed labels; Holm p is p adjusted by Holm's step-down "
             "method over every unconditional row of every condition below (family-wise 5% "
             "where it is below 0.05).", ""]
    if result["gate"]:
        lines += ["## Gate health", "",
                  "| method | gate never opened | rate [Clopper-Pearson 95%] |", "|---|---|---|"]
        for g in result["gate"].values():
            seeds = ", ".join(map(str, g["never_opened"])) or "none"
            lines.append(f"| {g['label']} | {len(g['never_opened'])} of {len(g['runs'])} "
                         f"(seeds: {seeds}) | {g['rate']:.2f} [{g['ci'][0]:.2f}, "
                         f"{g['ci'][1]:.2f}] |")
        lines.append("")
    tests = []
    for c in result["conditions"]:
        pc = result["per_condition"][c]
        lines += [f"## {report.condition_label(c)}", "", "Each run's level-mean:", ""]
        for g, s in pc["scores"].items():
            cells = ", ".join(f"s{seed} {v:.1f}" for seed, v in zip(s["seeds"], s["scores"],
                                                                   strict=True))
            lines.append(f"- {labels[g]}: {cells}")
        header = ["", "| X vs Y | mean X | mean Y | X − Y [95% CI] | P(X > Y) [95% CI] | "
                  "permutation p | Holm p |", "|---|---|---|---|---|---|---|"]
        lines += header + [_row(e, labels) for e in pc["pairs"]]
        tests += [(e["n_x"], e["n_y"], e["permutation"]) for e in pc["pairs"]]
        if pc["conditional"]:
            lines += ["", "Conditional on the gate having opened (runs whose gate never opened "
                      "left out; chosen by their training, so this is what the method gives "
                      "when its gate opens, not what it gives):"] + header
            lines += [_row(e, labels) for e in pc["conditional"]]
            tests += [(e["n_x"], e["n_y"], e["permutation"]) for e in pc["conditional"]]
        lines.append("")
    notes = " ".join(n for n in (report.interval_notes(sorted({n for t in tests for n in t[:2]})),
                                 report.permutation_notes(tests)) if n)
    if notes:
        lines += [notes, ""]
    return "\n".join(lines)


def to_json(result: dict) -> dict:
    """The analysis without its aggregates, JSON-ready."""
    def ci(pair):  # None where there is no interval (one run on a side)
        return [float(v) if np.isfinite(v) else None for v in pair]

    def entry(e):
        return {**{k: v for k, v in e.items() if k not in ("diff_ci", "p_greater_ci")},
                "diff_ci": ci(e["diff_ci"]), "p_greater_ci": ci(e["p_greater_ci"])}

    return {
        "task": result["task"], "conditions": result["conditions"],
        "groups": result["groups"], "pairs": [list(p) for p in result["pairs"]],
        "gate": {g: {**v, "ci": list(v["ci"])} for g, v in result["gate"].items()},
        "per_condition": {
            c: {"scores": {g: {"seeds": s["seeds"], "scores": [float(v) for v in s["scores"]]}
                           for g, s in pc["scores"].items()},
                "pairs": [entry(e) for e in pc["pairs"]],
                "conditional": [entry(e) for e in pc["conditional"]]}
            for c, pc in result["per_condition"].items()},
    }
