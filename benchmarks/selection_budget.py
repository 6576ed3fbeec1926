"""Selection quality against budget: budgeted few-shot selection on committed runs.

    python -m benchmarks.selection_budget --runs_root results/nav2d_paper \\
        --out results/selection_budget --figure docs/img/selection_budget.png --workers 2

Resumable: each finished (run, condition) pair is kept in ``OUT/jobs/`` (with the commit and
the grid that made it) until every pair is done and ``selection_budget.json`` is written; the
same command run again rolls out only the pairs left.

For every run (``RUNS``), evaluation condition and level, every strategy of
``smerl_dmc.evaluation.select_with_budget`` chooses a latent at every budget of ``BUDGETS``
(selection episodes in all), and the chosen latent is scored. The grid (strategies, budgets,
UCB's constant, oracle size, modes) is fixed here, before any result:

- ``deterministic`` mode: the protocol's episodes (deterministic actions, the seeds of
  ``evaluation.episode_seed``). The first K × n_select selection episodes and each latent's first
  n_report report episodes are rolled out exactly as ``evaluate_level`` does (same calls, same
  batches), so exhaustive at B = 25 is the committed ``eval/<condition>.json`` (checked: its
  selected latents and reported returns); further episodes of a latent run in batches of 8.
- ``stochastic`` mode: the same with the policy's sampling noise in every episode (selection
  and report), its noise generator seeded per batch of 8 episodes of one latent from
  ``episode_seed(seed, level, phase, latent, NOISE_OFFSET + first episode)``. Not the paper's
  protocol: nav2d's start is deterministic, so its deterministic episodes hardly differ between
  seeds, and this mode is the one where a trial is noisy.

Each latent's episodes form one pool per level and mode that every strategy and budget reads,
so the e-th episode of latent z is the same episode whichever strategy asks for it. Scores of
a choice z at a level: the *reported return* (the mean of z's first n_report = 5 report-phase
episodes, what ``launchers.evaluate`` reports) and the *regret* ``max_z' v(z') − v(z)``, with
``v`` the mean of ``ORACLE_EPISODES`` = 20 report-phase episodes of each latent (an oracle over
per-latent means of fresh episodes; the first 5 are the reported ones).
"""

from __future__ import annotations

import argparse
import concurrent.futures as futures
import json
import math
import multiprocessing
import os
import sys
import time

import numpy as np

RUNS = ("smerl-s0", "smerl-s1", "smerl-s2", "sac_diayn-s0", "sac_diayn-s1", "sac_diayn-s2")
CONDITIONS = ("barrier_plus", "barrier_minus", "wall", "wall_offset", "wall_u")
STRATEGIES = ("exhaustive", "halving", "ucb")
BUDGETS = (5, 10, 15, 25)
UCB_C = math.sqrt(2.0)
MODES = ("deterministic", "stochastic")
N_SELECT = 5          # the default protocol's selection episodes per latent (B = 25 = K × 5)
N_REPORT = 5          # reported episodes of the selected latent
ORACLE_EPISODES = 20  # report-phase episodes per latent behind the regret's oracle
CHUNK = 8             # episodes of one latent per batch beyond the default protocol's
NOISE_OFFSET = 1_000_000
TOL = 1e-3            # returns closer than this count as equal (optimal, win, loss)
BOOT_REPS = 10_000    # resamples of the paired bootstrap of regret differences
BOOT_SEED = 0
METHOD_NAMES = {"smerl": "SMERL", "sac_diayn": "SAC+DIAYN"}


