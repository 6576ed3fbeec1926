"""Tables and figures like the paper's, from run directories' evaluation JSONs.

Inputs are *run records*: ``{"task", "method", "seed", "alpha", "eps_fraction", "label",
"evals": {condition: eval_json}, "paths": {latent: [T, 3] array} | None}``, built from run
directories by ``load_run``; a condition is an eval file's stem (``obstacle``, ``force_pulse``,
``force_sustained``, ``motor``, ``wall``; older runs' ``force``), written ``<perturbation>``
below and titled by ``condition_label`` (``force (pulse)``). Outputs (PNG + markdown under
``out``):

- ``robustness_<task>_<perturbation>.png`` + a markdown table: per method, the reported return
  of the selected latent per level, mean over seeds with a ±0.5·std band (numpy ddof=0, as the
  official plotting script) and a bootstrap 95% CI over seeds in the table (Figure 5);
- ``latents_<task>_<perturbation>_<run>.md``: per-latent selection means per level with the
  selected latent marked (Tables 4-9);
- ``suboptimality_<task>_<perturbation>.png`` (Figure 8): where the evaluation carries the exact
  ``reference_returns`` of its level grid (the nav2d barrier), every method's reported return
  against the exact cost of passing each level, R_M(π*_M) − R_M(π*_M′), in units of SMERL's ε,
  with the ε-ball's edge marked (``passing_cost_plot``); elsewhere
  SMERL's reported return against the sub-optimality of the selected latent on the unperturbed
  task, max_z R(z) − R(selected), a proxy for that quantity;
- ``sensitivity_<task>_<perturbation>_{alpha,eps}.png``: SMERL curves per α (ε fixed) and per ε
  (α fixed) when the runs vary them (Figures 6-7);
- ``paths_<task>_<run>.png``: each latent's torso/point path from a recording (the README
  picture); for planar tasks one panel per recording, with the perturbation's boxes drawn.
"""

from __future__ import annotations

import glob
import json
import os
from collections import defaultdict
from collections.abc import Iterable, Sequence

import numpy as np

METHOD_LABELS = {
    "sac": "SAC (1 Policy)",
    "sac_k": "SAC (5 Policies)",
    "diayn": "DIAYN",
    "sac_diayn": "SAC+DIAYN",
    "smerl": "SMERL",
    "rarl": "RARL",
}
METHOD_STYLE = {  # official plotting script's markers; SMERL black and thick
    "sac": dict(marker="o"), "sac_k": dict(marker="^"), "diayn": dict(marker="+"),
    "sac_diayn": dict(marker="D"), "smerl": dict(marker="x", color="black", linewidth=2.5),
    "rarl": dict(marker="s"),
}
PERTURBATION_XLABEL = {
    "obstacle": "obstacle height (m)", "force": "force magnitude (level)",
    "motor": "motor-failure duration (steps)", "wall": "wall half-length",
    "barrier": "barrier reach D across the start-goal line (m)",
}


def condition_label(name: str) -> str:
    """How an evaluation condition (an eval file's stem) reads in titles: ``force_pulse`` ->
    ``force (pulse)``; a plain perturbation name (``obstacle``, an old ``force``) is itself."""
    base, sep, variant = name.partition("_")
    return f"{base} ({variant.replace('_', ' ')})" if sep and base and variant else name


def condition_xlabel(name: str) -> str:
    """The level axis of a condition: its perturbation's (``force_sustained`` -> force's)."""
    if name in PERTURBATION_XLABEL:
        return PERTURBATION_XLABEL[name]
    return PERTURBATION_XLABEL.get(name.partition("_")[0], name)


