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
  of the selected latent per level, mean over seeds (bold) with a ±0.5·std band (numpy ddof=0,
  as the official plotting script) and each seed's own curve (thin), and a bootstrap 95% CI
  over seeds in the table (Figure 5);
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
- per condition, in ``report.md`` and ``aggregate_<task>_<perturbation>.json``, with the run
  (seed) as the unit of every statistic: each run group's level-mean (a run's score on the
  condition: the mean over its levels of its reported return) with a bootstrap CI resampling
  whole runs, a rank table (groups ranked per level by their mean over seeds), each run's
  level-mean with its gate health, and rliable's IQM and probability of improvement of SMERL
  over every other method on runs × 1 matrices of the runs' level-means (return units), with
  bootstrap CIs resampling whole runs (``rliable_statistics``), each P(X > Y) beside the
  two-sided permutation p of the difference of mean level-means over relabellings of the seed
  labels (``permutation_test``: exact up to ``PERMUTATION_EXACT_MAX`` relabellings);
- per task, over its conditions (``aggregate_<task>.json``): the same IQM, probability of
  improvement and permutation p on runs × conditions matrices of the runs' level-means,
  min-max normalised per condition, with CIs that resample whole runs
  (``condition_statistics``);
- small samples are said as they are: a group of one run prints its value without an
  interval, and where a percentile bootstrap CI of n runs is their [min, max] (n ≤ 3) the text
  gives its coverage, 1 − 2·0.5^n (``interval_notes``), and the smallest p the seed counts
  allow (``permutation_notes``);
- gate health (``training_summary``'s ``gate``): for every run whose agent config has SMERL's
  gate, the share of its training episodes whose own task return is at or above the threshold
  over the last 20% of env steps and over the whole run, in the run summary and the
  per-condition per-run tables; a gated run with no episode at or above it is marked
  ``GATE_NEVER_OPENED`` in every table and legend (``shown_label``) and stays in the means;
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

from smerl_dmc import files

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
        "training": training_summary(os.path.join(workdir, "metrics.csv"),
                                     threshold=run_threshold(cfg, final)),
    }


def run_threshold(config: dict | None, final: dict | None = None) -> float | None:
    """SMERL's gate threshold of a run whose agent config has the gate on: final.json's
    ``threshold``, else the config's absolute ``agent.threshold``, else R_SAC − eps_fraction ·
    |R_SAC| from ``agent.r_sac`` and ``agent.eps_fraction``; None for an ungated run or where
    none of these is recorded (a threshold that moves, ``online_r_star``, is read per episode
    from metrics.csv's ``threshold`` column by ``training_summary``)."""
    agent = (config or {}).get("agent") or {}
    if not agent.get("gate"):
        return None
    for value in ((final or {}).get("threshold"), agent.get("threshold")):
        if value is not None and np.isfinite(float(value)):
            return float(value)
    r_sac, eps = agent.get("r_sac"), agent.get("eps_fraction")
    if r_sac is not None and eps is not None:
        return float(r_sac) - float(eps) * abs(float(r_sac))
    return None


def _number(text) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return np.nan


def training_summary(metrics_csv: str, last_fraction: float = 0.2,
                     threshold: float | None = None) -> dict | None:
    """Per latent, over the training episodes of the last ``last_fraction`` of env steps: the
    number of episodes, their mean task return and the fraction whose gate was open (SMERL's
    diversity reward applied, as metrics.csv records it). With a gate threshold (``threshold``,
    or a per-episode ``threshold`` column, which takes precedence where it holds a number),
    ``gate`` is the run's gate health: over every latent's episodes, the fraction whose own task
    return is at or above the threshold over the last ``last_fraction`` of env steps
    (``over_last``) and over the whole run (``over_all``), the episode counts, and ``opened``
    (whether any training episode reached the threshold); None without a threshold. Reads
    ``metrics.csv`` or, where a committed result keeps it compressed, ``metrics.csv.gz``; None
    without either."""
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
    over, recent = [], []  # per episode with a threshold: at or above it; in the last part
    for r in rows:
        ret = float(r["task_return"])
        thr = _number(r.get("threshold"))
        thr = thr if not np.isnan(thr) else (np.nan if threshold is None else float(threshold))
        if not np.isnan(thr):
            over.append(ret >= thr)
            recent.append(float(r["env_steps"]) > since)
        if float(r["env_steps"]) > since:
            gate = r.get("gate_open", "")
            per[int(r.get("latent") or 0)].append(
                (ret, float(gate) if gate not in ("", "nan") else np.nan,
                 _number(r.get("episode_length"))))
    health = None
    if over:
        over_a, recent_a = np.array(over), np.array(recent)
        health = {"threshold": threshold, "episodes": int(len(over_a)),
                  "episodes_last": int(recent_a.sum()),
                  "over_all": float(over_a.mean()),
                  "over_last": float(over_a[recent_a].mean()) if recent_a.any() else None,
                  "opened": bool(over_a.any())}
    return {"since_env_steps": since, "gate": health, "latents": {
        z: {"episodes": len(v), "mean_return": float(np.mean([x[0] for x in v])),
            "gate_open_fraction": float(np.nanmean([x[1] for x in v]))
            if not all(np.isnan(x[1]) for x in v) else None,
            "mean_length": float(np.nanmean([x[2] for x in v]))
            if not all(np.isnan(x[2]) for x in v) else None}
        for z, v in sorted(per.items())}}