class Pool:
    """Selection and report episodes of every latent at one level in one mode, rolled out on
    demand and kept, so that every strategy and budget reads the same episodes."""

    def __init__(self, cache, policy, level, level_index, seed, latents, deterministic):
        from smerl_dmc import evaluation as ev

        self.ev, self.cache, self.policy = ev, cache, policy
        self.level, self.level_index, self.seed = level, level_index, seed
        self.deterministic = deterministic
        self.episodes = {ev.SELECT_PHASE: {z: [] for z in latents},
                         ev.REPORT_PHASE: {z: [] for z in latents}}
        self.env_steps = 0
        if deterministic:  # the default protocol's calls, batch for batch
            pairs = [(z, e) for z in latents for e in range(N_SELECT)]
            self._roll(ev.SELECT_PHASE, pairs)
            for z in latents:
                self._roll(ev.REPORT_PHASE, [(z, e) for e in range(N_REPORT)])

    def _roll(self, phase, pairs):
        ev = self.ev
        if not self.deterministic:
            z0, e0 = pairs[0]
            self.policy._eval_gen.manual_seed(ev.episode_seed(
                self.seed, self.level_index, phase, z0, NOISE_OFFSET + e0))
        seeds = [ev.episode_seed(self.seed, self.level_index, phase, z, e) for z, e in pairs]
        returns, lengths = ev.run_episodes(self.cache, self.level, self.policy,
                                           [z for z, _ in pairs], seeds, CHUNK,
                                           deterministic=self.deterministic)
        self.env_steps += int(lengths.sum())
        for (z, e), r in zip(pairs, returns, strict=True):
            assert len(self.episodes[phase][z]) == e
            self.episodes[phase][z].append(float(r))

    def get(self, phase, z, e):
        have = self.episodes[phase][z]
        while len(have) <= e:
            self._roll(phase, [(z, len(have) + i) for i in range(CHUNK)])
        return have[e]

    def select_run(self, pairs):
        return [self.get(self.ev.SELECT_PHASE, z, e) for z, e in pairs]

    def report(self, z, n):
        return [self.get(self.ev.REPORT_PHASE, z, e) for e in range(n)]


def evaluate_job(runs_root: str, run: str, condition: str) -> dict:
    """Every mode, strategy and budget at every level of one (run, condition)."""
    import torch

    import tasks
    from launchers import configs, runs
    from smerl_dmc import evaluation as ev

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    workdir = os.path.join(runs_root, run)
    handle = runs.Run.open(workdir)
    config = handle.config
    perturbation, options = configs.eval_conditions(config.task)[condition]
    levels = [float(x) for x in tasks.levels(config.task, perturbation,
                                             config.env.get("robot", "dm"))]
    policy = handle.policy()
    latents = list(range(policy.num_latents))
    seed = int(config.eval.seed)
    cache = ev.EnvCache(handle.env_factory(perturbation, **options))
    with open(os.path.join(workdir, "eval", f"{condition}.json")) as f:
        committed = json.load(f)
    per_level, steps = [], 0
    for i, level in enumerate(levels):
        entry = {"level": level}
        for mode in MODES:
            pool = Pool(cache, policy, level, i, seed, latents, mode == "deterministic")
            oracle = [float(np.mean(pool.report(z, ORACLE_EPISODES))) for z in latents]
            reported = [float(np.mean(pool.report(z, N_REPORT))) for z in latents]
            choices = {}
            for strategy in STRATEGIES:
                for budget in BUDGETS:
                    out = ev.select_with_budget(strategy, budget, latents, pool.select_run,
                                                ucb_c=UCB_C)
                    choices[f"{strategy}-{budget}"] = {
                        "selected": out["selected_latent"], "episodes": out["episodes"],
                        "spent": out["spent"]}
            entry[mode] = {"oracle_means": oracle, "reported_means": reported,
                           "choices": choices}
            steps += pool.env_steps
        det = entry["deterministic"]
        z = det["choices"][f"exhaustive-{N_SELECT * len(latents)}"]["selected"]
        entry["matches_committed"] = (z == committed["selected_latent"][i]
                                      and det["reported_means"][z]
                                      == committed["reported_return"][i])
        per_level.append(entry)
    seconds = time.perf_counter() - t0
    return {"run": run, "method": config.method, "seed": int(config.seed),
            "condition": condition, "levels": per_level, "env_steps": steps,
            "seconds": seconds}


def run_values(jobs: list[dict], values: list[float]) -> list[dict]:
    """The run as the unit: ``values`` holds one number per level of ``jobs`` (in their order);
    per run (``job["run"]``, in order of first appearance), its level-mean on each condition
    and its value: its mean over its levels of every condition (its conditions' level-means
    weighted by their level counts, the same for every run on one grid, so the mean over runs
    is the mean over levels)."""
    out, k = {}, 0
    for j in jobs:
        n = len(j["levels"])
        entry = out.setdefault(j["run"], {"run": j["run"], "level_means": {}, "_sum": 0.0,
                                          "_n": 0})
        chunk = values[k:k + n]
        k += n
        entry["level_means"][j["condition"]] = float(np.mean(chunk))
        entry["_sum"] += float(np.sum(chunk))
        entry["_n"] += n
    if k != len(values):
        raise ValueError(f"{len(values)} values for {k} levels")
    return [{"run": e["run"], "value": e["_sum"] / e["_n"], "level_means": e["level_means"]}
            for e in out.values()]


