"""Training-side analysis of the beyond-SMERL runs: per-latent traces and the latents' training
returns against the threshold (docs/beyond_smerl.md).

    python benchmarks/beyond_smerl.py --runs 'results/beyond_nav2d/nav2d-*' \\
        --out results/beyond_nav2d --figure docs/img/beyond_nav2d_traces.png

``--runs`` takes run directories and globs, comma separated, as the report does.

Reads each run's config.json, final.json and metrics.csv(.gz) (episode rows) and writes:

- ``training.md`` / ``training.json``: per variant (method and options) and seed, each latent's
  final deterministic and stochastic return on the training task, the run's final threshold,
  how many latents end within it (stochastic mean >= threshold), and each latent's fraction of
  its last 20% of episodes that met the threshold (task return >= the threshold in force);
- the figure: per variant, the fraction of episodes meeting the threshold per latent over
  training (10 bins), and for SMERL-Lagrange each latent's multiplier λ_z, and for the online R*
  each seed's threshold over training, and for runs that log it (episode rows'
  ``latent_temperature``) each latent's temperature. Latent indices mean nothing across seeds,
  so each seed's latents are ranked by their last-20% fraction (worst first) and the k-th
  ranked latents are averaged over seeds.

The evaluation side (the barrier, per perturbation, with bootstrap CIs) is the report's:
``python -m launchers.report --runs=... --out=...``. With ``--against smerl`` this script also
writes ``against_smerl.md``: per evaluated condition, each variant's probability of improvement
over plain SMERL with the run as the unit (a run's score: its level-mean; rliable on runs × 1
matrices, percentile bootstrap 95% CI resampling whole runs, none for a group of one run),
P(variant > SMERL) = 1 - P(SMERL > variant), beside the exact permutation p over seed labels
(``report.permutation_test``) and the real coverage of small-sample intervals
(``report.interval_notes``).
"""

from __future__ import annotations

import argparse
import csv
import gzip
import json
import math
import os
import sys
from collections import defaultdict

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # launchers, …

BINS = 10


def _rows(workdir: str) -> list[dict]:
    path = os.path.join(workdir, "metrics.csv")
    opener = open
    if not os.path.exists(path):
        path, opener = path + ".gz", gzip.open
    with opener(path, "rt", newline="") as f:
        return [r for r in csv.DictReader(f) if r["row"] == "episode"]


