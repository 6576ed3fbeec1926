"""Tables and figures like the paper's, from run directories' evaluation JSONs.

Inputs are *run records*: ``{"task", "method", "seed", "alpha", "eps_fraction", "label",
"config", "evals": {condition: eval_json}, "paths": {latent: [T, 3] array} | None}``, built from
run directories by ``load_run``. How a run is shown is the caller's to say, in fields it adds to
the record (this module knows no method, task or perturbation by name):

- ``method_label`` (tables and legends; default: the method's name), ``method_style``
  (matplotlib keyword arguments of its curves; default: matplotlib's), ``method_order`` (the
  methods' order in tables and figures; default: after every ordered method, by name);
- ``xlabels``: ``{condition: level axis label}`` (default: the condition's name);
- ``featured``: the run's method is the one under study (default False). Its runs get the
  per-latent tables in the summary (Tables 4-5, the lowest seed of each group), the
  sub-optimality figure and the ε of the passing-cost figure; its groups are compared with every
  other group by probability of improvement, and its sensitivity figures carry no method suffix;
- ``latent_tables``: write the run's ``latents_*.md`` tables (default True; False for a method
  with one policy, where there is nothing to select);
- ``planar`` (the task moves in the x-y plane: paths are drawn from above, one panel per
  recording; default False) and ``extent`` (``(x0, x1, y0, y1)`` of a planar path figure, or
  None: matplotlib's).

Runs are grouped by their identity (``run_groups``): task,
method and every config value that differs between that method's runs except the seed and
bookkeeping fields; only seeds are averaged. A condition is an eval file's stem (``obstacle``,
``force_pulse``, ``force_sustained``, ``motor``, ``wall``; older runs' ``force``), written
``<perturbation>`` below and titled by ``condition_label`` (``force (pulse)``). Outputs (PNG,
markdown and JSON under ``out``):

- ``robustness_<task>_<perturbation>.png`` + a markdown table: per run group, the reported return
  of the selected latent per level, mean over seeds with a ±0.5·std band (numpy ddof=0, as the
  official plotting script) and a bootstrap 95% CI over seeds in the table (Figure 5);
- ``latents_<task>_<perturbation>_<run>.md``: per-latent selection means per level with the
  selected latent marked (Tables 4-9);
- ``suboptimality_<task>_<perturbation>.png`` (Figure 8): where the evaluation carries the exact
  ``reference_returns`` of its level grid (an exactly solvable task), every method's reported
  return against the exact cost of passing each level, R_M(π*_M) − R_M(π*_M′), in units of
  SMERL's ε, with the ε-ball's edge marked (``passing_cost_plot``); elsewhere
  SMERL's reported return against the sub-optimality of the selected latent on the unperturbed
  task, max_z R(z) − R(selected), a proxy for that quantity;
- ``sensitivity_<task>_<perturbation>[_<method>]_{alpha,eps}.png``: curves per α (the other
  values fixed) and per ε, for every method whose runs vary them (Figures 6-7; SMERL's files
  carry no method name);
- per condition, in ``report.md`` and ``aggregate_<task>_<perturbation>.json``: each run group's
  level-mean (mean over levels of the reported return, per seed) with a bootstrap CI over seeds,
  a rank table (groups ranked per level by their mean over seeds) and rliable's IQM and
  probability of improvement of SMERL over every other method, with stratified bootstrap CIs,
  on per-level min-max normalised scores (``rliable_statistics``);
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

# Where a run record does not say its method's place (``method_order``): after every ordered one.
_UNORDERED = float("inf")


def condition_label(name: str) -> str:
    """How an evaluation condition (an eval file's stem) reads in titles: ``force_pulse`` ->
    ``force (pulse)``; a plain perturbation name (``obstacle``, an old ``force``) is itself."""
    base, sep, variant = name.partition("_")
    return f"{base} ({variant.replace('_', ' ')})" if sep and base and variant else name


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
        "config": cfg,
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
    diversity reward applied). Reads ``metrics.csv`` or, where a committed result keeps it
    compressed, ``metrics.csv.gz``; None without either."""
    import csv
    import gzip

    if os.path.exists(metrics_csv):
        f = open(metrics_csv, newline="")
    elif os.path.exists(metrics_csv + ".gz"):
        f = gzip.open(metrics_csv + ".gz", "rt", newline="")
    else:
        return None
    with f:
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
    for r in sorted(runs, key=lambda r: (r["task"], _method_order(r), r["label"])):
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
                     f"{gate:.0%}" if gate is not None and _gated(r) else "—"]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _gated(record: dict) -> bool:
    """Whether the run's agent config has SMERL's gate on (its gate fraction means something)."""
    return bool(((record.get("config") or {}).get("agent") or {}).get("gate"))