def summarise(jobs: list[dict]) -> dict:
    """Per mode, method, strategy and budget: reported return, regret, share of levels with no
    regret, and against exhaustive at the same budget: mean reported difference, levels won and
    lost (oracle value better / worse by more than TOL), and the mean regret difference to a
    baseline (exhaustive at the same budget; for exhaustive itself the protocol's B = 25) with
    a paired percentile bootstrap 95% CI resampling whole runs: each run's difference is its
    mean over its levels (``run_values``: the same run's regret under both strategies), and
    ``report.bootstrap_ci`` resamples those run values (with three runs the CI is their [min,
    max])."""
    from smerl_dmc import report

    out = {}
    for mode in MODES:
        for method in METHOD_NAMES:
            method_jobs = [j for j in jobs if j["method"] == method]
            items = [lv[mode] for j in method_jobs for lv in j["levels"]]
            if not items:
                continue
            for strategy in STRATEGIES:
                for budget in BUDGETS:
                    key = f"{strategy}-{budget}"
                    base = (f"exhaustive-{max(BUDGETS)}" if strategy == "exhaustive"
                            else f"exhaustive-{budget}")
                    rep, reg, opt, diff, won, lost, spent = [], [], [], [], 0, 0, []
                    reg_diff = []
                    for it in items:
                        z = it["choices"][key]["selected"]
                        zx = it["choices"][f"exhaustive-{budget}"]["selected"]
                        v = it["oracle_means"]
                        reg_diff.append(v[it["choices"][base]["selected"]] - v[z])
                        rep.append(it["reported_means"][z])
                        reg.append(max(v) - v[z])
                        opt.append(reg[-1] <= TOL)
                        diff.append(it["reported_means"][z] - it["reported_means"][zx])
                        won += v[z] > v[zx] + TOL
                        lost += v[z] < v[zx] - TOL
                        spent.append(it["choices"][key]["spent"])
                    per_run = run_values(method_jobs, reg_diff)
                    by_run = [r["value"] for r in per_run]
                    ci = (report.bootstrap_ci(by_run, n_boot=BOOT_REPS, seed=BOOT_SEED)
                          if len(by_run) >= 2 else None)
                    out[f"{mode}/{method}/{key}"] = {
                        "mode": mode, "method": method, "strategy": strategy,
                        "budget": budget, "levels": len(items),
                        "reported_return": float(np.mean(rep)),
                        "regret": float(np.mean(reg)), "regret_max": float(np.max(reg)),
                        "regret_per_run": [{"run": r["run"], "regret": r["value"]}
                                           for r in run_values(method_jobs, reg)],
                        "optimal_fraction": float(np.mean(opt)),
                        "reported_minus_exhaustive": float(np.mean(diff)),
                        "won_vs_exhaustive": int(won), "lost_vs_exhaustive": int(lost),
                        "mean_spent": float(np.mean(spent)),
                        "regret_minus_baseline": {
                            "baseline": base, "unit": "run", "runs": len(by_run),
                            "mean": float(np.mean(by_run)),
                            "ci95": None if ci is None else list(ci),
                            "per_run": per_run},
                    }
    return out