def _float(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def variant(config: dict) -> str:
    agent = config["agent"]
    options = [name for name in ("latent_temperature", "online_r_star") if agent.get(name)]
    return config["method"] + "".join(f"+{o}" for o in options)


def load(workdir: str) -> dict:
    with open(os.path.join(workdir, "config.json")) as f:
        config = json.load(f)
    with open(os.path.join(workdir, "final.json")) as f:
        final = json.load(f)
    rows = _rows(workdir)
    k = int(config["agent"]["num_latents"])
    static = final.get("threshold")
    steps = np.array([_float(r["env_steps"]) for r in rows])
    latent = np.array([int(_float(r["latent"])) for r in rows])
    ret = np.array([_float(r["task_return"]) for r in rows])
    thr = np.array([_float(r.get("threshold")) if r.get("threshold") not in (None, "")
                    else static for r in rows], dtype=float)
    mult = np.array([_float(r.get("multiplier")) for r in rows])
    temp = np.array([_float(r.get("latent_temperature")) for r in rows])
    met = ret >= thr
    late = steps > 0.8 * steps.max()
    return {"workdir": workdir, "variant": variant(config), "seed": int(config["seed"]),
            "k": k, "total": float(config["total_steps"]), "final": final, "steps": steps,
            "latent": latent, "met": met, "threshold": thr, "multiplier": mult,
            "temperature": temp,
            "late_met": [float(met[late & (latent == z)].mean()) if (late & (latent == z)).any()
                         else math.nan for z in range(k)]}


def _ranked(group: list[dict], values_of) -> np.ndarray:
    """``[K, BINS]``: per rank (worst latent first, by its last-20% fraction meeting the
    threshold), the mean over seeds of the binned ``values_of(run)``."""
    curves = []
    for r in group:
        order = np.argsort(np.nan_to_num(np.array(r["late_met"]), nan=-1.0), kind="stable")
        curves.append([_binned(r, values_of(r), int(z)) for z in order])
    return np.nanmean(np.array(curves), 0)


RANKS = ("worst", "2nd", "3rd", "4th", "5th", "6th", "7th", "8th")


def _binned(run: dict, values: np.ndarray, z: int) -> np.ndarray:
    edges = np.linspace(0, run["total"], BINS + 1)
    out = np.full(BINS, np.nan)
    for b in range(BINS):
        sel = (run["latent"] == z) & (run["steps"] > edges[b]) & (run["steps"] <= edges[b + 1])
        if sel.any():
            out[b] = np.nanmean(values[sel].astype(float))
    return out


def _last_per_latent(run: dict, key: str) -> list:
    """Each latent's last finite ``run[key]`` (None where it has none)."""
    out = []
    for z in range(run["k"]):
        values = run[key][(run["latent"] == z) & np.isfinite(run[key])]
        out.append(float(values[-1]) if len(values) else None)
    return out


def summary(runs: list[dict]) -> dict:
    out = defaultdict(list)
    for r in sorted(runs, key=lambda r: (r["variant"], r["seed"])):
        f = r["final"]
        thr = f.get("threshold")
        stoch = f["stochastic_returns"]
        out[r["variant"]].append({
            "seed": r["seed"], "threshold": thr, "deterministic": f["latent_returns"],
            "stochastic": stoch,
            "within": int(sum(s >= thr for s in stoch)) if thr is not None else None,
            "late_met": r["late_met"],
            "multipliers": _last_per_latent(r, "multiplier"),
            "temperatures": _last_per_latent(r, "temperature"),
        })
    return dict(out)


def markdown(table: dict) -> str:
    lines = ["# Training task: each latent against the threshold", "",
             "Per variant and seed: the final threshold; each latent's final mean return in "
             "20 stochastic episodes (the gate's kind) with its deterministic return in "
             "brackets; how many of the K latents end within the threshold; and per latent "
             "the fraction of its episodes in the last 20% of training that met the "
             "threshold in force.", ""]
    for name, seeds in table.items():
        tempered = any(t is not None for s in seeds for t in s["temperatures"])
        lines += [f"## {name}", "", "| seed | threshold | latents: stochastic (deterministic) | "
                  "within | last-20% episodes meeting the threshold, per latent |"
                  + (" last temperature, per latent |" if tempered else ""),
                  "|---|---|---|---|---|" + ("---|" if tempered else "")]
        for s in seeds:
            temps = ""
            if tempered:
                temps = " " + ", ".join("–" if t is None else f"{t:.3g}"
                                        for t in s["temperatures"]) + " |"
            lat = ", ".join(f"{a:.2f} ({b:.2f})" for a, b in zip(s["stochastic"],
                                                                 s["deterministic"],
                                                                 strict=True))
            met = ", ".join("–" if math.isnan(x) else f"{x:.2f}" for x in s["late_met"])
            thr = "–" if s["threshold"] is None else f"{s['threshold']:.3f}"
            lines.append(f"| {s['seed']} | {thr} | {lat} | {s['within']}/{len(s['stochastic'])}"
                         f" | {met} |{temps}")
        lines.append("")
    return "\n".join(lines)


def figure(runs: list[dict], path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_variant = defaultdict(list)
    for r in runs:
        by_variant[r["variant"]].append(r)
    names = sorted(by_variant)
    extra = [n for n in names if any(np.isfinite(r["multiplier"]).any() for r in by_variant[n])]
    online = [n for n in names if "online_r_star" in n]
    tempered = [n for n in names
                if any(np.isfinite(r["temperature"]).any() for r in by_variant[n])]
    cols = len(names) + len(extra) + len(online) + len(tempered)
    fig, axes = plt.subplots(1, cols, figsize=(3.4 * cols, 3.0), squeeze=False)
    axes = list(axes[0])
    x = (np.arange(BINS) + 0.5) / BINS
    for name in names:
        ax = axes.pop(0)
        group = by_variant[name]
        for rank, curve in enumerate(_ranked(group, lambda r: r["met"])):
            ax.plot(x, curve, label=RANKS[rank] if rank < len(RANKS) else str(rank))
        ax.set_title(f"{name} ({len(group)} seeds)\nepisodes meeting the threshold",
                     fontsize=8)
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel("training (fraction)", fontsize=8)
    for name in extra:
        ax = axes.pop(0)
        group = by_variant[name]
        for rank, curve in enumerate(_ranked(group, lambda r: r["multiplier"])):
            ax.plot(x, curve, label=RANKS[rank] if rank < len(RANKS) else str(rank))
        ax.set_title(f"{name}\nmultiplier λ_z, latents ranked as left", fontsize=8)
        ax.set_xlabel("training (fraction)", fontsize=8)
    for name in online:
        ax = axes.pop(0)
        for r in by_variant[name]:
            finite = np.isfinite(r["threshold"])
            ax.plot(r["steps"][finite] / r["total"], r["threshold"][finite], lw=0.8,
                    label=f"s{r['seed']}")
        ax.set_title(f"{name}\nthreshold R* − ε", fontsize=8)
        ax.set_xlabel("training (fraction)", fontsize=8)
    for name in tempered:
        ax = axes.pop(0)
        group = by_variant[name]
        for rank, curve in enumerate(_ranked(group, lambda r: r["temperature"])):
            ax.plot(x, curve, label=RANKS[rank] if rank < len(RANKS) else str(rank))
        ax.set_yscale("log")
        ax.set_title(f"{name}\ntemperature per latent, ranked as left", fontsize=8)
        ax.set_xlabel("training (fraction)", fontsize=8)
    for ax in fig.axes:
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=120)


def _interval(point: float, lo: float, hi: float) -> str:
    """``point [lo, hi]``, or the point alone where there is no interval (a group of one run)."""
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return f"{point:.3f}"
    return f"{point:.3f} [{lo:.3f}, {hi:.3f}]"


def against(dirs: list[str], baseline: str, reps: int) -> str:
    """Markdown: P(variant > the baseline group) per condition (see the module docstring)."""
    from launchers import report as launcher_report
    from smerl_dmc import report

    runs = [launcher_report.load_run(d) for d in dirs]
    task = runs[0]["task"]
    conditions = sorted({c for r in runs for c in r["evals"]})
    rows, tests, ns, base_label = [], [], set(), None
    for condition in conditions:
        agg = report.aggregate(runs, task, condition)
        plain = [g for g in agg if agg[g]["method"] == baseline
                 and not any(agg[g]["identity"].get(k) for k in agg[g]["identity"])]
        if len(plain) != 1:
            raise SystemExit(f"no single plain {baseline} group among {list(agg)}")
        for g in agg:
            agg[g]["featured"] = g == plain[0]
        base_label = report.shown_label(agg[plain[0]], n=True)
        stats = report.rliable_statistics(agg, reps=reps)
        ns.update(len(a["seeds"]) for a in agg.values())
        for (_, other), (point, lo, hi) in stats["poi"].items():
            # the run's level-mean on the condition, variant runs against baseline runs
            t = report.permutation_test(stats["scores"][other][:, 0],
                                        stats["scores"][plain[0]][:, 0])
            nx, ny = len(agg[other]["seeds"]), len(agg[plain[0]]["seeds"])
            tests.append((nx, ny, t))
            kind = (f"exact, {t['relabellings']} relabellings" if t["exact"]
                    else f"{t['relabellings']} random relabellings")
            rows.append(f"| {condition} | {report.shown_label(agg[other])} | {nx} vs {ny} | "
                        f"{_interval(1 - point, 1 - hi, 1 - lo)} | "
                        f"{t['diff']:.1f} | {t['p']:.3f} ({kind}) |")
    notes = report.interval_notes(sorted(ns))
    lines = ["# Each variant against plain SMERL: probability of improvement, the run as the unit",
             "", f"Baseline: {base_label}. A run's score on a condition is its level-mean (the "
             "mean over the condition's levels of its reported return, return units, no "
             "normalisation). P(variant > SMERL): rliable's probability_of_improvement on runs × "
             "1 matrices, the share of (variant run, SMERL run) pairs where the variant's "
             "level-mean is the higher (ties ½), = 1 − P(SMERL > variant); 0.5 = no difference. "
             f"95% CI: rliable's percentile bootstrap ({reps} resamples of whole runs, each "
             "group's on its own); a group of one run gets none. permutation p: two-sided test "
             "of mean variant − mean SMERL (level-means) over relabellings of the seed labels. "
             + report.permutation_notes(tests) + (f" {notes}" if notes else ""), "",
             "| condition | variant | runs | P(variant > SMERL) [95% CI] | "
             "mean variant − mean SMERL | permutation p (two-sided) |",
             "|---|---|---|---|---|---|"] + rows
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", required=True,
                        help="run directories and/or globs, comma separated (as the report's)")
    parser.add_argument("--out", required=True)
    parser.add_argument("--figure", default=None)
    parser.add_argument("--against", default=None,
                        help="a method: each variant's probability of improvement over it")
    parser.add_argument("--reps", type=int, default=2000)
    args = parser.parse_args()
    from launchers.common import UserError
    from launchers.report import expand_runs
    try:
        found = expand_runs([os.path.expanduser(p) for p in args.runs.split(",")])
    except UserError as e:
        raise SystemExit(str(e)) from None
    dirs = sorted(d for d in found if os.path.exists(os.path.join(d, "final.json")))
    if not dirs:
        raise SystemExit(f"no finished runs match {args.runs}")
    runs = [load(d) for d in dirs]
    table = summary(runs)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "training.json"), "w") as f:
        json.dump(table, f, indent=1)
    with open(os.path.join(args.out, "training.md"), "w") as f:
        f.write(markdown(table))
    if args.figure:
        figure(runs, args.figure)
    print(markdown(table))
    if args.against:
        text = against(dirs, args.against, args.reps)
        with open(os.path.join(args.out, f"against_{args.against}.md"), "w") as f:
            f.write(text)
        print(text)


if __name__ == "__main__":
    main()