def _method_order(record: dict) -> float:
    """A run record's or run group's ``method_order`` (``_UNORDERED`` where it has none)."""
    order = record.get("method_order")
    return _UNORDERED if order is None else order


def bootstrap_ci(values: Sequence[float], *, n_boot: int = 2000, level: float = 0.95,
                 seed: int = 0, strata: Sequence | None = None) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean (resampling the values, e.g. seeds). With ``strata``
    (one label per value), values are resampled within each stratum, in sorted label order,
    so every resample keeps each stratum's size."""
    v = np.asarray(values, dtype=float)
    if len(v) == 1:
        return float(v[0]), float(v[0])
    rng = np.random.default_rng(seed)
    if strata is None:
        means = v[rng.integers(0, len(v), size=(n_boot, len(v)))].mean(axis=1)
    else:
        labels = np.asarray(strata)
        total = np.zeros(n_boot)
        for g in np.unique(labels):
            idx = np.flatnonzero(labels == g)
            total += v[idx][rng.integers(0, len(idx), size=(n_boot, len(idx)))].sum(axis=1)
        means = total / len(v)
    lo, hi = np.quantile(means, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)


# Config keys that do not make two runs different experiments: the seed (what is averaged), the
# run's own name fields, where and how fast it ran, how often it logged, and settings used only
# by the end-of-run summary (final.json) or as evaluation defaults (the condition list, the
# force alias, worker counts). Keys naming a directory or file are skipped as well.
IDENTITY_IGNORED = frozenset({
    "seed", "task", "method", "format", "agent.method", "agent.seed",
    "agent.num_threads", "agent.device", "checkpoint_every", "log_every",
    "r_sac_episodes", "final_episodes", "eval.workers", "eval.perturbations",
    "eval.force_mode",
})
# R_SAC and the threshold only act through SMERL's gate; other methods record them unused (SAC
# seed 0 measures R_SAC and so has none), so they are part of a run's identity only when gated.
GATE_KEYS = frozenset({"agent.r_sac", "agent.threshold"})
IDENTITY_SHORT = {"agent.alpha": "α", "agent.eps_fraction": "ε"}
_PATHLIKE = ("workdir", "root", "dir", "logdir", "path")


def _flatten(config: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in config.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _identity_fields(run: dict) -> dict:
    """The run's config, flattened to dotted keys, without the keys that never tell runs apart
    (``IDENTITY_IGNORED``, path-like keys, and R_SAC/threshold of an ungated method)."""
    flat = _flatten(run.get("config") or {})
    gated = flat.get("agent.gate", False)
    out = {}
    for k, v in flat.items():
        last = k.rsplit(".", 1)[-1]
        if k in IDENTITY_IGNORED or last in _PATHLIKE or last.endswith(("_dir", "_path")):
            continue
        if k in GATE_KEYS and not gated:
            continue
        out[k] = v
    return out


_ABSENT = object()


def _canon(value) -> str:
    return "<absent>" if value is _ABSENT else json.dumps(value, sort_keys=True)


def _identity_key_order(keys: Iterable[str]) -> list[str]:
    return sorted(keys, key=lambda k: (list(IDENTITY_SHORT).index(k) if k in IDENTITY_SHORT
                                       else len(IDENTITY_SHORT), k))


def format_value(value) -> str:
    if value is _ABSENT or value is None:
        return "—"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, float | int):
        return f"{value:g}"
    if isinstance(value, list | tuple):
        return "+".join(format_value(v) for v in value)
    return str(value)