def mean_episode_length(record: dict) -> float | None:
    """The run's mean training-episode length (control steps) over the last 20% of env steps,
    every latent's episodes weighted by their count: how long the task lasts for its policy (a
    perturbation window that opens at step 10 acts on most of a 500-step episode, on half of a
    20-step sprint). None where metrics.csv has no episode lengths."""
    lat = (record.get("training") or {}).get("latents") or {}
    pairs = [(t["episodes"], t["mean_length"]) for t in lat.values()
             if t.get("mean_length") is not None]
    if not pairs:
        return None
    n = sum(c for c, _ in pairs)
    return float(sum(c * m for c, m in pairs) / n) if n else None


def episode_length_table(runs: Iterable[dict]) -> str:
    """Per run group (``run_groups``: a method at one config): the mean training-episode length
    on the training task (last 20% of env steps), over its runs and per run; "" where no run
    has episode lengths."""
    runs = list(runs)
    lines = []
    for task in sorted({r["task"] for r in runs}):
        for g in run_groups(runs, task):
            values = [(r["label"], mean_episode_length(r)) for r in g["runs"]]
            values = [(label, v) for label, v in values if v is not None]
            if values:
                per_run = ", ".join(f"{label} {v:.0f}" for label, v in values)
                lines.append(f"| {task} | {g['label']} | {np.mean([v for _, v in values]):.1f} "
                             f"| {per_run} |")
    if not lines:
        return ""
    return "\n".join([
        "### Episode length on the training task", "",
        "Mean length (control steps) of the training episodes in the last 20% of env steps, per "
        "method over its runs and per run: the force pulse and the motor failures start at step "
        "10, so a short episode leaves them little to act on.", "",
        "| task | method | mean length | per run |", "|---|---|---|---|", *lines]) + "\n"


# How a run whose gate never opened is marked in every table and legend: no training episode
# reached the threshold, so no transition got the diversity reward and the run trained as SAC-K.
GATE_NEVER_OPENED = "gate never opened (trained as SAC-K)"


def gate_health(record: dict) -> dict | None:
    """The run's gate health (``training_summary``'s ``gate``), for a run whose agent config
    has the gate on; None otherwise or where the run's metrics are not at hand."""
    if not _gated(record):
        return None
    return (record.get("training") or {}).get("gate")


def gate_never_opened(record: dict) -> bool:
    """Whether the gated run's gate never opened: no training episode at or above the
    threshold (False where that is not known, and for a constraint other than the gate, such
    as DOMiNO's mixing, under which such a run still got its diversity reward)."""
    agent = (record.get("config") or {}).get("agent") or {}
    if agent.get("constraint", "gate") != "gate":
        return False
    health = gate_health(record)
    return bool(health and health["episodes"] and not health["opened"])


def _fraction(value) -> str:
    return "—" if value is None else f"{value:.0%}"


def _gate_cells(health: dict | None) -> tuple[str, str]:
    """(last 20%, whole run) cells of a run's share of training episodes at or above the
    threshold."""
    if health is None:
        return "—", "—"
    return _fraction(health["over_last"]), _fraction(health["over_all"])