def table(summary: dict) -> str:
    lines = []
    for mode in MODES:
        lines += [f"### {mode} episodes", "",
                  "Mean regret over levels (`max v − v(selected)`, v: 20 fresh episodes per "
                  "latent), share of levels with regret ≤ 0.001, and levels lost / won against "
                  "exhaustive at the same budget; mean reported return in the last column "
                  "(B = 5 … 25).", "",
                  "| method | strategy | " + " | ".join(f"B={b}" for b in BUDGETS)
                  + " | reported return, B=5 / 10 / 15 / 25 |",
                  "|---|---|" + "---|" * (len(BUDGETS) + 1)]
        for method, name in METHOD_NAMES.items():
            for strategy in STRATEGIES:
                cells, reps = [], []
                for b in BUDGETS:
                    s = summary.get(f"{mode}/{method}/{strategy}-{b}")
                    if s is None:
                        break
                    wl = ("" if strategy == "exhaustive" else
                          f", −{s['lost_vs_exhaustive']}/+{s['won_vs_exhaustive']}")
                    cells.append(f"{s['regret']:.3f} ({100 * s['optimal_fraction']:.0f}%{wl})")
                    reps.append(f"{s['reported_return']:.2f}")
                if cells:
                    lines.append(f"| {name} | {strategy} | " + " | ".join(cells)
                                 + " | " + " / ".join(reps) + " |")
        lines.append("")
    lines += ["### Regret differences with 95% CIs, the run as the unit", "",
              "Mean over runs of `regret(strategy) − regret(baseline)` (negative: the strategy "
              "chose better latents); a run's difference is its mean over its levels (its "
              "conditions' level-means weighted by their level counts, so the mean over runs is "
              "the mean over levels), the same run's regret under both; paired percentile "
              f"bootstrap 95% CI resampling whole runs ({BOOT_REPS} resamples). Baseline: "
              "exhaustive at the same budget for halving and UCB; the protocol (exhaustive at "
              f"B = {max(BUDGETS)}) for exhaustive. " + run_notes(summary), "",
              "| mode | method | strategy | " + " | ".join(f"B={b}" for b in BUDGETS) + " |",
              "|---|---|---|" + "---|" * len(BUDGETS)]
    for mode in MODES:
        for method, name in METHOD_NAMES.items():
            for strategy in STRATEGIES:
                cells = []
                for b in BUDGETS:
                    s = summary.get(f"{mode}/{method}/{strategy}-{b}")
                    d = s and s.get("regret_minus_baseline")
                    if not d or d["baseline"] == f"{strategy}-{b}":
                        cells.append("—")
                        continue
                    cells.append(f"{d['mean']:+.3f}" if d.get("ci95") is None else
                                 f"{d['mean']:+.3f} [{d['ci95'][0]:+.3f}, {d['ci95'][1]:+.3f}]")
                if any(c != "—" for c in cells):
                    lines.append(f"| {mode} | {name} | {strategy} | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


def run_notes(summary: dict) -> str:
    """What the CIs of the regret differences can say with the runs they had: a one-run cell
    shows its value alone; a small n's CI is the runs' [min, max] with its real coverage
    (``report.interval_notes``); and the smallest two-sided p of an exact paired test over
    seeds (sign flips of n run differences, 2 / 2^n)."""
    from smerl_dmc import report

    ns = sorted({d["runs"] for s in summary.values()
                 if (d := s.get("regret_minus_baseline")) and "runs" in d})
    notes = [report.interval_notes(ns)] if ns else []
    for n in ns:
        if n >= 2:
            notes.append(f"A CI of {n} runs that excludes 0 means all {n} runs' differences have "
                         f"one sign; an exact sign-flip test over {n} paired runs cannot give a "
                         f"two-sided p below 2 / 2^{n} = {2 / 2 ** n:.2f}.")
    return " ".join(x for x in notes if x)


def losses(jobs: list[dict]) -> str:
    """Every level where halving or UCB chose a latent worse (oracle value, by more than TOL)
    than exhaustive at the same budget."""
    lines = ["### Where a budgeted strategy loses to exhaustive at the same budget", "",
             "| mode | run | condition | level | B | strategy | chose (v) | exhaustive chose (v) "
             "| episodes per latent |", "|---|---|---|---|---|---|---|---|---|"]
    for mode in MODES:
        for j in jobs:
            for lv in j["levels"]:
                it = lv[mode]
                v = it["oracle_means"]
                for budget in BUDGETS:
                    zx = it["choices"][f"exhaustive-{budget}"]["selected"]
                    for strategy in STRATEGIES[1:]:
                        c = it["choices"][f"{strategy}-{budget}"]
                        if v[c["selected"]] < v[zx] - TOL:
                            lines.append(
                                f"| {mode} | {j['run']} | {j['condition']} | {lv['level']:g} "
                                f"| {budget} | {strategy} | {c['selected']} "
                                f"({v[c['selected']]:.2f}) | {zx} ({v[zx]:.2f}) "
                                f"| {c['episodes']} |")
    return "\n".join(lines) + "\n"


def figure(summary: dict, path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    present = {key.split("/")[1] for key in summary}  # runs of one method give one column
    methods = [(method, name) for method, name in METHOD_NAMES.items() if method in present]
    fig, axes = plt.subplots(len(MODES), len(methods), sharex=True, squeeze=False,
                             figsize=(max(6.0, 4.5 * len(methods)), 6.5))
    for r, mode in enumerate(MODES):
        for c, (method, name) in enumerate(methods):
            ax = axes[r][c]
            for strategy, marker in zip(STRATEGIES, "osd", strict=True):
                cells = [summary[f"{mode}/{method}/{strategy}-{b}"] for b in BUDGETS]
                (line,) = ax.plot(BUDGETS, [c["regret"] for c in cells], marker=marker,
                                  label=strategy, linewidth=2.2, zorder=3)
                for i in range(len(cells[0].get("regret_per_run", []))):  # each run, thin
                    ax.plot(BUDGETS, [c["regret_per_run"][i]["regret"] for c in cells],
                            color=line.get_color(), linewidth=0.7, alpha=0.5, zorder=2)
            ax.set_title(f"{name}, {mode} episodes", fontsize=10)
            ax.set_xticks(BUDGETS)
            ax.grid(alpha=0.3)
            if r == len(MODES) - 1:
                ax.set_xlabel("selection budget B (episodes, K = 5 latents)")
            if c == 0:
                ax.set_ylabel("mean regret (return)")
    axes[0][0].plot([], [], color="0.4", linewidth=0.7, label="thin: each run; bold: mean")
    axes[0][0].legend()
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=110)


def write(record: dict, out: str, figure_path: str) -> None:
    """selection_budget.json, table.md (tables and losses) and the figure; prints the tables."""
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "selection_budget.json"), "w") as f:
        json.dump(record, f, indent=None, separators=(",", ":"))
        f.write("\n")
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write(table(record["summary"]) + "\n" + losses(record["jobs"]))
    grid = record["grid"]
    figure(record["summary"], figure_path,
           f"{os.path.basename(os.path.normpath(grid['runs_root']))}: selection regret against "
           f"budget ({len(grid['runs'])} runs × {len(grid['conditions'])} conditions × all "
           "levels)")
    print(table(record["summary"]))