def _sort_value(value):
    if isinstance(value, bool) or not isinstance(value, float | int):
        return (1, 0.0, _canon(value))
    return (0, float(value), "")


def run_groups(runs: Iterable[dict], task: str | None = None) -> list[dict]:
    """Runs grouped by identity: task, method, and the value of every config key that differs
    between that task's runs of that method (seed and bookkeeping excluded, see
    ``IDENTITY_IGNORED``). Each group: ``{"id", "task", "method", "identity" {key: value},
    "label", "runs"}``; ``id`` and ``label`` are the method (``smerl``, ``SMERL``) when the
    method has one group, else carry the identity (``smerl[agent.alpha=1,agent.eps_fraction=
    0.2]``, ``SMERL (α=1, ε=0.2)``). Ordered by method, then identity values. Two runs of one
    group with the same seed raise ValueError (they would be averaged as two seeds)."""
    by_method: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in runs:
        if task is None or r["task"] == task:
            by_method[(r["task"], r["method"])].append(r)
    groups = []
    for (t, method), rs in by_method.items():
        fields = [_identity_fields(r) for r in rs]
        keys = set().union(*fields)
        varying = _identity_key_order(
            k for k in keys if len({_canon(f.get(k, _ABSENT)) for f in fields}) > 1)
        members: dict[tuple, list[dict]] = defaultdict(list)
        values: dict[tuple, dict] = {}
        for r, f in zip(rs, fields, strict=True):
            ident = {k: f.get(k, _ABSENT) for k in varying}
            key = tuple(_canon(v) for v in ident.values())
            members[key].append(r)
            values[key] = ident
        for key, group_runs in members.items():
            ident = values[key]
            seen: dict[int, str] = {}
            for r in group_runs:
                if r["seed"] in seen:
                    raise ValueError(f"{r['workdir']} and {seen[r['seed']]} are the same run "
                                     f"(task, method, config and seed {r['seed']})")
                seen[r["seed"]] = r["workdir"]
            name = rs[0].get("method_label") or method
            if len(members) > 1:
                gid = method + "[" + ",".join(f"{k}={format_value(v)}"
                                              for k, v in ident.items()) + "]"
                label = name + " (" + ", ".join(
                    f"{IDENTITY_SHORT.get(k, k.removeprefix('agent.'))}={format_value(v)}"
                    for k, v in ident.items()) + ")"
            else:
                gid, label = method, name
            groups.append({"id": gid, "task": t, "method": method,
                           "identity": {k: (None if v is _ABSENT else v)
                                        for k, v in ident.items()},
                           "label": label, "method_label": name,
                           "method_style": dict(rs[0].get("method_style") or {}),
                           "method_order": rs[0].get("method_order"),
                           "featured": bool(rs[0].get("featured")),
                           "runs": sorted(group_runs, key=lambda r: r["seed"])})
    return sorted(groups, key=lambda g: (g["task"], _method_order(g), g["method"],
                                         [_sort_value(v) for v in g["identity"].values()]))


