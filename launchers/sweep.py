"""Sweeps: a grid of ordinary training runs, on a local process pool or on a Ray cluster.

    python -m launchers.sweep --root=runs/sweeps/demo --tasks=nav2d --methods=sac,smerl \\
        --seeds=0,1,2 --grid=agent.alpha=1,10 --r_sac=-6.5 --evaluate=all

expands the grid (tasks × methods × grid points × seeds) into runs, each one an ordinary
``launchers.train`` subprocess (then ``launchers.evaluate`` per perturbation when ``--evaluate``
asks) in its own workdir ``ROOT/<task>-<method>[-<key>=<value>...]-s<seed>``, and hands them to a
backend: ``local`` (default: at most ``--parallel`` (= every core) concurrent runs, one torch
thread each) or ``ray`` (one CPU per run on the cluster at ``--ray_address``, or on a local Ray
started for the sweep). Both backends run the very same command lines, so their outputs are the
same. The sweep is resumable: run the same command again and finished runs are skipped, killed runs
resume from their checkpoints (``train --resume``), missing evaluations are done. A failing run is
reported and does not stop the others. At the end: a summary table on stdout and ``ROOT/sweep.json``
(machine-readable); exit code 1 when a run failed, 2 on bad input (nothing written).

Grid syntax (``--grid`` may be repeated; the sweep is the product of its axes):

- ``--grid=KEY=V1,V2,...``: one axis over a config key (any ``--config.KEY`` of train), e.g.
  ``--grid=agent.alpha=0.1,0.5,1,10``. A value holding commas is bracketed:
  ``--grid=agent.hidden_sizes=(32,32),(64,64)``.
- ``--grid=K1,K2=(a1,b1),(a2,b2),...``: one joint axis over several keys (the listed tuples only,
  not their product), e.g. the paper's α/ε sensitivity points.

``--config.KEY=VALUE`` fixes a key for every run (not part of the run names). ``--preset=fig6``
(SMERL α/ε on cheetah_goal, Figure 6), ``fig7`` (SAC+DIAYN α, Figure 7) and ``sensitivity`` (both)
are the paper's sensitivity sweeps; see docs/sweeps.md.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import itertools
import json
import os
import re
import shlex
import signal
import sys
import time

from launchers import common, configs, pool, runs

SWEEP_FORMAT = "smerl_dmc.sweep/1"
RESERVED_KEYS = {"task": "--tasks", "method": "--methods", "seed": "--seeds"}
RAY_INSTALL = ("the ray backend needs Ray, which is not installed: pip install -e .[ray] "
               "(or pip install the ray pin of requirements.lock)")

# The paper's sensitivity sweeps (appendix B.3). Each preset is a union of blocks; a block is a
# product of tasks × methods × grid axes; seeds and evaluations are the preset's defaults.
FIG6_GRID = ("agent.alpha,agent.eps_fraction="
             "(0.1,0.1),(0.5,0.1),(1,0.1),(10,0.1),(1,0.2),(1,0.3)")
FIG7_GRID = "agent.alpha=0.1,0.5,1,10"
PRESETS = {
    "fig6": dict(blocks=[(("cheetah_goal",), ("smerl",), (FIG6_GRID,))], seeds=("0",),
                 evaluate=("obstacle", "force_pulse")),
    "fig7": dict(blocks=[(("cheetah_goal", "walker_velocity"), ("sac_diayn",), (FIG7_GRID,))],
                 seeds=("0",), evaluate=("obstacle", "force_pulse")),
}
PRESETS["sensitivity"] = dict(blocks=PRESETS["fig6"]["blocks"] + PRESETS["fig7"]["blocks"],
                              seeds=("0",), evaluate=("obstacle", "force_pulse"))

# Runs a command so that it dies with its parent (the sweep, or the Ray worker) on Linux: no
# orphaned trainer keeps writing into a workdir after the sweep was killed.
_WITH_PARENT = (
    "import ctypes, os, signal, sys\n"
    "try:\n"
    "    ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG\n"
    "except Exception:\n"
    "    pass\n"
    "if os.getppid() != int(sys.argv[1]):\n"
    "    sys.exit(143)\n"
    "os.execv(sys.argv[2], sys.argv[2:])\n"
)


def _die_with_parent(argv: list[str], parent_pid: int) -> list[str]:
    return [sys.executable, "-c", _WITH_PARENT, str(parent_pid), *argv]


# --------------------------------------------------------------------------------------------
# Grid expansion


@dataclasses.dataclass
class Run:
    name: str
    task: str
    method: str
    seed: int
    point: dict            # the grid point: key -> value (normalised by the config's types)
    overrides: dict        # every --config.KEY=TEXT passed to train (fixed, point, r_sac)
    workdir: str
    evaluate: tuple = ()

    def train_argv(self) -> list[str]:
        return pool.launcher_argv("train", task=self.task, method=self.method, seed=self.seed,
                                  workdir=self.workdir, resume=True, config=self.overrides)

    def eval_argv(self, perturbation: str) -> list[str]:
        return pool.launcher_argv("evaluate", workdir=self.workdir, perturbation=perturbation,
                                  workers=1)


def _split_top(text: str, what: str) -> list[str]:
    """Splits on commas outside brackets and quotes; every item must be non-empty."""
    items, depth, quote, cur = [], 0, None, []
    pairs = {")": "(", "]": "[", "}": "{"}
    stack = []
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
            continue
        if ch in "'\"":
            quote = ch
        elif ch in "([{":
            stack.append(ch)
            depth += 1
        elif ch in ")]}":
            if not stack or stack[-1] != pairs[ch]:
                raise common.UserError(f"unbalanced {ch!r} in {what}")
            stack.pop()
            depth -= 1
        elif ch == "," and depth == 0:
            items.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    if quote or stack:
        raise common.UserError(f"unclosed {quote or stack[-1]!r} in {what}")
    items.append("".join(cur).strip())
    if any(not item for item in items):
        raise common.UserError(f"empty value in {what} (values are separated by single commas)")
    return items


def _strip_config(key: str) -> str:
    key = key.strip()
    return key[len("config."):] if key.startswith("config.") else key


def _check_key(key: str, where: str) -> str:
    if not key or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*", key):
        raise common.UserError(f"bad config key {key!r} in {where}")
    if key in RESERVED_KEYS:
        raise common.UserError(f"{key} is not a grid key; use {RESERVED_KEYS[key]}")
    return key


def parse_axis(spec: str) -> tuple[tuple[str, ...], list[tuple[str, ...]]]:
    """``KEY=V1,V2`` or ``K1,K2=(a,b),(c,d)`` -> (keys, [value texts per point])."""
    where = f"--grid={spec}"
    if "=" not in spec:
        raise common.UserError(f"bad grid axis {spec!r}: expected KEY=V1,V2,... or "
                               "K1,K2=(a1,b1),(a2,b2),...")
    lhs, rhs = spec.split("=", 1)
    keys = tuple(_check_key(_strip_config(k), where) for k in lhs.split(","))
    if len(set(keys)) != len(keys):
        raise common.UserError(f"a key appears twice in {where}")
    if not rhs.strip():
        raise common.UserError(f"no values in {where}")
    items = _split_top(rhs, where)
    if len(keys) == 1:
        return keys, [(item,) for item in items]
    points = []
    for item in items:
        if not (item.startswith("(") and item.endswith(")")):
            raise common.UserError(f"{where}: joint values must be tuples like "
                                   f"({','.join('v' for _ in keys)}); got {item!r}")
        parts = _split_top(item[1:-1], where)
        if len(parts) != len(keys):
            raise common.UserError(f"{where}: {item} has {len(parts)} values for "
                                   f"{len(keys)} keys")
        points.append(tuple(parts))
    return keys, points


def parse_grid(specs) -> list[tuple[tuple[str, ...], list[tuple[str, ...]]]]:
    axes, seen = [], set()
    for spec in specs or ():
        keys, points = parse_axis(spec)
        for k in keys:
            if k in seen:
                raise common.UserError(f"config.{k} appears in two --grid axes")
            seen.add(k)
        axes.append((keys, points))
    return axes


def _lookup(data: dict, key: str):
    for part in key.split("."):
        data = data[part]
    return data


def _fmt(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "none"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "+".join(_fmt(v) for v in value) or "empty"
    return str(value)


def run_name(task: str, method: str, seed: int, point: dict) -> str:
    """``<task>-<method>[-<key>=<value>...]-s<seed>``, keys sorted: stable for a given run."""
    parts = [f"{k}={_fmt(point[k])}" for k in sorted(point)]
    middle = "-".join(parts)
    safe = re.sub(r"[^A-Za-z0-9._+=\-]", "_", middle)
    if safe != middle or len(safe) > 120:
        digest = hashlib.sha1(json.dumps(point, sort_keys=True).encode()).hexdigest()[:8]
        safe = f"{safe[:100]}-h{digest}"
    return "-".join([task, method] + ([safe] if safe else []) + [f"s{seed}"])


def _check_agent_config(config, label: str) -> None:
    """Checks the config the way train will (ranges, the agent's config), so a bad value fails
    here, not N times."""
    try:
        runs.check_config(config)
    except common.UserError as e:
        raise common.UserError(f"{label}: {e}") from None


def expand(blocks, seeds, *, root: str, fixed: dict | None = None,
           r_sac: dict | None = None, evaluate=None) -> list[Run]:
    """Every (task, method, grid point, seed) once, validated against the configs.

    blocks: [(tasks, methods, grid specs)]; the runs are their union (duplicates dropped).
    fixed: ``{key: text}`` for every run; r_sac: ``{task: R_SAC}`` (added as agent.r_sac to
    non-RARL methods unless set otherwise); evaluate: perturbation names, or ``("all",)``.
    """
    import tasks as tasks_pkg

    fixed = {_check_key(_strip_config(k), "--config"): str(v) for k, v in (fixed or {}).items()}
    r_sac = dict(r_sac or {})
    seeds = list(dict.fromkeys(int(s) for s in seeds))
    if not seeds:
        raise common.UserError("no seeds given")
    root = os.path.abspath(root)
    out: dict[str, Run] = {}
    for task_list, method_list, grid in blocks:
        if not task_list:
            raise common.UserError("no tasks given (--tasks)")
        if not method_list:
            raise common.UserError("no methods given (--methods)")
        axes = parse_grid(grid)
        for k in fixed:
            if any(k in keys for keys, _ in axes):
                raise common.UserError(f"config.{k} is both fixed (--config) and swept (--grid)")
        for task in dict.fromkeys(task_list):
            common.check_choice("task", task, tasks_pkg.TASKS)
            perts = _evaluations(task, evaluate, fixed.get("eval.force_mode", "pulse"))
            for method in dict.fromkeys(method_list):
                common.check_choice("method", method, configs.ALL_METHODS)
                for combo in itertools.product(*[points for _, points in axes]):
                    raw = {}
                    for (keys, _), values in zip(axes, combo, strict=True):
                        raw.update(zip(keys, values, strict=True))
                    overrides = {**fixed, **raw}
                    if method != "rarl" and "agent.r_sac" not in overrides and task in r_sac:
                        overrides["agent.r_sac"] = repr(float(r_sac[task]))
                    label = f"{task}/{method}" + "".join(f" {k}={v}" for k, v in raw.items())
                    config = configs.get_config(task, method)
                    try:
                        config = common.apply_overrides(config, overrides)
                    except common.UserError as e:
                        raise common.UserError(f"{e} (in {label})") from None
                    if method == "smerl" and config.agent.get("r_sac") is None \
                            and config.agent.get("threshold") is None:
                        raise common.UserError(
                            f"smerl on {task} needs R_SAC: pass --r_sac=<return>, "
                            "--r_sac_from=<reproduce root or finished SAC run>, or "
                            "--config.agent.r_sac=<return>")
                    _check_agent_config(config, label)
                    as_json = json.loads(config.to_json())
                    point = {k: _lookup(as_json, k) for k in raw}
                    for seed in seeds:
                        name = run_name(task, method, seed, point)
                        if name in out:
                            continue
                        out[name] = Run(name, task, method, seed, point, overrides,
                                        os.path.join(root, name), perts)
    return list(out.values())


def _evaluations(task: str, evaluate, force_mode: str = "pulse") -> tuple:
    """Evaluation condition names (configs.EVAL_CONDITIONS; ``force`` is an alias of
    ``force_<force_mode>``), or every condition of the task for ``("all",)``."""
    if not evaluate:
        return ()
    if list(evaluate) == ["all"]:
        return tuple(configs.eval_conditions(task))
    try:
        names = [configs.resolve_condition(task, p, force_mode) for p in evaluate]
    except ValueError as e:
        raise common.UserError(str(e)) from None
    return tuple(dict.fromkeys(names))


def read_r_sac(paths, tasks_in_sweep) -> dict:
    """``{task: R_SAC}`` from reproduce roots (``r_sac.json``) or finished SAC run directories."""
    out = {}
    for path in paths or ():
        task, value = None, None
        r_json = os.path.join(path, "r_sac.json")
        if os.path.exists(r_json):
            try:
                with open(r_json) as f:
                    value = float(json.load(f)["r_sac"])
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise common.UserError(f"{r_json} is not an r_sac.json ({e})") from None
            for probe in (os.path.join(path, "sac-s0"), path):
                if os.path.exists(runs.config_path(probe)):
                    task = common.read_run_config(probe)["task"]
                    break
            else:
                repro = os.path.join(path, "reproduce.json")
                if os.path.exists(repro):
                    with open(repro) as f:
                        task = json.load(f).get("task")
            if task is None:
                if len(tasks_in_sweep) != 1:
                    raise common.UserError(f"cannot tell which task {r_json} is for")
                task = tasks_in_sweep[0]
        elif os.path.exists(runs.config_path(path)):
            cfg = common.read_run_config(path)
            if cfg.get("method") != "sac":
                raise common.UserError(f"{path} is a {cfg.get('method')} run, not a SAC run")
            final = runs.read_final(path)
            task = cfg["task"]
            value = runs.r_sac_record(final, task, 0.0, path)["r_sac"]
        else:
            raise common.UserError(f"--r_sac_from={path}: neither a reproduce root (r_sac.json) "
                                   "nor a SAC run directory (config.json)")
        if task in out and out[task] != value:
            raise common.UserError(f"two different R_SAC values for {task} in --r_sac_from")
        out[task] = value
    return out


def check_existing(run_list: list[Run], previous: dict) -> None:
    """Refuses to reuse a run directory that holds another run or another configuration.

    Compares every key this sweep or the previous sweep on this root overrides, against the
    run's saved config.json (defaults changed in code since are not flagged).
    """
    for run in run_list:
        if not os.path.exists(runs.config_path(run.workdir)):
            continue
        saved = common.read_run_config(run.workdir)
        for name in ("task", "method", "seed"):
            if saved.get(name) != getattr(run, name):
                raise common.UserError(f"{run.workdir} holds a run with {name}="
                                       f"{saved.get(name)!r}, not {getattr(run, name)!r}")
        config = configs.get_config(run.task, run.method)
        config.seed = run.seed
        config = common.apply_overrides(config, run.overrides)
        fresh = json.loads(config.to_json())
        keys = set(run.overrides) | set(previous.get(run.name, {}).get("overrides", {}))
        for key in sorted(keys):
            try:
                want = _lookup(fresh, key)
            except (KeyError, TypeError):
                continue
            try:
                have = _lookup(saved, key)
            except (KeyError, TypeError):
                have = "<missing>"
            if have != want:
                raise common.UserError(
                    f"{run.workdir} was trained with config.{key}={have!r}, this sweep asks for "
                    f"{want!r}; use another --root or the same --config/--grid values")


# --------------------------------------------------------------------------------------------
# Backends


class LocalBackend:
    """launchers.pool: at most ``parallel`` subprocesses at a time."""

    name = "local"

    def __init__(self, parallel: int | None):
        self.parallel = max(1, parallel or os.cpu_count() or 1)

    def describe(self) -> str:
        return f"local pool, {self.parallel} at a time"

    def run(self, jobs: list[pool.Job]) -> None:
        pid = os.getpid()
        wrapped = [pool.Job(j.name, _die_with_parent(j.argv, pid), j.log) for j in jobs]
        pool.run_jobs(wrapped, parallel=self.parallel)
        for job, done in zip(jobs, wrapped, strict=True):
            job.returncode, job.seconds = done.returncode, done.seconds

    def close(self) -> None:
        pass


def _ray_command(argv: list[str], log: str, env_overlay: dict) -> tuple[int, float, str]:
    """Body of the Ray task: the same subprocess the local backend runs (self-contained)."""
    import os
    import socket
    import subprocess
    import sys
    import time

    env = dict(os.environ)
    env.update(env_overlay)
    os.makedirs(os.path.dirname(log), exist_ok=True)
    wrapper = argv[:]  # [python, -c, code, parent pid, python, -m, launchers.X, ...]
    wrapper[3] = str(os.getpid())
    for i in (0, 4):  # the driver's interpreter, or this node's when its path differs
        if not os.path.exists(wrapper[i]):
            wrapper[i] = sys.executable
    t0 = time.perf_counter()
    with open(log, "a") as f:
        proc = subprocess.Popen(wrapper, stdout=f, stderr=subprocess.STDOUT, env=env)
        try:
            rc = proc.wait()
        except BaseException:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
            raise
    return rc, time.perf_counter() - t0, socket.gethostname()


class RayBackend:
    """One Ray task (one CPU) per command; the task runs the same subprocess as the local pool."""

    name = "ray"

    def __init__(self, address: str | None, parallel: int | None, gpus_per_run: float = 0.0):
        ray = import_ray()
        import logging

        self.ray = ray
        self.address = address or os.environ.get("RAY_ADDRESS") or None
        kwargs = dict(logging_level=logging.WARNING, log_to_driver=False)
        self.cpus = max(1, parallel or os.cpu_count() or 1)
        try:
            if self.address:
                ray.init(address=self.address, **kwargs)
            else:
                ray.init(address="local", num_cpus=self.cpus, include_dashboard=False, **kwargs)
        except (ConnectionError, RuntimeError, ValueError) as e:
            where = self.address or "a local Ray"
            raise common.UserError(f"cannot start Ray ({where}): {e}") from None
        self.gpus = float(gpus_per_run)
        self.remote = ray.remote(num_cpus=1, num_gpus=self.gpus, max_retries=2)(_ray_command)
        env = pool.child_env()
        keys = ("MUJOCO_GL", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "PYTHONPATH", "PYTHONHASHSEED")
        self.env_overlay = {k: env[k] for k in keys if k in env}

    def describe(self) -> str:
        if self.address:
            return f"Ray cluster at {self.address}, one CPU per run"
        return f"local Ray with {self.cpus} CPUs, one CPU per run"

    def run(self, jobs: list[pool.Job]) -> None:
        ray = self.ray
        refs = {}
        for job in jobs:
            argv = _die_with_parent(job.argv, 0)
            refs[self.remote.remote(argv, os.path.abspath(job.log), self.env_overlay)] = job
            print(f"  submitted {job.name} (log: {job.log})", file=sys.stderr, flush=True)
        try:
            while refs:
                done, _ = ray.wait(list(refs), num_returns=1)
                for ref in done:
                    job = refs.pop(ref)
                    try:
                        job.returncode, job.seconds, host = ray.get(ref)
                    except ray.exceptions.RayError as e:
                        job.returncode, host = -1, "?"
                        first = str(e).strip().splitlines()[0] if str(e).strip() else repr(e)
                        with open(job.log, "a") as f:
                            f.write(f"\n[sweep] Ray task failed: {e}\n")
                        print(f"  Ray task of {job.name} failed: {first}", file=sys.stderr)
                    status = ("done" if job.returncode == 0
                              else f"FAILED (exit {job.returncode}; see {job.log})")
                    print(f"  {status}: {job.name} in {job.seconds:.0f}s on {host}",
                          file=sys.stderr, flush=True)
        except BaseException:
            for ref in refs:
                ray.cancel(ref, force=True)
            raise

    def close(self) -> None:
        self.ray.shutdown()


def import_ray():
    try:
        import ray
    except ImportError:
        raise common.UserError(RAY_INSTALL) from None
    return ray


# --------------------------------------------------------------------------------------------
# Running a sweep


def _last_steps(workdir: str) -> int | None:
    path = os.path.join(workdir, "metrics.csv")
    try:
        with open(path, newline="") as f:
            steps = [int(float(r["env_steps"])) for r in csv.DictReader(f) if r.get("env_steps")]
    except (OSError, ValueError, KeyError):
        return None
    return max(steps) if steps else None


def _read_json(path: str) -> dict:
    try:
        with open(path) as f:
            data = json.load(f)
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _run_record(run: Run, state: dict) -> dict:
    final = _read_json(runs.final_path(run.workdir)) if runs.is_finished(run.workdir) else {}
    return {
        "name": run.name, "workdir": run.workdir, "task": run.task, "method": run.method,
        "seed": run.seed, "point": run.point, "overrides": run.overrides,
        "command": shlex.join(run.train_argv()),
        "status": state.get("status", "pending"),
        "returncode": state.get("returncode"), "seconds": state.get("seconds"),
        "log": state.get("log"),
        "env_steps": final.get("env_steps", _last_steps(run.workdir)),
        "mean_return": final.get("mean_return"), "best_return": final.get("best_return"),
        "latent_returns": final.get("latent_returns"),
        "eval": {p: state.get("eval", {}).get(p, "pending") for p in run.evaluate},
        "eval_files": {p: os.path.join(run.workdir, "eval", f"{p}.json") for p in run.evaluate},
    }


def _write_sweep_json(root: str, header: dict, run_list: list[Run], states: dict) -> dict:
    records = [_run_record(r, states.get(r.name, {})) for r in run_list]
    counts: dict[str, int] = {}
    for rec in records:
        counts[rec["status"]] = counts.get(rec["status"], 0) + 1
    data = {**header, "runs": records, "counts": counts}
    common.atomic_write_json(os.path.join(root, "sweep.json"), data)
    return data


def _num(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def summary_table(records: list[dict]) -> str:
    width = max([len("run")] + [len(r["name"]) for r in records])
    lines = [f"{'run':<{width}}  {'status':<9}  {'steps':>8}  {'return':>9}  {'best':>9}  "
             f"{'time':>6}  eval"]
    for r in records:
        evals = " ".join(f"{p}:{s}" for p, s in r["eval"].items()) or "-"
        secs = "-" if r["seconds"] is None else f"{r['seconds']:.0f}s"
        steps = "-" if r["env_steps"] is None else str(r["env_steps"])
        line = (f"{r['name']:<{width}}  {r['status']:<9}  {steps:>8}  {_num(r['mean_return']):>9}"
                f"  {_num(r['best_return']):>9}  {secs:>6}  {evals}")
        if r["status"] == "FAILED" or "FAILED" in evals:
            line += f"   (log: {r['log']})"
        lines.append(line)
    return "\n".join(lines)


def _lock(root: str):
    import fcntl

    f = open(os.path.join(root, ".sweep.lock"), "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise common.UserError(f"another sweep is running on {root}") from None
    return f


def sweep(run_list: list[Run], root: str, backend, *, header: dict | None = None,
          quiet: bool = False) -> dict:
    """Trains (then evaluates) every run on ``backend``; returns sweep.json's content."""
    root = os.path.abspath(root)
    os.makedirs(os.path.join(root, "logs"), exist_ok=True)
    lock = _lock(root)
    t0 = time.perf_counter()
    header = {"format": SWEEP_FORMAT, "root": root, "backend": backend.name,
              "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **(header or {})}
    states: dict[str, dict] = {}
    say = (lambda *a: None) if quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    try:
        # 1. training: finished runs are skipped, the others (re)started with --resume.
        jobs, kinds = [], {}
        for run in run_list:
            log = os.path.join(root, "logs", f"{run.name}.train.log")
            if runs.is_finished(run.workdir):
                states[run.name] = {"status": "skipped", "log": log}
                continue
            kinds[run.name] = ("resumed" if os.path.exists(runs.latest_checkpoint(run.workdir))
                               else "trained")
            states[run.name] = {"status": "running", "log": log}
            jobs.append(pool.Job(run.name, run.train_argv(), log))
        _write_sweep_json(root, {**header, "state": "training"}, run_list, states)
        say(f"== sweep {root}: {len(run_list)} runs, {len(run_list) - len(jobs)} already "
            f"finished, {len(jobs)} to train on {backend.describe()}")
        if jobs:
            backend.run(jobs)
        by_name = {run.name: run for run in run_list}
        for job in jobs:
            ok = job.returncode == 0 and runs.is_finished(by_name[job.name].workdir)
            states[job.name].update(status=kinds[job.name] if ok else "FAILED",
                                    returncode=job.returncode, seconds=job.seconds)

        # 2. evaluations of finished runs that lack them.
        eval_jobs = []
        for run in run_list:
            st = states[run.name]
            st["eval"] = {}
            for p in run.evaluate:
                if st["status"] == "FAILED":
                    st["eval"][p] = "not run"
                elif os.path.exists(os.path.join(run.workdir, "eval", f"{p}.json")):
                    st["eval"][p] = "skipped"
                else:
                    st["eval"][p] = "running"
                    log = os.path.join(root, "logs", f"{run.name}.eval-{p}.log")
                    eval_jobs.append((run, p, pool.Job(f"{run.name} eval {p}",
                                                       run.eval_argv(p), log)))
        if eval_jobs:
            _write_sweep_json(root, {**header, "state": "evaluating"}, run_list, states)
            say(f"== evaluating: {len(eval_jobs)} (run, perturbation) pairs")
            backend.run([j for _, _, j in eval_jobs])
            for run, p, job in eval_jobs:
                ok = job.returncode == 0 and os.path.exists(
                    os.path.join(run.workdir, "eval", f"{p}.json"))
                states[run.name]["eval"][p] = "done" if ok else "FAILED"
                if not ok:
                    states[run.name]["log"] = job.log
        header.update(state="finished", seconds=time.perf_counter() - t0)
        return _write_sweep_json(root, header, run_list, states)
    except BaseException:
        for st in states.values():
            if st.get("status") == "running":
                st["status"] = "interrupted"
        header.update(state="interrupted", seconds=time.perf_counter() - t0)
        _write_sweep_json(root, header, run_list, states)
        raise
    finally:
        lock.close()


# --------------------------------------------------------------------------------------------
# Command line


def define_flags():
    from absl import flags

    flags.DEFINE_string("root", None, "sweep root: one directory per run, logs/, sweep.json")
    flags.DEFINE_list("tasks", None, "tasks (tasks.TASKS)")
    flags.DEFINE_list("methods", None, "methods: " + ", ".join(configs.ALL_METHODS))
    flags.DEFINE_list("seeds", None, "seeds (default 0, or the preset's)")
    flags.DEFINE_multi_string("grid", None, "a grid axis: KEY=V1,V2,... or "
                              "K1,K2=(a1,b1),(a2,b2),...; repeat for a product of axes")
    flags.DEFINE_enum("preset", None, sorted(PRESETS), "a paper sweep (docs/sweeps.md)")
    flags.DEFINE_float("r_sac", None, "R_SAC for every run (sets agent.r_sac; one task only)")
    flags.DEFINE_list("r_sac_from", None, "reproduce roots (r_sac.json) or finished SAC runs "
                      "to read R_SAC from, one per task")
    flags.DEFINE_list("evaluate", None, "after training, evaluate on these evaluation "
                      "conditions ('force' = force_<config.eval.force_mode>; 'all' = every "
                      "condition of the task)")
    flags.DEFINE_enum("backend", "local", ["local", "ray"], "where runs run")
    flags.DEFINE_integer("parallel", None, "local: concurrent runs (default every core); "
                         "local Ray: its CPUs")
    flags.DEFINE_string("ray_address", None, "Ray cluster address (default $RAY_ADDRESS, else a "
                        "local Ray for this sweep)")
    flags.DEFINE_float("gpus_per_run", 0.0, "ray: GPUs per run")
    flags.DEFINE_bool("dry_run", False, "print the runs and their commands; run nothing")
    return flags.FLAGS


def plan_from_flags(FLAGS, overrides: dict[str, str]) -> tuple[list[Run], dict]:
    preset = PRESETS.get(FLAGS.preset) if FLAGS.preset else None
    if preset:
        given = [n for n in ("tasks", "methods", "grid") if FLAGS[n].present]
        if len(preset["blocks"]) > 1:
            if given:
                raise common.UserError(f"--preset={FLAGS.preset} fixes --tasks/--methods/--grid;"
                                       f" drop {', '.join('--' + n for n in given)}")
            blocks = preset["blocks"]
        else:
            b_tasks, b_methods, b_grid = preset["blocks"][0]
            blocks = [(FLAGS.tasks or b_tasks, FLAGS.methods or b_methods,
                       FLAGS.grid if FLAGS["grid"].present else b_grid)]
        seeds = FLAGS.seeds or preset["seeds"]
        evaluate = FLAGS.evaluate if FLAGS["evaluate"].present else preset["evaluate"]
    else:
        if not FLAGS.tasks:
            import tasks as tasks_pkg

            raise common.UserError("--tasks is required; valid: " + ", ".join(tasks_pkg.TASKS))
        if not FLAGS.methods:
            raise common.UserError("--methods is required; valid: "
                                   + ", ".join(configs.ALL_METHODS))
        blocks = [(FLAGS.tasks, FLAGS.methods, FLAGS.grid or ())]
        seeds = FLAGS.seeds or ("0",)
        evaluate = FLAGS.evaluate
    try:
        seeds = [int(s) for s in seeds]
    except ValueError:
        raise common.UserError(f"--seeds must be integers, got {','.join(seeds)}") from None
    all_tasks = list(dict.fromkeys(t for b in blocks for t in b[0]))
    if FLAGS.r_sac is not None and FLAGS.r_sac_from:
        raise common.UserError("give --r_sac or --r_sac_from, not both")
    if FLAGS.r_sac is not None:
        if len(all_tasks) != 1:
            raise common.UserError("--r_sac is one task's return; for several tasks use "
                                   "--r_sac_from=<one reproduce root per task>")
        r_sac = {all_tasks[0]: FLAGS.r_sac}
    else:
        r_sac = read_r_sac(FLAGS.r_sac_from, all_tasks)
    if "agent.r_sac" in overrides and r_sac:
        raise common.UserError("give --config.agent.r_sac or --r_sac/--r_sac_from, not both")
    if FLAGS.backend == "ray":
        import_ray()
    if not FLAGS.root:
        raise common.UserError("--root is required (the sweep's directory)")
    root = os.path.abspath(FLAGS.root)
    if os.path.exists(root) and not os.path.isdir(root):
        raise common.UserError(f"--root={FLAGS.root} exists and is not a directory")
    run_list = expand(blocks, seeds, root=root, fixed=overrides, r_sac=r_sac,
                      evaluate=evaluate)
    previous = _read_json(os.path.join(root, "sweep.json"))
    check_existing(run_list, {r["name"]: r for r in previous.get("runs", [])
                              if isinstance(r, dict) and "name" in r})
    header = {"command": shlex.join(["python", "-m", "launchers.sweep"] + sys.argv[1:]),
              "preset": FLAGS.preset, "blocks": [list(map(list, b)) for b in blocks],
              "seeds": seeds, "fixed_overrides": dict(overrides),
              "r_sac": r_sac, "evaluate": list(evaluate or [])}
    return run_list, header


def _interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv, overrides: dict[str, str]):
    del argv  # (positional arguments are refused by common.main_with_errors)
    run_list, header = plan_from_flags(FLAGS, overrides)
    if FLAGS.dry_run:
        for run in run_list:
            print(f"{run.name}\n  {shlex.join(run.train_argv())}")
            for p in run.evaluate:
                print(f"  {shlex.join(run.eval_argv(p))}")
        print(f"{len(run_list)} runs")
        return
    backend = (RayBackend(FLAGS.ray_address, FLAGS.parallel, FLAGS.gpus_per_run)
               if FLAGS.backend == "ray" else LocalBackend(FLAGS.parallel))
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        result = sweep(run_list, FLAGS.root, backend, header=header)
    except KeyboardInterrupt:
        print(f"\ninterrupted: re-run the same command to resume ({FLAGS.root}/sweep.json)",
              file=sys.stderr)
        sys.exit(130)
    finally:
        backend.close()
    print(summary_table(result["runs"]))
    failed = [r for r in result["runs"]
              if r["status"] == "FAILED" or "FAILED" in r["eval"].values()]
    print(f"\n{len(result['runs'])} runs: " + ", ".join(f"{n} {s}" for s, n in
                                                       sorted(result["counts"].items()))
          + f"; sweep.json: {os.path.join(os.path.abspath(FLAGS.root), 'sweep.json')}")
    if failed:
        print("FAILED: " + ", ".join(r["name"] for r in failed))
        sys.exit(1)


FLAGS = None

if __name__ == "__main__":
    FLAGS = define_flags()
    common.main_with_errors(main, config_overrides=True)