def load_run(workdir: str) -> dict:
    """A run record from a run directory (config.json + eval/*.json + recordings/*.paths.npz)."""
    cfg_path = os.path.join(workdir, "config.json")
    if not os.path.exists(cfg_path):
        raise FileNotFoundError(f"{workdir} is not a run directory (no config.json)")
    with open(cfg_path) as f:
        cfg = json.load(f)
    evals = {}
    for p in sorted(glob.glob(os.path.join(workdir, "eval", "*.json"))):
        with open(p) as f:
            evals[os.path.splitext(os.path.basename(p))[0]] = json.load(f)
    found = sorted(glob.glob(os.path.join(workdir, "recordings", "*.paths.npz")),
                   key=lambda p: (not p.endswith("train.paths.npz"), p))  # the training task first
    recordings = []
    for p in found:
        with np.load(p) as data:
            name = os.path.basename(p)[:-len(".paths.npz")]
            recordings.append({
                "name": name,
                "level": float(data["level"]) if "level" in data.files else None,
                "paths": {int(k.split("_")[1]): data[k] for k in data.files
                          if k.startswith("latent_")},
                "outlines": [data[k] for k in sorted(
                    (k for k in data.files if k.startswith("outline_")),
                    key=lambda k: int(k.split("_")[1]))]})
    agent = cfg.get("agent", {})
    final = None
    if os.path.exists(os.path.join(workdir, "final.json")):
        with open(os.path.join(workdir, "final.json")) as f:
            final = json.load(f)
    return {
        "workdir": workdir,
        "task": cfg["task"],
        "method": cfg["method"],
        "seed": int(cfg.get("seed", 0)),
        "alpha": agent.get("alpha"),
        "eps_fraction": agent.get("eps_fraction"),
        "r_sac": agent.get("r_sac"),
        "label": os.path.basename(os.path.normpath(workdir)),
        "evals": evals,
        "paths": recordings[0]["paths"] if recordings else None,
        "recordings": recordings,
        "final": final,
        "training": training_summary(os.path.join(workdir, "metrics.csv")),
    }


def training_summary(metrics_csv: str, last_fraction: float = 0.2) -> dict | None:
    """Per latent, over the training episodes of the last ``last_fraction`` of env steps: the
    number of episodes, their mean task return and the fraction whose gate was open (SMERL's
    diversity reward applied). None without a metrics file."""
    import csv

    if not os.path.exists(metrics_csv):
        return None
    with open(metrics_csv, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("row") == "episode"]
    if not rows:
        return None
    last = max(float(r["env_steps"]) for r in rows)
    since = (1.0 - last_fraction) * last
    per: dict[int, list[tuple[float, float]]] = defaultdict(list)
    for r in rows:
        if float(r["env_steps"]) > since:
            gate = r.get("gate_open", "")
            per[int(r.get("latent") or 0)].append(
                (float(r["task_return"]), float(gate) if gate not in ("", "nan") else np.nan))
    return {"since_env_steps": since, "latents": {
        z: {"episodes": len(v), "mean_return": float(np.mean([x[0] for x in v])),
            "gate_open_fraction": float(np.nanmean([x[1] for x in v]))
            if not all(np.isnan(x[1]) for x in v) else None}
        for z, v in sorted(per.items())}}


def run_summary_table(runs: Iterable[dict]) -> str:
    """Per run and latent: deterministic and stochastic returns on the training task
    (final.json), and the last training episodes' mean return and gate-open fraction."""
    lines = ["### Runs: per-latent returns on the training task and the gate", "",
             "det.: mean deterministic return (final.json); stoch.: mean of fresh stochastic "
             "episodes; train: mean return of the training episodes in the last 20% of steps; "
             "gate: fraction of those episodes with the gate open (SMERL's threshold reached)",
             "", "| run | threshold | latent | det. | stoch. | train | gate |",
             "|---|---|---|---|---|---|---|"]
    for r in sorted(runs, key=lambda r: (r["task"], _method_rank(r["method"]), r["label"])):
        final, training = r.get("final") or {}, r.get("training") or {}
        det = final.get("latent_returns") or []
        sto = final.get("stochastic_returns") or []
        thr = final.get("threshold")
        lat = (training.get("latents") or {})
        for z in range(max(len(det), len(lat))):
            t = lat.get(z, {})
            gate = t.get("gate_open_fraction")
            cells = [r["label"] if z == 0 else "",
                     (f"{thr:.2f}" if thr is not None else "—") if z == 0 else "", str(z),
                     f"{det[z]:.2f}" if z < len(det) else "—",
                     f"{sto[z]:.2f}" if z < len(sto) else "—",
                     f"{t['mean_return']:.2f}" if t else "—",
                     f"{gate:.0%}" if gate is not None and r["method"] == "smerl" else "—"]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _method_rank(method: str) -> int:
    known = list(METHOD_LABELS)
    return known.index(method) if method in known else len(known)