def aggregate(runs: Iterable[dict], task: str, perturbation: str) -> dict:
    """{group id: {"label", "method", "identity", "levels", "per_seed" [S, L], "mean", "std",
    "ci_lo", "ci_hi", "seeds", "workdirs", "method_label", "method_style", "featured", "xlabel"}}:
    per run group (``run_groups``) holding an evaluation of ``perturbation``, its seeds'
    reported returns and their statistics (only seeds are averaged), in the groups' order;
    ``xlabel`` is the level axis label of ``perturbation`` (the runs' ``xlabels``, else its
    name)."""
    runs = list(runs)
    out = {}
    for g in run_groups(runs, task):
        rs = [r for r in g["runs"] if perturbation in r["evals"]]
        if not rs:
            continue
        levels = rs[0]["evals"][perturbation]["levels"]
        for r in rs:
            if r["evals"][perturbation]["levels"] != levels:
                raise ValueError(f"{r['workdir']}: level grid differs from {rs[0]['workdir']}")
        per_seed = np.array([r["evals"][perturbation]["reported_return"] for r in rs], float)
        cis = [bootstrap_ci(per_seed[:, j]) for j in range(per_seed.shape[1])]
        out[g["id"]] = {
            "label": g["label"],
            "method": g["method"],
            "identity": g["identity"],
            "levels": levels,
            "per_seed": per_seed,
            "seeds": [r["seed"] for r in rs],
            "workdirs": [r["workdir"] for r in rs],
            "mean": per_seed.mean(axis=0),
            "std": per_seed.std(axis=0),  # ddof=0 like the official plots
            "ci_lo": np.array([c[0] for c in cis]),
            "ci_hi": np.array([c[1] for c in cis]),
            "method_label": g["method_label"],
            "method_style": g["method_style"],
            "featured": g["featured"],
            "xlabel": (rs[0].get("xlabels") or {}).get(perturbation, perturbation),
        }
    return out


def _xlabel(agg: dict, perturbation: str) -> str:
    """The level axis label of the groups' condition (``aggregate``'s ``xlabel``)."""
    return next((a["xlabel"] for a in agg.values()), perturbation)


def _common_levels(agg: dict, what: str) -> list:
    levels = None
    for gid, a in agg.items():
        if levels is None:
            levels, first = a["levels"], gid
        elif a["levels"] != levels:
            raise ValueError(f"{what}: {a['label']} was evaluated on another level grid than "
                             f"{agg[first]['label']}")
    return levels


def level_means(agg: dict) -> dict:
    """{group id: {"per_seed" [S], "mean", "ci_lo", "ci_hi"}}: per seed, the mean over the
    condition's levels of the reported return; over seeds, their mean and a percentile
    bootstrap 95% CI (``bootstrap_ci``)."""
    out = {}
    for gid, a in agg.items():
        per_seed = a["per_seed"].mean(axis=1)
        lo, hi = bootstrap_ci(per_seed)
        out[gid] = {"per_seed": per_seed, "mean": float(per_seed.mean()), "ci_lo": lo,
                    "ci_hi": hi}
    return out


def rank_table(agg: dict) -> dict:
    """Groups ranked per level by their mean over seeds (1 = highest return; ties share the
    mean of their ranks): ``{"groups" [G], "levels" [L], "ranks" [L, G], "mean_rank" [G]}``."""
    from scipy.stats import rankdata

    gids = list(agg)
    levels = _common_levels(agg, "rank table")
    means = np.array([agg[g]["mean"] for g in gids])  # [G, L]
    ranks = np.array([rankdata(-means[:, j], method="average") for j in range(len(levels))])
    return {"groups": gids, "levels": levels, "ranks": ranks, "mean_rank": ranks.mean(axis=0)}


def normalised_scores(agg: dict) -> dict[str, np.ndarray]:
    """rliable's score matrices: per group, runs (seeds) × levels of the reported return,
    min-max normalised per level over every run of every group at that level (0 = the worst
    run at that level, 1 = the best); a level where every run scored the same is 0.5."""
    _common_levels(agg, "score matrix")
    pooled = np.concatenate([a["per_seed"] for a in agg.values()], axis=0)  # [N, L]
    lo, hi = pooled.min(axis=0), pooled.max(axis=0)
    span = hi - lo
    out = {}
    for gid, a in agg.items():
        x = a["per_seed"]
        out[gid] = np.where(span > 0, (x - lo) / np.where(span > 0, span, 1.0), 0.5)
    return out