def job_path(jobs_dir: str, run: str, condition: str) -> str:
    return os.path.join(jobs_dir, f"{run}.{condition}.json")


def save_job(jobs_dir: str, runs_root: str, job: dict) -> None:
    """One finished (run, condition) pair, written at once (temp file, rename) with the code
    and the grid that made it, so that an interrupted benchmark resumes where it stopped."""
    from launchers import runs
    from smerl_dmc import files

    code = runs.code_version()
    job["code"] = (code["commit"] or "unrecorded") + ("+dirty" if code["dirty"] else "")
    os.makedirs(jobs_dir, exist_ok=True)
    with files.atomic_open(job_path(jobs_dir, job["run"], job["condition"]), "w") as f:
        json.dump({"grid": grid_key(runs_root), "job": job}, f)


def grid_key(runs_root: str) -> dict:
    """What a finished pair's numbers depend on besides its run and condition."""
    return {"runs": os.path.basename(os.path.normpath(runs_root)), "strategies": list(STRATEGIES),
            "budgets": list(BUDGETS), "ucb_c": UCB_C, "modes": list(MODES),
            "n_select": N_SELECT, "n_report": N_REPORT, "oracle_episodes": ORACLE_EPISODES,
            "chunk": CHUNK, "noise_offset": NOISE_OFFSET}