def run_summary_table(runs: Iterable[dict]) -> str:
    """Per run and latent: deterministic and stochastic returns on the training task
    (final.json), and the last training episodes' mean return and gate-open fraction; per gated
    run its gate health (the share of training episodes at or above the threshold over the last
    20% of env steps and over the whole run), a run whose gate never opened marked."""
    lines = ["### Runs: per-latent returns on the training task and the gate", "",
             "det.: mean deterministic return (final.json); stoch.: mean of fresh stochastic "
             "episodes; train: mean return of the training episodes in the last 20% of steps; "
             "gate: fraction of those episodes with the gate open (SMERL's threshold reached); "
             "≥ threshold (last 20% / whole run): over every latent's training episodes, the "
             "share whose own task return is at or above the threshold, for runs with SMERL's "
             f"gate. A gated run none of whose training episodes reached the threshold is "
             f"marked \"{GATE_NEVER_OPENED}\": its diversity reward was zero throughout.",
             " len: mean length (control steps) of those training episodes.",
             "", "| run | threshold | ≥ threshold (last 20% / whole run) | latent | det. | "
             "stoch. | train | len | gate |", "|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(runs, key=lambda r: (r["task"], _method_order(r), r["label"])):
        final, training = r.get("final") or {}, r.get("training") or {}
        det = final.get("latent_returns") or []
        sto = final.get("stochastic_returns") or []
        thr = final.get("threshold")
        lat = (training.get("latents") or {})
        health = gate_health(r)
        last, whole = _gate_cells(health)
        name = r["label"] + (f" ({GATE_NEVER_OPENED})" if gate_never_opened(r) else "")
        for z in range(max(len(det), len(lat), 1)):
            t = lat.get(z, {})
            gate = t.get("gate_open_fraction")
            first = z == 0
            cells = [name if first else "",
                     (f"{thr:.2f}" if thr is not None else "—") if first else "",
                     (f"{last} / {whole}" if health is not None else "—") if first else "",
                     str(z),
                     f"{det[z]:.2f}" if z < len(det) else "—",
                     f"{sto[z]:.2f}" if z < len(sto) else "—",
                     f"{t['mean_return']:.2f}" if t else "—",
                     f"{t['mean_length']:.0f}" if t.get("mean_length") is not None else "—",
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
            "run_labels": [r["label"] for r in rs],
            "gate": [gate_health(r) for r in rs],
            "never_opened": [r["seed"] for r in rs if gate_never_opened(r)],
        }
    return out


def _gate_note(a: dict) -> str:
    """``seed 2: gate never opened (trained as SAC-K)`` for a group holding such runs, else
    empty."""
    seeds = a.get("never_opened") or []
    if not seeds:
        return ""
    return (("seed " if len(seeds) == 1 else "seeds ") + ", ".join(map(str, seeds))
            + f": {GATE_NEVER_OPENED}")


def shown_label(a: dict, n: bool = False) -> str:
    """A group's label in tables and legends: with ``n``, its number of runs (``SMERL (n=3)``),
    and the runs whose gate never opened marked (``SMERL (n=3; seed 2: gate never opened
    (trained as SAC-K))``)."""
    parts = ([f"n={len(a['seeds'])}"] if n else []) + ([_gate_note(a)] if _gate_note(a) else [])
    return a["label"] + (f" ({'; '.join(parts)})" if parts else "")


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
    """{group id: {"per_seed" [S], "mean", "ci_lo", "ci_hi"}}: per run (seed), its score on the
    condition: the mean over the condition's levels of its reported return; over runs, their
    mean and a percentile bootstrap 95% CI resampling whole runs (``bootstrap_ci``; None and
    None with one run: an interval needs at least two)."""
    out = {}
    for gid, a in agg.items():
        per_seed = a["per_seed"].mean(axis=1)
        lo, hi = bootstrap_ci(per_seed) if len(per_seed) >= 2 else (None, None)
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


# ------------------------------------------------------------------ small-sample honesty
def minmax_coverage(n: int) -> float:
    """The probability that [min, max] of ``n`` independent runs covers the median of the runs'
    distribution: 1 − 2·0.5^n (0.75 for three runs)."""
    return 1.0 - 2.0 * 0.5 ** n


def bootstrap_ci_is_range(n: int, level: float = 0.95) -> bool:
    """Whether a percentile bootstrap ``level`` CI of the mean of ``n`` runs is their own [min,
    max]: a resample made only of the lowest (highest) run has probability n^-n; where that
    is at least the tail (1 − level)/2 the tail quantile is that run (n ≤ 3 at 95%)."""
    return n >= 2 and float(n) ** -n >= (1.0 - level) / 2.0


def interval_notes(ns: Iterable[int], level: float = 0.95, short: bool = False) -> str:
    """Sentences for a table whose groups hold ``ns`` runs: that a group of one run shows its
    value alone, and for each small n whose bootstrap CI is the runs' [min, max], its actual
    coverage (``minmax_coverage``), so nobody reads those intervals as ``level`` ones
    (``short``: one clause each, for the tables after the first of a condition)."""
    ns = sorted(set(int(n) for n in ns))
    out = []
    if 1 in ns:
        out.append("A group of one run shows its value alone: intervals need ≥ 2 runs.")
    for n in ns:
        if bootstrap_ci_is_range(n, level) and short:
            out.append(f"With n = {n} runs a bootstrap CI of a mean is the runs' [min, max], "
                       f"which covers about {minmax_coverage(n):.0%} (1 − 2·0.5^{n}), not "
                       f"{level:.0%}.")
        elif bootstrap_ci_is_range(n, level):
            out.append(
                f"With n = {n} runs a percentile bootstrap {level:.0%} CI of a mean is the runs' "
                f"own [min, max] (a resample of only the lowest run has probability "
                f"{n}^-{n} = {float(n) ** -n:.1%} ≥ {(1 - level) / 2:.1%}); [min, max] of {n} "
                f"runs covers the median of the runs' distribution with probability "
                f"1 − 2·0.5^{n} = {minmax_coverage(n):.0%}, not {level:.0%}: read these "
                "intervals as the range of the runs.")
    return " ".join(out)


def _interval(point: float, lo, hi, fmt: str = ".1f") -> str:
    """``point [lo, hi]``, or the point alone where there is no interval (one run)."""
    if lo is None or hi is None or not (np.isfinite(lo) and np.isfinite(hi)):
        return f"{point:{fmt}}"
    return f"{point:{fmt}} [{lo:{fmt}}, {hi:{fmt}}]"


def _json_ci(lo, hi) -> list | None:
    if lo is None or hi is None or not (np.isfinite(lo) and np.isfinite(hi)):
        return None
    return [float(lo), float(hi)]


# ------------------------------------------------------------------ permutation test
PERMUTATION_EXACT_MAX = 10_000  # relabellings enumerated exactly up to this many
PERMUTATION_REPS = 10_000       # random relabellings beyond it
PERMUTATION_SEED = 0


def permutation_test(x: Sequence[float], y: Sequence[float], *,
                     reps: int = PERMUTATION_REPS, seed: int = PERMUTATION_SEED,
                     max_exact: int = PERMUTATION_EXACT_MAX) -> dict:
    """Two-sided permutation test of the difference of means of two groups of runs, over the
    relabellings of the seed labels (which runs are called x): every one of the C(n, n_x)
    relabellings where there are at most ``max_exact`` (exact p: the share of relabellings whose
    |difference| is at least the observed one, the observed labelling included), else ``reps``
    uniformly random ones from ``numpy.random.default_rng(seed)`` (p = (1 + hits) / (1 +
    reps)). Returns ``{"diff" (mean x − mean y), "p", "exact", "relabellings" (enumerated or
    drawn), "min_p"}``; ``min_p`` is the smallest p the design allows: 2 / C(n, n_x) with equal
    group sizes (a labelling and its swap have the same |difference|), else 1 / C(n, n_x), or
    1 / (1 + reps) when drawn."""
    import itertools
    import math

    x, y = np.asarray(x, float), np.asarray(y, float)
    nx, n = len(x), len(x) + len(y)
    if nx == 0 or len(y) == 0:
        raise ValueError("a permutation test needs at least one run on each side")
    pooled = np.concatenate([x, y])
    total = pooled.sum()
    observed = float(x.mean() - y.mean())
    tol = 1e-9 * max(1.0, abs(observed), float(np.abs(pooled).max()))
    count = math.comb(n, nx)

    def diffs(sums_x):
        return sums_x / nx - (total - sums_x) / (n - nx)

    if count <= max_exact:
        idx = np.array(list(itertools.combinations(range(n), nx)))
        d = diffs(pooled[idx].sum(axis=1))
        p = float(np.mean(np.abs(d) >= abs(observed) - tol))
        min_p = (2 if nx == n - nx else 1) / count
        return {"diff": observed, "p": p, "exact": True, "relabellings": count, "min_p": min_p}
    rng = np.random.default_rng(seed)
    perms = np.argsort(rng.random((reps, n)), axis=1)[:, :nx]
    d = diffs(pooled[perms].sum(axis=1))
    hits = int(np.sum(np.abs(d) >= abs(observed) - tol))
    return {"diff": observed, "p": (1 + hits) / (1 + reps), "exact": False,
            "relabellings": reps, "min_p": 1 / (1 + reps)}


def permutation_notes(tests: Iterable[tuple[int, int, dict]]) -> str:
    """One sentence per design (n_x vs n_y runs) of the permutation tests shown: how many
    relabellings there are and the smallest two-sided p they allow."""
    import math

    seen, out = set(), []
    for nx, ny, t in tests:
        key = (nx, ny, t["exact"], t["relabellings"])
        if key in seen:
            continue
        seen.add(key)
        if t["exact"]:
            out.append(f"With {nx} vs {ny} runs there are C({nx + ny}, {nx}) = "
                       f"{math.comb(nx + ny, nx)} relabellings of the seed labels, all "
                       f"enumerated: the smallest possible two-sided p is {t['min_p']:.2f}.")
        else:
            out.append(f"With {nx} vs {ny} runs, {t['relabellings']} random relabellings (seed "
                       f"{PERMUTATION_SEED}): the smallest possible p is {t['min_p']:.2g}.")
    return " ".join(out)


# ------------------------------------------------------------------ rliable, run as the unit
def run_scores(agg: dict) -> dict[str, np.ndarray]:
    """rliable's score matrices of one condition: per group, runs × 1, each run's level-mean
    (mean over the condition's levels of its reported return), in return units."""
    _common_levels(agg, "score matrix")
    return {gid: a["per_seed"].mean(axis=1)[:, None] for gid, a in agg.items()}


def normalised_scores(matrices: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per group, runs × conditions, min-max normalised per condition (column) over every run of
    every group (0 = the worst run on that condition, 1 = the best); a condition where every
    run scored the same is 0.5."""
    pooled = np.concatenate(list(matrices.values()), axis=0)
    lo, hi = pooled.min(axis=0), pooled.max(axis=0)
    span = hi - lo
    return {g: np.where(span > 0, (x - lo) / np.where(span > 0, span, 1.0), 0.5)
            for g, x in matrices.items()}


def _iqm(scores):
    from rliable import metrics

    return np.array([metrics.aggregate_iqm(scores)])


def _poi(x, y):
    from rliable import metrics

    return np.array([metrics.probability_of_improvement(x, y)])


def _pairs(agg: dict) -> list[tuple[str, str]]:
    """(featured group, group of another method) pairs: SMERL against every other method."""
    return [(x, y) for x in agg if agg[x].get("featured")
            for y in agg if not agg[y].get("featured")]


def rliable_statistics(agg: dict, *, reps: int = 2000, seed: int = 0) -> dict:
    """One condition's aggregate statistics by rliable (Agarwal et al. 2021), the run (seed) as
    the unit: each group's score matrix is runs × 1, each run's level-mean (``run_scores``, in
    return units). Per group the IQM (``metrics.aggregate_iqm``) and, for every SMERL group
    against every group of another method, the probability of improvement
    (``metrics.probability_of_improvement``: the share of (X run, Y run) pairs where X's
    level-mean is the higher, ties ½), each with a percentile bootstrap 95% CI
    (``library.get_interval_estimates``, ``reps`` resamples; with one task its stratified
    bootstrap resamples whole runs, each group's on its own) where every group involved holds at
    least two runs (else the interval is (nan, nan)); and for every such pair the exact
    permutation test of the difference of mean level-means (``permutation_test``). rliable draws
    its resamples from numpy's global generator: it is seeded with ``seed`` before each
    estimate and restored after, so every number is reproducible and independent of the others.
    Returns ``{"iqm": {gid: (point, lo, hi)}, "poi": {(smerl gid, other gid): (point, lo, hi)},
    "permutation": {(smerl gid, other gid): permutation_test's dict}, "scores": {gid: [S, 1]},
    "reps": reps}``."""
    from absl import logging as absl_logging
    from rliable import library as rly

    scores = run_scores(agg)

    def estimate(data, func):
        arrays = data if isinstance(data, list) else [data]
        if min(len(x) for x in arrays) < 2:  # one run: the value, no interval
            return float(func(*arrays)[0]), float("nan"), float("nan")
        state, verbosity = np.random.get_state(), absl_logging.get_verbosity()
        np.random.seed(seed)
        absl_logging.set_verbosity(absl_logging.WARNING)  # rliable logs a line per estimate
        try:
            point, interval = rly.get_interval_estimates({"x": data}, func, reps=reps)
        finally:
            np.random.set_state(state)
            absl_logging.set_verbosity(verbosity)
        return float(point["x"][0]), float(interval["x"][0, 0]), float(interval["x"][1, 0])

    iqm = {gid: estimate(x, _iqm) for gid, x in scores.items()}
    poi, perm = {}, {}
    for x, y in _pairs(agg):
        poi[(x, y)] = estimate([scores[x], scores[y]], _poi)
        perm[(x, y)] = permutation_test(scores[x][:, 0], scores[y][:, 0])
    return {"iqm": iqm, "poi": poi, "permutation": perm, "scores": scores, "reps": reps}


def _run_bootstrap(arrays: list[np.ndarray], func, *, reps: int, seed: int,
                   level: float = 0.95) -> tuple[float, float, float]:
    """(point, lo, hi) of ``func(*arrays)`` with a percentile bootstrap CI resampling whole rows
    (runs, every column of a run together), each array's on its own: arch's IIDBootstrap (one
    array) or IndependentSamplesBootstrap, the classes rliable's bootstraps derive from. With an
    array of one row the interval is (nan, nan)."""
    from arch.bootstrap import IIDBootstrap, IndependentSamplesBootstrap

    point = float(func(*arrays)[0])
    if min(len(a) for a in arrays) < 2:
        return point, float("nan"), float("nan")
    cls = IIDBootstrap if len(arrays) == 1 else IndependentSamplesBootstrap
    ci = cls(*arrays, seed=seed).conf_int(func, reps=reps, method="percentile", size=level)
    return point, float(ci[0, 0]), float(ci[1, 0])


def condition_statistics(runs: Iterable[dict], task: str, conditions: Sequence[str], *,
                         reps: int = 2000, seed: int = 0) -> dict | None:
    """The task's aggregate over its conditions, the run as the unit: per group evaluated on
    every condition, a score matrix of runs (the seeds evaluated on every condition) ×
    conditions, each a run's level-mean on the condition, min-max normalised per condition over
    every run of every group (``normalised_scores``). rliable's IQM and probability of
    improvement of every SMERL group over every group of another method, with percentile
    bootstrap 95% CIs that resample whole runs (``_run_bootstrap``: rliable's own stratified
    bootstrap would resample the runs independently per condition, splitting a run's
    conditions), and the permutation test of each pair on the runs' mean normalised score over
    the conditions. None with fewer than two conditions or two groups. Returns ``{"conditions",
    "groups" {gid: agg entry of the first condition}, "seeds" {gid: [S]}, "raw" {gid: [S, C]},
    "scores" {gid: [S, C]}, "iqm", "poi", "permutation", "reps"}``."""
    runs = list(runs)
    conditions = list(conditions)
    if len(conditions) < 2:
        return None
    aggs = {c: aggregate(runs, task, c) for c in conditions}
    gids = [g for g in aggs[conditions[0]] if all(g in aggs[c] for c in conditions)]
    seeds, raw = {}, {}
    for g in gids:
        common = set.intersection(*(set(aggs[c][g]["seeds"]) for c in conditions))
        ss = sorted(common)
        if not ss:
            continue
        seeds[g] = ss
        raw[g] = np.array([[aggs[c][g]["per_seed"][aggs[c][g]["seeds"].index(s)].mean()
                            for c in conditions] for s in ss])
    if len(raw) < 2:
        return None
    groups = {g: aggs[conditions[0]][g] for g in raw}
    scores = normalised_scores(raw)
    iqm = {g: _run_bootstrap([x], _iqm, reps=reps, seed=seed) for g, x in scores.items()}
    poi, perm = {}, {}
    for x, y in _pairs(groups):
        poi[(x, y)] = _run_bootstrap([scores[x], scores[y]], _poi, reps=reps, seed=seed)
        perm[(x, y)] = permutation_test(scores[x].mean(axis=1), scores[y].mean(axis=1))
    return {"conditions": conditions, "groups": groups, "seeds": seeds, "raw": raw,
            "scores": scores, "iqm": iqm, "poi": poi, "permutation": perm, "reps": reps}


# ------------------------------------------------------------------ tables and JSON
def _iqm_trim_note(ns: Iterable[int]) -> str:
    """What rliable's IQM (scipy's 25% trimmed mean) trims at these matrix sizes."""
    small = sorted({n for n in ns if int(0.25 * n) == 0})
    if not small:
        return ""
    return (f" With n = {' or '.join(map(str, small))} runs the 25% trimmed mean trims "
            "nothing: the IQM is their mean.")


def _poi_rows(agg_like: dict, stats: dict, diff_fmt: str = ".1f") -> list[str]:
    lines = ["", "| X | Y | P(X > Y) [95% CI] | mean X − mean Y | permutation p (two-sided) |",
             "|---|---|---|---|---|"]
    for (x, y), (p, lo, hi) in stats["poi"].items():
        t = stats["permutation"][(x, y)]
        kind = (f"exact, {t['relabellings']} relabellings" if t["exact"]
                else f"{t['relabellings']} random relabellings")
        lines.append(f"| {shown_label(agg_like[x])} | {shown_label(agg_like[y])} | "
                     f"{_interval(p, lo, hi, '.3f')} | {t['diff']:{diff_fmt}} | "
                     f"{t['p']:.3f} ({kind}) |")
    return lines


def aggregate_tables(agg: dict, task: str, perturbation: str, stats: dict | None) -> str:
    """Markdown: level-means with CIs and mean ranks, the per-level rank table, each run's
    level-mean with its gate health, rliable's IQM and probability of improvement with the
    permutation p (``stats`` from ``rliable_statistics``; None leaves them out)."""
    gids = list(agg)
    lm, rt = level_means(agg), rank_table(agg)
    title = f"{task} + {condition_label(perturbation)}"
    ns = [len(agg[g]["seeds"]) for g in gids]
    notes = interval_notes(ns, short=True)
    lines = [f"### {title}: level-mean and ranks", "",
             "level-mean: a run's score on the condition, the mean over the levels of its "
             "reported return; mean over runs [percentile bootstrap 95% CI resampling whole "
             "runs]. rank: per level, groups ranked by their mean over runs (1 = best; ties "
             "share their mean rank)." + (f" {notes}" if notes else ""), "",
             "| method | runs | level-mean [95% CI] | mean rank |", "|---|---|---|---|"]
    for k, g in enumerate(gids):
        m = lm[g]
        lines.append(f"| {shown_label(agg[g])} | {len(agg[g]['seeds'])} | "
                     f"{_interval(m['mean'], m['ci_lo'], m['ci_hi'])} | "
                     f"{rt['mean_rank'][k]:.2f} |")
    lines += ["", "| level | " + " | ".join(shown_label(agg[g]) for g in gids) + " |",
              "|---|" + "---|" * len(gids)]
    for j, lv in enumerate(rt["levels"]):
        lines.append(f"| {lv:g} | " + " | ".join(f"{x:g}" for x in rt["ranks"][j]) + " |")
    lines.append("| mean rank | " + " | ".join(f"{x:.2f}" for x in rt["mean_rank"]) + " |")
    lines += ["", f"### {title}: per run", "",
              "each run's level-mean; for runs with SMERL's gate, the share of its training "
              "episodes whose own task return is at or above the threshold (over the last 20% "
              "of env steps / the whole run). A run whose gate never opened stays in every mean.",
              "", "| method | seed | run | level-mean | ≥ threshold (last 20% / whole run) | "
              "note |", "|---|---|---|---|---|---|"]
    for g in gids:
        a = agg[g]
        for k, seed in enumerate(a["seeds"]):
            health = a["gate"][k]
            last, whole = _gate_cells(health)
            note = GATE_NEVER_OPENED if seed in a["never_opened"] else ""
            lines.append(f"| {a['label']} | {seed} | {a['run_labels'][k]} | "
                         f"{lm[g]['per_seed'][k]:.1f} | "
                         f"{f'{last} / {whole}' if health is not None else '—'} | {note} |")
    if stats is not None:
        tests = [(len(agg[x]["seeds"]), len(agg[y]["seeds"]), t)
                 for (x, y), t in stats["permutation"].items()]
        lines += ["", f"### {title}: aggregate statistics (rliable), the run as the unit", "",
                  "scores: per method a matrix of runs × 1, each run's level-mean in return "
                  "units (no normalisation). IQM: rliable's aggregate_iqm." + _iqm_trim_note(ns)
                  + " P(X > Y): rliable's probability_of_improvement, the share of (X run, Y run) "
                  "pairs where X's level-mean is the higher (ties ½). 95% CIs: rliable's "
                  f"percentile bootstrap ({stats['reps']} resamples of whole runs, each method's "
                  "on its own). permutation p: two-sided test of mean X − mean Y over "
                  "relabellings of the seed labels. " + permutation_notes(tests)
                  + (f" {notes}" if notes else ""), "",
                  "| method | runs | IQM [95% CI] |", "|---|---|---|"]
        for g in gids:
            p, lo, hi = stats["iqm"][g]
            lines.append(f"| {shown_label(agg[g])} | {len(agg[g]['seeds'])} | "
                         f"{_interval(p, lo, hi)} |")
        if stats["poi"]:
            lines += _poi_rows(agg, stats)
    return "\n".join(lines) + "\n"


def condition_tables(cross: dict, task: str) -> str:
    """Markdown of ``condition_statistics``: IQM per group and P(SMERL > X) with the
    permutation p, over the task's conditions."""
    groups, conds = cross["groups"], cross["conditions"]
    ns = [len(s) for s in cross["seeds"].values()]
    notes = interval_notes(ns, short=True)
    tests = [(len(cross["seeds"][x]), len(cross["seeds"][y]), t)
             for (x, y), t in cross["permutation"].items()]
    lines = [f"### {task}: over the conditions ({', '.join(map(condition_label, conds))}), the "
             "run as the unit", "",
             f"scores: per method a matrix of runs × {len(conds)} conditions, each a run's "
             "level-mean on the condition, min-max normalised per condition over every run of "
             "every method here (0 = the lowest run on that condition, 1 = the highest; 0.5 "
             "where all are equal); only methods evaluated on every condition, and their runs "
             "evaluated on every condition. IQM (rliable's aggregate_iqm over runs × "
             "conditions) and P(X > Y) (rliable's probability_of_improvement: per condition the "
             "share of (X run, Y run) pairs where X is higher, ties ½, averaged over the "
             "conditions) with percentile bootstrap 95% CIs resampling whole runs (all "
             f"conditions of a run together; {cross['reps']} resamples, arch's bootstrap that "
             "rliable's derives from: rliable's stratified bootstrap would resample runs "
             "independently per condition). permutation p: two-sided test on each run's mean "
             "normalised score over the conditions. " + permutation_notes(tests)
             + (f" {notes}" if notes else ""), "",
             "| method | runs × conditions | IQM [95% CI] |", "|---|---|---|"]
    for g, a in groups.items():
        p, lo, hi = cross["iqm"][g]
        lines.append(f"| {shown_label(a)} | {len(cross['seeds'][g])} × {len(conds)} | "
                     f"{_interval(p, lo, hi, '.3f')} |")
    if cross["poi"]:
        lines += _poi_rows(groups, cross, ".3f")
    return "\n".join(lines) + "\n"


def _permutation_json(t: dict) -> dict:
    return {"diff": t["diff"], "p": t["p"], "exact": t["exact"],
            "relabellings": t["relabellings"], "min_p": t["min_p"]}


def aggregate_json(agg: dict, stats: dict | None) -> dict:
    """The numbers of ``aggregate_tables`` as JSON (what ``aggregate_<task>_<cond>.json`` holds);
    an interval that needs more runs than a group has is null."""
    lm, rt = level_means(agg), rank_table(agg)
    groups = []
    for k, g in enumerate(agg):
        a = agg[g]
        entry = {"id": g, "label": a["label"], "method": a["method"], "identity": a["identity"],
                 "seeds": a["seeds"], "workdirs": a["workdirs"],
                 "reported_return": a["per_seed"].tolist(), "mean": a["mean"].tolist(),
                 "level_mean": {"per_seed": lm[g]["per_seed"].tolist(), "mean": lm[g]["mean"],
                                "ci95": _json_ci(lm[g]["ci_lo"], lm[g]["ci_hi"])},
                 "gate": [None if h is None else dict(h) for h in a["gate"]],
                 "gate_never_opened": a["never_opened"],
                 "ranks": rt["ranks"][:, k].tolist(), "mean_rank": float(rt["mean_rank"][k])}
        if stats is not None:
            p, lo, hi = stats["iqm"][g]
            entry["scores"] = stats["scores"][g].tolist()
            entry["iqm"] = {"point": p, "ci95": _json_ci(lo, hi)}
        groups.append(entry)
    out = {"levels": rt["levels"], "groups": groups}
    if stats is not None:
        out["rliable"] = {
            "reps": stats["reps"], "unit": "run (seed)",
            "scores": "runs × 1: each run's level-mean, return units, no normalisation",
            "probability_of_improvement": [
                {"x": x, "y": y, "point": p, "ci95": _json_ci(lo, hi),
                 "permutation": _permutation_json(stats["permutation"][(x, y)])}
                for (x, y), (p, lo, hi) in stats["poi"].items()]}
    return out


def condition_json(cross: dict) -> dict:
    """The numbers of ``condition_tables`` as JSON (``aggregate_<task>.json``)."""
    return {
        "conditions": cross["conditions"], "reps": cross["reps"], "unit": "run (seed)",
        "scores": "runs × conditions: each run's level-mean per condition, min-max normalised "
                  "per condition over every run of every group; CIs resample whole runs",
        "groups": [{"id": g, "label": a["label"], "method": a["method"],
                    "seeds": cross["seeds"][g], "gate_never_opened": a["never_opened"],
                    "level_means": cross["raw"][g].tolist(),
                    "scores": cross["scores"][g].tolist(),
                    "iqm": {"point": cross["iqm"][g][0],
                            "ci95": _json_ci(*cross["iqm"][g][1:])}}
                   for g, a in cross["groups"].items()],
        "probability_of_improvement": [
            {"x": x, "y": y, "point": p, "ci95": _json_ci(lo, hi),
             "permutation": _permutation_json(cross["permutation"][(x, y)])}
            for (x, y), (p, lo, hi) in cross["poi"].items()]}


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
        shown_label(agg[m], n=True) for m in methods) + " |"
    notes = interval_notes(len(agg[m]["seeds"]) for m in methods)
    lines = [f"### {task} + {condition_label(perturbation)}: reported return of the selected "
             "latent",
             "", "mean over runs [percentile bootstrap 95% CI over runs, per level]"
             + ("; passing cost: the exact return a policy loses in the training task to pass "
                "the level untouched" + (f", in units of ε = {eps[0]:.3f}" if eps else "")
                if extra else "") + (f". {notes}" if notes else ""), "", head,
             "|---|" + ("---|" if extra else "") + "---|" * len(methods)]
    for j, lv in enumerate(levels):
        cells = [_interval(agg[m]["mean"][j], *((agg[m]["ci_lo"][j], agg[m]["ci_hi"][j])
                                                 if len(agg[m]["seeds"]) >= 2 else (None, None)))
                 for m in methods]
        cost = ""
        if extra:
            cost = f" {costs[j] / eps[0]:.2f} |" if eps else f" {costs[j]:.3f} |"
        lines.append(f"| {lv:g} |{cost} " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _curves(ax, agg: dict, x=None) -> None:
    """Each group's mean over runs against the levels (or ``x``), bold, with a ±0.5·std band,
    and beside it each run's own curve, thin (dotted for a run whose gate never opened)."""
    never = False
    for m in agg:
        a = agg[m]
        xs = np.asarray(a["levels"] if x is None else x)
        style = _style(agg, m)
        style.setdefault("linewidth", 2.2)
        (line,) = ax.plot(xs, a["mean"], label=shown_label(a, n=True), zorder=3, **style)
        ax.fill_between(xs, a["mean"] - 0.5 * a["std"], a["mean"] + 0.5 * a["std"], alpha=0.15,
                        color=line.get_color(), zorder=1)
        for seed, row in zip(a["seeds"], a["per_seed"], strict=True):
            shut = seed in a.get("never_opened", [])
            never |= shut
            ax.plot(xs, row, color=line.get_color(), linewidth=0.7, alpha=0.5, zorder=2,
                    linestyle=":" if shut else "-")
    ax.plot([], [], color="0.4", linewidth=0.7, label="thin: each run (seed); bold: mean")
    if never:
        ax.plot([], [], color="0.4", linewidth=0.7, linestyle=":",
                label=f"dotted: {GATE_NEVER_OPENED}")


def _savefig(fig, path: str) -> None:
    """``fig`` as a PNG at ``path``, written atomically (``files.atomic_path``: an OSError, a
    full disk say, names ``path``)."""
    with files.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")


def _save_curves(fig, ax, title: str, path: str, legend_size: int) -> str:
    """The return axis, title and legend of a curves figure; writes and closes it."""
    import matplotlib.pyplot as plt

    ax.set_ylabel("episode return (selected latent)")
    ax.set_title(title)
    ax.legend(fontsize=legend_size, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)
    return path


def passing_cost_plot(agg: dict, task: str, perturbation: str, costs, eps, path: str) -> str:
    """Figure 8 with the exact x axis: every method's reported return against the cost of
    passing each level (in ε where SMERL's ε is known), the ε-ball's edge (cost = ε) marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    unit = eps[0] if eps else 1.0
    fig, ax = plt.subplots(figsize=(10, 4.5))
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

    fig, ax = plt.subplots(figsize=(10, 4.5))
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
    _savefig(fig, path)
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
                    note = "; ".join([f"n={len(a['seeds'])}"]
                                     + ([_gate_note(a)] if _gate_note(a) else []))
                    (line,) = ax.plot(x, a["mean"], marker="o", label=(
                        f"{name}={format_value(a['identity'][key])} ({note})"))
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
            _savefig(fig, path)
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
    _savefig(fig, path)
    plt.close(fig)
    return path


def make_report(runs: list[dict], out: str, *, reps: int = 2000) -> dict[str, list[str]]:
    """Writes every table and figure the runs support; returns {"png": [...], "md": [...],
    "json": [...]}. ``reps``: the bootstrap resamples of each rliable estimate."""
    os.makedirs(out, exist_ok=True)
    written: dict[str, list[str]] = {"png": [], "md": [], "json": []}
    md = ["# SMERL report", "",
          "The unit of every statistic is the run (seed): a run's score on a condition is its "
          "level-mean (the mean over the condition's levels of its reported return); every "
          "interval resamples whole runs; SMERL is compared with each other method by the "
          "probability of improvement and an exact permutation test over the seed labels.", ""]
    for task in sorted({r["task"] for r in runs}):
        perts = sorted({p for r in runs if r["task"] == task for p in r["evals"]})
        for pert in perts:
            _report_condition(runs, task, pert, out, md, written, reps)
        cross = condition_statistics(runs, task, perts, reps=reps)
        if cross is not None:
            md.append(condition_tables(cross, task))
            p = os.path.join(out, f"aggregate_{task}.json")
            with files.atomic_open(p) as f:
                json.dump(condition_json(cross), f, indent=1)
            written["json"].append(p)
    if any(r.get("final") or r.get("training") for r in runs):
        md.append(run_summary_table(runs))
        lengths = episode_length_table(runs)
        if lengths:
            md.append(lengths)
    for r in runs:
        p = paths_plot(r, os.path.join(out, f"paths_{r['task']}_{r['label']}.png"))
        if p:
            written["png"].append(p)
    summary = os.path.join(out, "report.md")  # last: a report.md is a whole report's
    with files.atomic_open(summary) as f:
        f.write("\n".join(md))
    written["md"].insert(0, summary)
    return written


def _report_condition(runs, task, pert, out, md, written, reps) -> None:
    """One condition's tables (into ``md``), JSON and figures (into ``written``)."""
    agg = aggregate(runs, task, pert)
    _common_levels(agg, f"{task} + {condition_label(pert)}")
    costs = passing_costs(runs, task, pert)
    eps = epsilon(runs, task) if costs is not None else None
    md.append(robustness_table(agg, task, pert, costs, eps))
    stats = rliable_statistics(agg, reps=reps)
    md.append(aggregate_tables(agg, task, pert, stats))
    p = os.path.join(out, f"aggregate_{task}_{pert}.json")
    with files.atomic_open(p) as f:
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
            with files.atomic_open(p) as f:
                f.write(table)
            written["md"].append(p)
    # Tables 4-5 in the summary: each SMERL group's lowest seed (seed 0 where it ran)
    for a in agg.values():
        if a.get("featured"):
            first = a["workdirs"][int(np.argmin(a["seeds"]))]
            md.append(latent_table(next(r for r in runs if r["workdir"] == first), pert))