def rliable_statistics(agg: dict, *, reps: int = 2000, seed: int = 0) -> dict:
    """Aggregate statistics by rliable (Agarwal et al. 2021) on ``normalised_scores``:
    per group the IQM (``metrics.aggregate_iqm``) and, for every SMERL group against every group
    of another method, the probability of improvement (``metrics.probability_of_improvement``),
    each with a stratified bootstrap 95% CI (``library.get_interval_estimates``, percentile,
    ``reps`` resamples of the runs within each level). rliable draws its resamples from numpy's
    global generator: it is seeded with ``seed`` before each estimate and restored after, so
    every number is reproducible and independent of the others.
    Returns ``{"iqm": {gid: (point, lo, hi)}, "poi": {(smerl gid, other gid): (point, lo, hi)},
    "scores": {gid: [S, L]}, "reps": reps}``."""
    from absl import logging as absl_logging
    from rliable import library as rly
    from rliable import metrics

    scores = normalised_scores(agg)

    def estimate(data, func):
        state, verbosity = np.random.get_state(), absl_logging.get_verbosity()
        np.random.seed(seed)
        absl_logging.set_verbosity(absl_logging.WARNING)  # rliable logs a line per estimate
        try:
            point, interval = rly.get_interval_estimates({"x": data}, func, reps=reps)
        finally:
            np.random.set_state(state)
            absl_logging.set_verbosity(verbosity)
        return float(point["x"][0]), float(interval["x"][0, 0]), float(interval["x"][1, 0])

    iqm = {gid: estimate(x, lambda s: np.array([metrics.aggregate_iqm(s)]))
           for gid, x in scores.items()}
    poi = {}
    for x in agg:
        if not agg[x].get("featured"):
            continue
        for y in agg:
            if not agg[y].get("featured"):
                poi[(x, y)] = estimate([scores[x], scores[y]], lambda a, b: np.array(
                    [metrics.probability_of_improvement(a, b)]))
    return {"iqm": iqm, "poi": poi, "scores": scores, "reps": reps}


def aggregate_tables(agg: dict, task: str, perturbation: str, stats: dict | None) -> str:
    """Markdown: level-means with CIs and mean ranks, the per-level rank table, rliable's IQM
    and probability of improvement (``stats`` from ``rliable_statistics``; None leaves them out)."""
    gids = list(agg)
    lm, rt = level_means(agg), rank_table(agg)
    title = f"{task} + {condition_label(perturbation)}"
    lines = [f"### {title}: level-mean and ranks", "",
             "level-mean: per seed, the mean over the levels of the reported return; mean over "
             "seeds [bootstrap 95% CI over seeds]. rank: per level, groups ranked by their mean "
             "over seeds (1 = best; ties share their mean rank)", "",
             "| method | seeds | level-mean [95% CI] | mean rank |", "|---|---|---|---|"]
    for k, g in enumerate(gids):
        m = lm[g]
        lines.append(f"| {agg[g]['label']} | {len(agg[g]['seeds'])} | {m['mean']:.1f} "
                     f"[{m['ci_lo']:.1f}, {m['ci_hi']:.1f}] | {rt['mean_rank'][k]:.2f} |")
    lines += ["", "| level | " + " | ".join(agg[g]["label"] for g in gids) + " |",
              "|---|" + "---|" * len(gids)]
    for j, lv in enumerate(rt["levels"]):
        lines.append(f"| {lv:g} | " + " | ".join(f"{x:g}" for x in rt["ranks"][j]) + " |")
    lines.append("| mean rank | " + " | ".join(f"{x:.2f}" for x in rt["mean_rank"]) + " |")
    if stats is not None:
        n_levels = len(rt["levels"])
        lines += ["", f"### {title}: aggregate statistics (rliable)", "",
                  "scores: runs × levels of the reported return, min-max normalised per level "
                  "over every run of every method (0 = worst run, 1 = best); IQM and probability "
                  f"of improvement with stratified bootstrap 95% CIs ({stats['reps']} resamples "
                  "of the runs within each level)", "",
                  "| method | runs × levels | IQM [95% CI] |", "|---|---|---|"]
        for g in gids:
            p, lo, hi = stats["iqm"][g]
            lines.append(f"| {agg[g]['label']} | {len(agg[g]['seeds'])} × {n_levels} | "
                         f"{p:.3f} [{lo:.3f}, {hi:.3f}] |")
        if stats["poi"]:
            lines += ["", "| P(X > Y) | X | Y | [95% CI] |", "|---|---|---|---|"]
            for (x, y), (p, lo, hi) in stats["poi"].items():
                lines.append(f"| {p:.3f} | {agg[x]['label']} | {agg[y]['label']} | "
                             f"[{lo:.3f}, {hi:.3f}] |")
    return "\n".join(lines) + "\n"