def load_finished_jobs(jobs_dir: str, runs_root: str, todo) -> list[dict]:
    """The pairs of ``todo`` an earlier invocation finished (``save_job``); a file made with
    another grid is refused in one line (delete it to roll the pair out again)."""
    out = []
    for run, condition in todo:
        path = job_path(jobs_dir, run, condition)
        if not os.path.exists(path):
            continue
        with open(path) as f:
            saved = json.load(f)
        if saved.get("grid") != grid_key(runs_root):
            raise SystemExit(f"error: {path} was made with another grid ({saved.get('grid')}); "
                             "delete it to roll the pair out again")
        out.append(saved["job"])
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs_root", default="results/nav2d_paper")
    parser.add_argument("--out", default="results/selection_budget")
    parser.add_argument("--figure", default="docs/img/selection_budget.png")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--runs", default=",".join(RUNS))
    parser.add_argument("--conditions", default=",".join(CONDITIONS))
    parser.add_argument("--jobs_dir", default=None,
                        help="where each finished (run, condition) pair is kept until all are "
                             "(default: OUT/jobs); an interrupted run resumes from it")
    parser.add_argument("--from_json", default=None,
                        help="a selection_budget.json written before: summarise its episodes "
                             "again (tables, CIs, figure) into --out and --figure, rolling "
                             "nothing out")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "disable")
    if args.from_json:
        with open(args.from_json) as f:
            record = json.load(f)
        record["summary"] = summarise(record["jobs"])
        record["grid"].setdefault("runs_root", args.runs_root)  # (files written before it was)
        write(record, args.out, args.figure)
        return 0
    t0 = time.perf_counter()
    todo = [(r, c) for r in args.runs.split(",") for c in args.conditions.split(",")]
    jobs_dir = args.jobs_dir or os.path.join(args.out, "jobs")
    jobs = load_finished_jobs(jobs_dir, args.runs_root, todo)
    left = [(r, c) for r, c in todo if (r, c) not in {(j["run"], j["condition"]) for j in jobs}]
    if jobs:
        print(f"[selection_budget] {len(jobs)}/{len(todo)} (run, condition) pairs finished "
              f"before, read from {jobs_dir}; {len(left)} to roll out", file=sys.stderr,
              flush=True)
    from smerl_dmc import processes

    ctx = multiprocessing.get_context("spawn")
    # each worker ends with this process: a killed benchmark leaves no worker rolling out a
    # pair for nobody
    with futures.ProcessPoolExecutor(max(1, args.workers), mp_context=ctx,
                                     initializer=processes.die_with_parent,
                                     initargs=(os.getpid(),)) as pool:
        running = {pool.submit(evaluate_job, args.runs_root, r, c): (r, c) for r, c in left}
        for done, job in enumerate(futures.as_completed(running), start=len(jobs) + 1):
            result = job.result()
            save_job(jobs_dir, args.runs_root, result)
            jobs.append(result)
            print(f"[selection_budget] {result['run']} {result['condition']}: "
                  f"{len(result['levels'])} levels, {result['env_steps']} env steps, "
                  f"{result['seconds']:.0f}s ({done}/{len(todo)}, "
                  f"{time.perf_counter() - t0:.0f}s)", file=sys.stderr, flush=True)
    conditions = args.conditions.split(",")  # any task's conditions, in the order given
    jobs.sort(key=lambda j: (RUNS.index(j["run"]) if j["run"] in RUNS else 99, j["run"],
                             conditions.index(j["condition"])))
    summary = summarise(jobs)
    matches = [lv["matches_committed"] for j in jobs for lv in j["levels"]]
    wall = time.perf_counter() - t0
    record = {
        "grid": {"runs_root": args.runs_root, "runs": [r for r, _ in todo[::len(conditions)]],
                 "conditions": conditions, "strategies": STRATEGIES,
                 "budgets": BUDGETS, "ucb_c": UCB_C, "modes": MODES, "n_select": N_SELECT,
                 "n_report": N_REPORT, "oracle_episodes": ORACLE_EPISODES, "tol": TOL},
        "committed_exhaustive_25_matches": {"levels": len(matches), "equal": int(sum(matches))},
        "summary": summary,
        "jobs": jobs,
        "wall_seconds": wall,  # (this invocation's; the jobs' own seconds are in each job)
        "env_steps": int(sum(j["env_steps"] for j in jobs)),
        "code": sorted({j.get("code", "unrecorded") for j in jobs}),
    }
    write(record, args.out, args.figure)
    for r, c in todo:  # every pair is in selection_budget.json now
        path = job_path(jobs_dir, r, c)
        if os.path.exists(path):
            os.unlink(path)
    if os.path.isdir(jobs_dir) and not os.listdir(jobs_dir):
        os.rmdir(jobs_dir)
    print(f"exhaustive B=25 = committed eval files at {sum(matches)}/{len(matches)} levels; "
          f"{record['env_steps']} env steps, wall {wall:.0f}s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
