"""Learning curves of runs side by side: fp32 against bf16, or one robot against another.

    python benchmarks/learning_curves.py --runs /tmp/curves --out results/curves \
        --figure docs/img/bf16_learning_curves.png

Reads ``RUNS/{task}-{variant}-s{seed}/metrics.csv`` (``launchers.train`` output, or its gzipped
``metrics.csv.gz`` as ``launchers.collect`` keeps it), where the variant is what the curves
compare (``fp32``/``bf16``, ``dm``/``gym``), writes one CSV per run (``env_steps, task_return``
of every finished episode) to ``--out`` and one figure: per task, the mean over seeds of the
episode return in bins of ``--bins`` env steps, with the seeds' range shaded, and any
``--reference`` returns as dashed lines. ``--from_csv`` plots the CSVs already in ``--out``
instead (``RUNS`` then only supplies each run's ``config.json``), e.g. the committed ones:

    python benchmarks/learning_curves.py --from_csv --runs results/curves/runs \
        --out results/curves --figure docs/img/bf16_learning_curves.png

Each panel's title says what was trained: for SMERL runs, how often the gate was open, i.e. the
fraction of episodes whose task return reached the threshold R_SAC − ε (their transitions get the
diversity bonus). With the gate shut in every episode the SMERL agent's update is SAC-K's: the
task reward only, K latents, the discriminator trained but never in the reward.
"""

from __future__ import annotations

import argparse
import csv
import glob
import gzip
import json
import os
import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

PATTERN = re.compile(r"(?P<task>[a-z0-9_]+)-(?P<variant>[a-z0-9]+)-s(?P<seed>\d+)$")
COLORS = {"fp32": "tab:blue", "bf16": "tab:orange", "dm": "tab:blue", "gym": "tab:red"}


def read_run(path: str) -> np.ndarray:
    rows = []
    plain = os.path.join(path, "metrics.csv")
    with (open(plain, newline="") if os.path.exists(plain)
          else gzip.open(plain + ".gz", "rt", newline="")) as f:
        for row in csv.DictReader(f):
            if row["row"] == "episode":
                rows.append((float(row["env_steps"]), float(row["task_return"])))
    return np.array(rows).reshape(-1, 2)


def gate_label(runs: list[tuple[dict, np.ndarray]]) -> str:
    """What a task's runs trained, from their config.json and episode returns."""
    methods = {cfg["method"] for cfg, _ in runs}
    if methods != {"smerl"}:
        return ", ".join(sorted(methods))
    fractions = []
    for cfg, curve in runs:
        agent = cfg["agent"]
        threshold = agent.get("threshold")
        if threshold is None:
            r_sac = float(agent["r_sac"])
            threshold = r_sac - float(agent["eps_fraction"]) * abs(r_sac)
        fractions.append(float(np.mean(curve[:, 1] >= float(threshold))))
    if max(fractions) == 0.0:
        return "SMERL agent, gate shut in every episode (= SAC-K update)"
    return (f"SMERL, gate open in {100 * min(fractions):.0f}-{100 * max(fractions):.0f}% "
            "of episodes")