def aggregate_json(agg: dict, stats: dict | None) -> dict:
    """The numbers of ``aggregate_tables`` as JSON (what ``aggregate_<task>_<cond>.json`` holds)."""
    lm, rt = level_means(agg), rank_table(agg)
    groups = []
    for k, g in enumerate(agg):
        a = agg[g]
        entry = {"id": g, "label": a["label"], "method": a["method"], "identity": a["identity"],
                 "seeds": a["seeds"], "workdirs": a["workdirs"],
                 "reported_return": a["per_seed"].tolist(), "mean": a["mean"].tolist(),
                 "level_mean": {"per_seed": lm[g]["per_seed"].tolist(), "mean": lm[g]["mean"],
                                "ci95": [lm[g]["ci_lo"], lm[g]["ci_hi"]]},
                 "ranks": rt["ranks"][:, k].tolist(), "mean_rank": float(rt["mean_rank"][k])}
        if stats is not None:
            p, lo, hi = stats["iqm"][g]
            entry["normalised_scores"] = stats["scores"][g].tolist()
            entry["iqm"] = {"point": p, "ci95": [lo, hi]}
        groups.append(entry)
    out = {"levels": rt["levels"], "groups": groups}
    if stats is not None:
        out["rliable"] = {"reps": stats["reps"], "normalisation": "min-max per level over "
                          "every run of every group", "probability_of_improvement": [
                              {"x": x, "y": y, "point": p, "ci95": [lo, hi]}
                              for (x, y), (p, lo, hi) in stats["poi"].items()]}
    return out


def _style(agg: dict, gid: str) -> dict:
    """The method's marker; its colour and width only when it is the method's one group."""
    method = agg[gid]["method"]
    style = dict(agg[gid].get("method_style") or {})
    if sum(a["method"] == method for a in agg.values()) > 1:
        style.pop("color", None)
        style.pop("linewidth", None)
    return style