def bootstrap_ci(values: Sequence[float], *, n_boot: int = 2000, level: float = 0.95,
                 seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean (resampling the values, e.g. seeds)."""
    v = np.asarray(values, dtype=float)
    if len(v) == 1:
        return float(v[0]), float(v[0])
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, len(v), size=(n_boot, len(v)))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)


def aggregate(runs: Iterable[dict], task: str, perturbation: str) -> dict:
    """{method: {"levels", "per_seed" [S, L], "mean", "std", "ci_lo", "ci_hi", "seeds"}}"""
    by_method: dict[str, list[dict]] = defaultdict(list)
    for r in runs:
        if r["task"] == task and perturbation in r["evals"]:
            by_method[r["method"]].append(r)
    out = {}
    for method, rs in by_method.items():
        levels = rs[0]["evals"][perturbation]["levels"]
        for r in rs:
            if r["evals"][perturbation]["levels"] != levels:
                raise ValueError(f"{r['workdir']}: level grid differs from {rs[0]['workdir']}")
        per_seed = np.array([r["evals"][perturbation]["reported_return"] for r in rs])
        cis = [bootstrap_ci(per_seed[:, j]) for j in range(per_seed.shape[1])]
        out[method] = {
            "levels": levels,
            "per_seed": per_seed,
            "seeds": [r["seed"] for r in rs],
            "mean": per_seed.mean(axis=0),
            "std": per_seed.std(axis=0),  # ddof=0 like the official plots
            "ci_lo": np.array([c[0] for c in cis]),
            "ci_hi": np.array([c[1] for c in cis]),
        }
    return out


def _method_order(methods: Iterable[str]) -> list[str]:
    known = list(METHOD_LABELS)
    return sorted(methods, key=lambda m: (known.index(m) if m in known else len(known), m))


def epsilon(runs: Iterable[dict], task: str) -> tuple[float, float] | None:
    """(ε, threshold) of the task's SMERL runs: ε = eps_fraction·|R_SAC|, threshold R_SAC − ε
    (None without a SMERL run that holds R_SAC; ValueError if they disagree)."""
    found = {(float(r["eps_fraction"]) * abs(float(r["r_sac"])),
              float(r["r_sac"]) - float(r["eps_fraction"]) * abs(float(r["r_sac"])))
             for r in runs if r["task"] == task and r["method"] == "smerl"
             and r.get("r_sac") is not None and r.get("eps_fraction")}
    if len(found) > 1:
        raise ValueError(f"{task}: SMERL runs with different R_SAC or ε: {sorted(found)}")
    return next(iter(found), None)


def passing_costs(runs: Iterable[dict], task: str, perturbation: str) -> np.ndarray | None:
    """Per level, the exact cost of passing it (train optimum − best passing return) from the
    evaluations' ``reference_returns``, or None where they carry none."""
    refs = [r["evals"][perturbation].get("reference_returns") for r in runs
            if r["task"] == task and perturbation in r["evals"]]
    refs = [x for x in refs if x]
    if not refs:
        return None
    return float(refs[0]["train_optimum"]) - np.asarray(refs[0]["passing_optimum"], float)


def robustness_table(agg: dict, task: str, perturbation: str, costs=None, eps=None) -> str:
    methods = _method_order(agg)
    levels = agg[methods[0]]["levels"]
    extra = costs is not None
    cost_head = (" passing cost" + (" (ε)" if eps else "") + " |") if extra else ""
    head = "| level |" + cost_head + " " + " | ".join(
        f"{METHOD_LABELS.get(m, m)} (n={len(agg[m]['seeds'])})" for m in methods) + " |"
    lines = [f"### {task} + {condition_label(perturbation)}: reported return of the selected "
             "latent",
             "", "mean over seeds [bootstrap 95% CI]"
             + ("; passing cost: the exact return a policy loses in the training task to pass "
                "the level untouched" + (f", in units of ε = {eps[0]:.3f}" if eps else "")
                if extra else ""), "", head,
             "|---|" + ("---|" if extra else "") + "---|" * len(methods)]
    for j, lv in enumerate(levels):
        cells = [f"{agg[m]['mean'][j]:.1f} [{agg[m]['ci_lo'][j]:.1f}, {agg[m]['ci_hi'][j]:.1f}]"
                 for m in methods]
        cost = ""
        if extra:
            cost = f" {costs[j] / eps[0]:.2f} |" if eps else f" {costs[j]:.3f} |"
        lines.append(f"| {lv:g} |{cost} " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def passing_cost_plot(agg: dict, task: str, perturbation: str, costs, eps, path: str) -> str:
    """Figure 8 with the exact x axis: every method's reported return against the cost of
    passing each level (in ε where SMERL's ε is known), the ε-ball's edge (cost = ε) marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    unit = eps[0] if eps else 1.0
    x = np.asarray(costs) / unit
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for m in _method_order(agg):
        a = agg[m]
        ax.plot(x, a["mean"], label=METHOD_LABELS.get(m, m), **METHOD_STYLE.get(m, {}))
        ax.fill_between(x, a["mean"] - 0.5 * a["std"], a["mean"] + 0.5 * a["std"], alpha=0.2,
                        color=METHOD_STYLE.get(m, {}).get("color"))
    if eps:
        ax.axvline(1.0, color="gray", linestyle="--", label="cost = ε (ε-ball edge)")
    ax.set_xlabel("exact cost of passing, R_M(π*_M) − R_M(π*_M′)"
                  + (" (units of ε)" if eps else ""))
    ax.set_ylabel("episode return (selected latent)")
    ax.set_title(f"{task} + {condition_label(perturbation)}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def robustness_plot(agg: dict, task: str, perturbation: str, path: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for m in _method_order(agg):
        a = agg[m]
        x = np.asarray(a["levels"])
        ax.plot(x, a["mean"], label=METHOD_LABELS.get(m, m), **METHOD_STYLE.get(m, {}))
        ax.fill_between(x, a["mean"] - 0.5 * a["std"], a["mean"] + 0.5 * a["std"], alpha=0.3,
                        color=METHOD_STYLE.get(m, {}).get("color"))
    ax.set_xlabel(condition_xlabel(perturbation))
    ax.set_ylabel("episode return (selected latent)")
    ax.set_title(f"{task} + {condition_label(perturbation)}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def latent_table(run: dict, perturbation: str) -> str:
    ev = run["evals"][perturbation]
    per_level = ev["per_level"]
    latents = per_level[0]["latents"]
    lines = [f"### {run['label']}: per-latent return, {run['task']} + "
             f"{condition_label(perturbation)}", "",
             "mean of the selection episodes; **bold** = the selected latent", "",
             "| level | " + " | ".join(f"z={z}" for z in latents) + " | selected | reported |",
             "|---|" + "---|" * (len(latents) + 2)]
    for pl in per_level:
        cells = []
        for z, m in zip(pl["latents"], pl["select_means"], strict=True):
            cells.append(f"**{m:.1f}**" if z == pl["selected_latent"] else f"{m:.1f}")
        lines.append(f"| {pl['level']:g} | " + " | ".join(cells)
                     + f" | {pl['selected_latent']} | {pl['reported_return']:.1f} |")
    return "\n".join(lines) + "\n"


def suboptimality_points(runs: Iterable[dict], task: str, perturbation: str):
    """(sub-optimality on the unperturbed task, reported return) per level and SMERL run."""
    xs, ys = [], []
    for r in runs:
        if r["task"] != task or r["method"] != "smerl" or perturbation not in r["evals"]:
            continue
        ev = r["evals"][perturbation]
        base = ev.get("unperturbed_select_means")
        if base is None:
            continue
        base = np.asarray(base)
        for pl in ev["per_level"]:
            xs.append(float(base.max() - base[pl["latents"].index(pl["selected_latent"])]))
            ys.append(pl["reported_return"])
    return np.array(xs), np.array(ys)


def suboptimality_plot(runs, task, perturbation, path) -> str | None:
    xs, ys = suboptimality_points(runs, task, perturbation)
    if len(xs) == 0:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    ax.scatter(xs, ys, color="black", marker="x")
    ax.set_xlabel("sub-optimality on the train task: max_z R(z) − R(selected)")
    ax.set_ylabel("SMERL reported return")
    ax.set_title(f"{task} + {condition_label(perturbation)}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def sensitivity_plots(runs, task, perturbation, out) -> list[str]:
    """SMERL curves grouped by α (for fixed ε) and by ε (for fixed α) where the runs vary them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    smerl = [r for r in runs if r["task"] == task and r["method"] == "smerl"
             and perturbation in r["evals"]]
    written = []
    for vary, fixed in (("alpha", "eps_fraction"), ("eps_fraction", "alpha")):
        groups: dict[float, dict[float, list[dict]]] = defaultdict(lambda: defaultdict(list))
        for r in smerl:
            groups[r[fixed]][r[vary]].append(r)
        for fixed_value, by_value in groups.items():
            if len(by_value) < 2:
                continue
            fig, ax = plt.subplots(figsize=(6, 4))
            for value in sorted(by_value):
                rs = by_value[value]
                x = rs[0]["evals"][perturbation]["levels"]
                y = np.mean([r["evals"][perturbation]["reported_return"] for r in rs], axis=0)
                name = "α" if vary == "alpha" else "ε"
                ax.plot(x, y, marker="o", label=f"{name}={value:g} (n={len(rs)})")
            fixed_name = "ε" if vary == "alpha" else "α"
            ax.set_title(f"SMERL {task} + {condition_label(perturbation)}, "
                         f"{fixed_name}={fixed_value:g}")
            ax.set_xlabel(condition_xlabel(perturbation))
            ax.set_ylabel("episode return (selected latent)")
            ax.legend(fontsize=8)
            fig.tight_layout()
            tag = "alpha" if vary == "alpha" else "eps"
            path = os.path.join(out, f"sensitivity_{task}_{perturbation}_{tag}.png")
            fig.savefig(path, dpi=120)
            plt.close(fig)
            written.append(path)
    return written


def paths_plot(run: dict, path: str) -> str | None:
    """Each latent's path: planar tasks get one panel per recording (the training task first),
    world axes, the perturbation's boxes filled where they are and, on the training-task panel,
    the first perturbed recording's boxes dashed (where they would stand); other tasks one
    panel of torso height against x."""
    recordings = run.get("recordings") or (
        [{"name": "train", "level": None, "paths": run["paths"], "outlines": []}]
        if run.get("paths") else [])
    if not recordings:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    from smerl_dmc.recording import latent_color

    planar = run["task"] == "nav2d"
    if not planar:
        recordings = recordings[:1]
    n = len(recordings)
    fig, axes = plt.subplots(1, n, figsize=(5 * n, 5) if planar else (8, 3), squeeze=False)
    ghost = next((r["outlines"] for r in recordings if r["outlines"]), [])
    for ax, rec in zip(axes[0], recordings, strict=True):
        for k, xyz in sorted(rec["paths"].items()):
            xy = xyz[:, [0, 1]] if planar else xyz[:, [0, 2]]
            ax.plot(xy[:, 0], xy[:, 1], color=latent_color(k) / 255, label=f"z={k}",
                    linewidth=2)
            ax.plot(xy[-1, 0], xy[-1, 1], "o", color=latent_color(k) / 255)
        if planar:
            for o in rec["outlines"]:
                ax.add_patch(Polygon(o, closed=True, color="0.4", alpha=0.8))
            if not rec["outlines"]:
                for o in ghost:
                    ax.add_patch(Polygon(o, closed=True, fill=False, linestyle="--",
                                         edgecolor="0.4"))
            first = next(iter(rec["paths"].values()))
            ax.plot(first[0, 0], first[0, 1], "ks")
            ax.set_aspect("equal")
            ax.set_xlim(-1, 4.5)
            ax.set_ylim(-1, 4.5)
        where = "training task" if rec["name"] == "train" else rec["name"].replace("_", " ")
        ax.set_title(f"{run['label']}: {where}", fontsize=9)
        ax.set_xlabel("x")
        ax.set_ylabel("y" if planar else "torso z")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def make_report(runs: list[dict], out: str) -> dict[str, list[str]]:
    """Writes every table and figure the runs support; returns {"png": [...], "md": [...]}."""
    os.makedirs(out, exist_ok=True)
    written: dict[str, list[str]] = {"png": [], "md": []}
    tasks_perts = sorted({(r["task"], p) for r in runs for p in r["evals"]})
    md = ["# SMERL report", ""]
    for task, pert in tasks_perts:
        agg = aggregate(runs, task, pert)
        costs, eps = passing_costs(runs, task, pert), epsilon(runs, task)
        md.append(robustness_table(agg, task, pert, costs, eps))
        written["png"].append(robustness_plot(agg, task, pert,
                                              os.path.join(out, f"robustness_{task}_{pert}.png")))
        sub_path = os.path.join(out, f"suboptimality_{task}_{pert}.png")
        if costs is not None:
            sub = passing_cost_plot(agg, task, pert, costs, eps, sub_path)
        else:
            sub = suboptimality_plot(runs, task, pert, sub_path)
        if sub:
            written["png"].append(sub)
        written["png"].extend(sensitivity_plots(runs, task, pert, out))
        for r in runs:
            if r["task"] == task and pert in r["evals"] and r["method"] != "sac":
                table = latent_table(r, pert)
                p = os.path.join(out, f"latents_{task}_{pert}_{r['label']}.md")
                with open(p, "w") as f:
                    f.write(table)
                written["md"].append(p)
                if r["method"] == "smerl":
                    md.append(table)
    if any(r.get("final") for r in runs):
        md.append(run_summary_table(runs))
    for r in runs:
        p = paths_plot(r, os.path.join(out, f"paths_{r['task']}_{r['label']}.png"))
        if p:
            written["png"].append(p)
    summary = os.path.join(out, "report.md")
    with open(summary, "w") as f:
        f.write("\n".join(md))
    written["md"].insert(0, summary)
    return written