def binned(curve: np.ndarray, edges: np.ndarray) -> np.ndarray:
    idx = np.digitize(curve[:, 0], edges[1:-1])
    return np.array([curve[idx == i, 1].mean() if np.any(idx == i) else np.nan
                     for i in range(len(edges) - 1)])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", default="/tmp/curves")
    parser.add_argument("--out", default="results/curves")
    parser.add_argument("--figure", default="docs/img/bf16_learning_curves.png")
    parser.add_argument("--bins", default="nav2d=1000,cheetah_goal=1000")
    parser.add_argument("--symlog", default="nav2d", help="tasks plotted on a symlog y axis")
    parser.add_argument("--tail", default="nav2d=5000,cheetah_goal=2000",
                        help="summary: mean episode return over each run's last N env steps")
    parser.add_argument("--reference", default="",
                        help="task=return[,...]: dashed reference lines (e.g. published returns)")
    parser.add_argument("--reference_label", default="reference")
    parser.add_argument("--from_csv", action="store_true",
                        help="plot the CSVs in --out (RUNS supplies only each run's config.json)")
    args = parser.parse_args()
    bins = {k: int(v) for k, v in (item.split("=") for item in args.bins.split(","))}
    tails = {k: int(v) for k, v in (item.split("=") for item in args.tail.split(","))}
    references = {k: float(v) for k, v in (item.split("=") for item in args.reference.split(",")
                                           if item)}
    runs: dict[str, dict[str, list[np.ndarray]]] = {}
    configs: dict[str, list[tuple[dict, np.ndarray]]] = {}
    os.makedirs(args.out, exist_ok=True)
    for path in sorted(glob.glob(os.path.join(args.runs, "*"))):
        m = PATTERN.match(os.path.basename(path))
        name = f"{m['task']}_{m['variant']}_s{m['seed']}.csv" if m else ""
        if args.from_csv:
            if not m or not os.path.exists(os.path.join(args.out, name)):
                continue
            curve = np.loadtxt(os.path.join(args.out, name), delimiter=",",
                               skiprows=1).reshape(-1, 2)
        else:
            if not m or not any(os.path.exists(os.path.join(path, f))
                                for f in ("metrics.csv", "metrics.csv.gz")):
                continue
            curve = read_run(path)
            np.savetxt(os.path.join(args.out, name), curve, delimiter=",",
                       header="env_steps,task_return", comments="", fmt=["%d", "%.6g"])
        runs.setdefault(m["task"], {}).setdefault(m["variant"], []).append(curve)
        with open(os.path.join(path, "config.json")) as f:
            configs.setdefault(m["task"], []).append((json.load(f), curve))
    task_names = sorted(runs)
    fig, axes = plt.subplots(1, len(task_names), figsize=(5.5 * len(task_names), 4),
                             squeeze=False)
    for ax, task in zip(axes[0], task_names, strict=True):
        last = min(c[-1, 0] for curves in runs[task].values() for c in curves)
        width = bins.get(task, 1000)
        edges = np.arange(0, last + width, width)
        order = sorted(runs[task], key=lambda v: (list(COLORS).index(v) if v in COLORS
                                                  else len(COLORS), v))
        for i, (variant, curves) in enumerate((v, runs[task][v]) for v in order):
            color = COLORS.get(variant, f"C{i}")
            ys = np.array([binned(c, edges) for c in curves])
            x = 0.5 * (edges[:-1] + edges[1:])
            seeds = f"{len(curves)} seed{'s' if len(curves) > 1 else ''}"
            ax.plot(x, np.nanmean(ys, 0), color=color, label=f"{variant} ({seeds})")
            ax.fill_between(x, np.nanmin(ys, 0), np.nanmax(ys, 0), color=color, alpha=0.2)
            tail = tails.get(task, 2000)
            # (runs longer than the shortest are cut at its end, here as in the figure)
            finals = [c[(c[:, 0] > last - tail) & (c[:, 0] <= last), 1].mean() for c in curves]
            print(f"{task} {variant}: mean return over the last {tail} env steps per seed "
                  f"{np.round(finals, 2).tolist()}, mean {np.mean(finals):.2f}")
        if task in references:
            ax.axhline(references[task], color="0.3", linestyle="--",
                       label=f"{args.reference_label}: {references[task]:g}")
        if task in args.symlog.split(","):
            ax.set_yscale("symlog", linthresh=10)
        label = gate_label(configs[task])
        print(f"{task}: {label}")
        ax.set_title(f"{task}: {label}\nepisode task return", fontsize=10)
        ax.set_xlabel("env steps")
        ax.set_ylabel(f"mean return per {width}-step bin")
        ax.legend()
    fig.tight_layout()
    os.makedirs(os.path.dirname(args.figure) or ".", exist_ok=True)
    fig.savefig(args.figure, dpi=110)
    print(f"wrote {args.figure} and {len(glob.glob(os.path.join(args.out, '*.csv')))} CSVs")


if __name__ == "__main__":
    main()