def epsilon(runs: Iterable[dict], task: str) -> tuple[float, float] | None:
    """(ε, threshold) of the task's SMERL runs: ε = eps_fraction·|R_SAC|, threshold R_SAC − ε
    (None without a SMERL run that holds R_SAC; ValueError if they disagree)."""
    found = {(float(r["eps_fraction"]) * abs(float(r["r_sac"])),
              float(r["r_sac"]) - float(r["eps_fraction"]) * abs(float(r["r_sac"])))
             for r in runs if r["task"] == task and r.get("featured")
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
    methods = list(agg)
    levels = agg[methods[0]]["levels"]
    extra = costs is not None
    cost_head = (" passing cost" + (" (ε)" if eps else "") + " |") if extra else ""
    head = "| level |" + cost_head + " " + " | ".join(
        f"{agg[m]['label']} (n={len(agg[m]['seeds'])})" for m in methods) + " |"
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


def _curves(ax, agg: dict, x=None) -> None:
    """Each group's mean over seeds against the levels (or ``x``), with a ±0.5·std band."""
    for m in agg:
        a = agg[m]
        xs = np.asarray(a["levels"] if x is None else x)
        (line,) = ax.plot(xs, a["mean"], label=a["label"], **_style(agg, m))
        ax.fill_between(xs, a["mean"] - 0.5 * a["std"], a["mean"] + 0.5 * a["std"], alpha=0.25,
                        color=line.get_color())


def _save_curves(fig, ax, title: str, path: str, legend_size: int) -> str:
    """The return axis, title and legend of a curves figure; writes and closes it."""
    import matplotlib.pyplot as plt

    ax.set_ylabel("episode return (selected latent)")
    ax.set_title(title)
    ax.legend(fontsize=legend_size)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def passing_cost_plot(agg: dict, task: str, perturbation: str, costs, eps, path: str) -> str:
    """Figure 8 with the exact x axis: every method's reported return against the cost of
    passing each level (in ε where SMERL's ε is known), the ε-ball's edge (cost = ε) marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    unit = eps[0] if eps else 1.0
    fig, ax = plt.subplots(figsize=(6.5, 4))
    _curves(ax, agg, np.asarray(costs) / unit)
    if eps:
        ax.axvline(1.0, color="gray", linestyle="--", label="cost = ε (ε-ball edge)")
    ax.set_xlabel("exact cost of passing, R_M(π*_M) − R_M(π*_M′)"
                  + (" (units of ε)" if eps else ""))
    return _save_curves(fig, ax, f"{task} + {condition_label(perturbation)}", path, 7)


def robustness_plot(agg: dict, task: str, perturbation: str, path: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    _curves(ax, agg)
    ax.set_xlabel(_xlabel(agg, perturbation))
    return _save_curves(fig, ax, f"{task} + {condition_label(perturbation)}", path, 8)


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
        if r["task"] != task or not r.get("featured") or perturbation not in r["evals"]:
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
    name = next(r.get("method_label") or r["method"] for r in runs
                if r["task"] == task and r.get("featured"))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    ax.scatter(xs, ys, color="black", marker="x")
    ax.set_xlabel("sub-optimality on the train task: max_z R(z) − R(selected)")
    ax.set_ylabel(f"{name} reported return")
    ax.set_title(f"{task} + {condition_label(perturbation)}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


SENSITIVITY_KEYS = (("agent.alpha", "alpha", "α"), ("agent.eps_fraction", "eps", "ε"))


def sensitivity_plots(runs, task, perturbation, out) -> list[str]:
    """Figures 6-7: for every method whose run groups vary α (``agent.alpha``) or ε
    (``agent.eps_fraction``), one figure per swept key, with one panel per combination of the
    group's other varying values that holds at least two values of the key, a curve per value
    (mean over its seeds, ±0.5 std band). Files
    ``sensitivity_<task>_<perturbation>_{alpha,eps}.png`` for the featured method (SMERL),
    ``sensitivity_<task>_<perturbation>_<method>_{alpha,eps}.png`` otherwise."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    agg = aggregate(runs, task, perturbation)
    written = []
    for method in dict.fromkeys(a["method"] for a in agg.values()):
        mine = {g: a for g, a in agg.items() if a["method"] == method}
        for key, tag, name in SENSITIVITY_KEYS:
            panels: dict[tuple, list[str]] = defaultdict(list)
            for g, a in mine.items():
                if key in a["identity"]:
                    rest = tuple((k, _canon(v)) for k, v in a["identity"].items() if k != key)
                    panels[rest].append(g)
            panels = {k: v for k, v in panels.items() if len(v) >= 2}
            if not panels:
                continue
            fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4), squeeze=False)
            for ax, gids in zip(axes[0], panels.values(), strict=True):
                for g in sorted(gids, key=lambda g: _sort_value(mine[g]["identity"][key])):
                    a = mine[g]
                    x = np.asarray(a["levels"])
                    (line,) = ax.plot(x, a["mean"], marker="o", label=(
                        f"{name}={format_value(a['identity'][key])} (n={len(a['seeds'])})"))
                    ax.fill_between(x, a["mean"] - 0.5 * a["std"], a["mean"] + 0.5 * a["std"],
                                    alpha=0.2, color=line.get_color())
                fixed = ", ".join(
                    f"{IDENTITY_SHORT.get(k, k.removeprefix('agent.'))}={format_value(v)}"
                    for k, v in mine[gids[0]]["identity"].items() if k != key)
                ax.set_title(f"{mine[gids[0]]['method_label']} {task} + "
                             f"{condition_label(perturbation)}" + (f", {fixed}" if fixed else ""),
                             fontsize=9)
                ax.set_xlabel(_xlabel(agg, perturbation))
                ax.set_ylabel("episode return (selected latent)")
                ax.legend(fontsize=8)
            fig.tight_layout()
            featured = next(iter(mine.values())).get("featured")
            stem = f"sensitivity_{task}_{perturbation}" + ("" if featured else f"_{method}")
            path = os.path.join(out, f"{stem}_{tag}.png")
            fig.savefig(path, dpi=120)
            plt.close(fig)
            written.append(path)
    return written


def paths_plot(run: dict, path: str) -> str | None:
    """Each latent's path: planar tasks (the record's ``planar``) get one panel per recording
    (the training task first), world axes (the record's ``extent``, where it gives one), the
    perturbation's boxes filled where they are and, on the training-task panel, the first
    perturbed recording's boxes dashed (where they would stand); other tasks one panel of torso
    height against x."""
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

    planar = bool(run.get("planar", False))
    extent = run.get("extent")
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
            if extent is not None:
                ax.set_xlim(extent[0], extent[1])
                ax.set_ylim(extent[2], extent[3])
        where = "training task" if rec["name"] == "train" else rec["name"].replace("_", " ")
        ax.set_title(f"{run['label']}: {where}", fontsize=9)
        ax.set_xlabel("x")
        ax.set_ylabel("y" if planar else "torso z")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def make_report(runs: list[dict], out: str, *, reps: int = 2000) -> dict[str, list[str]]:
    """Writes every table and figure the runs support; returns {"png": [...], "md": [...],
    "json": [...]}. ``reps``: rliable's bootstrap resamples per estimate."""
    os.makedirs(out, exist_ok=True)
    written: dict[str, list[str]] = {"png": [], "md": [], "json": []}
    tasks_perts = sorted({(r["task"], p) for r in runs for p in r["evals"]})
    md = ["# SMERL report", ""]
    for task, pert in tasks_perts:
        agg = aggregate(runs, task, pert)
        _common_levels(agg, f"{task} + {condition_label(pert)}")
        costs = passing_costs(runs, task, pert)
        eps = epsilon(runs, task) if costs is not None else None
        md.append(robustness_table(agg, task, pert, costs, eps))
        # rliable's bootstrap resamples runs: with one run in a group its CI is the point
        # itself, so the statistics need two seeds per group (and cost ~20 s an estimate)
        enough = min(len(a["seeds"]) for a in agg.values()) >= 2
        stats = rliable_statistics(agg, reps=reps) if enough else None
        md.append(aggregate_tables(agg, task, pert, stats))
        if not enough:
            md.append("(rliable's IQM and probability of improvement are left out: they need "
                      "at least two seeds per group.)\n")
        p = os.path.join(out, f"aggregate_{task}_{pert}.json")
        with open(p, "w") as f:
            json.dump(aggregate_json(agg, stats), f, indent=1)
        written["json"].append(p)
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
            if r["task"] == task and pert in r["evals"] and r.get("latent_tables", True):
                table = latent_table(r, pert)
                p = os.path.join(out, f"latents_{task}_{pert}_{r['label']}.md")
                with open(p, "w") as f:
                    f.write(table)
                written["md"].append(p)
        # Tables 4-5 in the summary: each SMERL group's lowest seed (seed 0 where it ran)
        for a in agg.values():
            if a.get("featured"):
                first = a["workdirs"][int(np.argmin(a["seeds"]))]
                md.append(latent_table(next(r for r in runs if r["workdir"] == first), pert))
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
