"""A grid of runs: its syntax, its expansion into runs, and the one naming scheme of run dirs.

Used by both orchestrating launchers: ``launchers.sweep`` (any grid) and ``launchers.reproduce``
(the paper's methods × seeds at the preset's point). ``expand`` turns (tasks × methods × grid
points × seeds) into ``Run``s, each checked against its config the way train will check it, so
a bad value fails once, before anything runs.

Run names (``run_name``): ``[<task>-]<method>[-<key>=<value>...]-s<seed>``. A root that holds one
task (a reproduce root: ``sac-s0``, ``smerl-s2``) leaves the task out; a sweep root, which may
hold several, puts it first (``nav2d-sac-s0``). Grid keys come sorted, values in their normalised
form, so a name depends only on its own run. Logs: ``ROOT/logs/<name>.log`` (training) and
``ROOT/logs/<name>.eval-<condition>.log``.

Grid syntax (``--grid`` may be repeated; the grid is the product of its axes):

- ``KEY=V1,V2,...``: one axis over a config key (any ``--config.KEY`` of train). A value holding
  commas is bracketed: ``agent.hidden_sizes=(32,32),(64,64)``.
- ``K1,K2=(a1,b1),(a2,b2),...``: one joint axis over several keys (the listed tuples only, not
  their product), e.g. the paper's α/ε sensitivity points.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
import re

from agents import config as agents_config
from launchers import common, configs, pool, runs

RESERVED_KEYS = {"task": "--tasks", "method": "--methods", "seed": "--seeds"}


@dataclasses.dataclass
class Run:
    name: str
    task: str
    method: str
    seed: int
    point: dict            # the grid point: key -> value (normalised by the config's types)
    overrides: dict        # every --config.KEY=TEXT passed to train (fixed, point, r_sac)
    workdir: str
    evaluate: tuple = ()   # evaluation conditions, evaluated once trained

    def train_argv(self) -> list[str]:
        return pool.launcher_argv("train", task=self.task, method=self.method, seed=self.seed,
                                  workdir=self.workdir, resume=True, config=self.overrides)

    def eval_argv(self, condition: str) -> list[str]:
        return pool.launcher_argv("evaluate", workdir=self.workdir, perturbation=condition,
                                  workers=1)

    def eval_file(self, condition: str) -> str:
        return os.path.join(self.workdir, "eval", f"{condition}.json")

    def log(self, condition: str | None = None) -> str:
        """The training log, or the log of the evaluation on ``condition``."""
        suffix = "" if condition is None else f".eval-{condition}"
        return os.path.join(os.path.dirname(self.workdir), "logs", f"{self.name}{suffix}.log")


def _split_top(text: str, what: str) -> list[str]:
    """Splits on commas outside brackets and quotes; every item must be non-empty."""
    items, quote, cur = [], None, []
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
        elif ch in ")]}":
            if not stack or stack[-1] != pairs[ch]:
                raise common.UserError(f"unbalanced {ch!r} in {what}")
            stack.pop()
        elif ch == "," and not stack:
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


def run_name(method: str, seed: int, point: dict | None = None, *,
             task: str | None = None) -> str:
    """``[<task>-]<method>[-<key>=<value>...]-s<seed>``, keys sorted: stable for a given run.
    At no grid point and without a task: ``<method>-s<seed>`` (a reproduce root's runs)."""
    point = point or {}
    middle = "-".join(f"{k}={_fmt(point[k])}" for k in sorted(point))
    safe = re.sub(r"[^A-Za-z0-9._+=\-]", "_", middle)
    if safe != middle or len(safe) > 120:
        digest = hashlib.sha1(json.dumps(point, sort_keys=True).encode()).hexdigest()[:8]
        safe = f"{safe[:100]}-h{digest}"
    return "-".join(([task] if task else []) + [method] + ([safe] if safe else [])
                    + [f"s{seed}"])


def evaluations(task: str, evaluate, force_mode: str = "constant") -> tuple:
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


def expand(blocks, seeds, *, root: str, fixed: dict | None = None, r_sac: dict | None = None,
           evaluate=None, task_in_name: bool = True, needs_r_sac: bool = True) -> list[Run]:
    """Every (task, method, grid point, seed) once, validated against the configs.

    blocks: [(tasks, methods, grid specs)]; the runs are their union (duplicates dropped).
    fixed: ``{key: text}`` for every run; r_sac: ``{task: R_SAC}`` (added as agent.r_sac to
    non-RARL methods unless set otherwise); evaluate: condition names, or ``("all",)``;
    task_in_name: names start with the task (``run_name``); needs_r_sac: refuse a gated
    method's run that has neither R_SAC nor a threshold.
    """
    import tasks as tasks_pkg

    fixed = {_check_key(_strip_config(k), "--config"): str(v) for k, v in (fixed or {}).items()}
    r_sac = dict(r_sac or {})
    seeds = list(dict.fromkeys(int(s) for s in seeds))
    if not seeds:
        raise common.UserError("no seeds given")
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
            # (what a run's config.eval.force_mode will be: the fixed value, else the preset's)
            perts = evaluations(task, evaluate, fixed.get(
                "eval.force_mode", configs.get_config(task, "sac").eval.force_mode))
            for method in dict.fromkeys(method_list):
                common.check_choice("method", method, configs.ALL_METHODS)
                for combo in itertools.product(*[points for _, points in axes]):
                    raw = {}
                    for (keys, _), values in zip(axes, combo, strict=True):
                        raw.update(zip(keys, values, strict=True))
                    overrides = {**fixed, **raw}
                    label = f"{task}/{method}" + "".join(f" {k}={v}" for k, v in raw.items())
                    config = _config(task, method, overrides, label)
                    if "r_sac" in config.agent and "agent.r_sac" not in overrides \
                            and task in r_sac:
                        overrides["agent.r_sac"] = repr(float(r_sac[task]))
                        config = _config(task, method, overrides, label)
                    if needs_r_sac and method in agents_config.METHODS \
                            and agents_config.needs_r_sac(config.agent):
                        raise common.UserError(
                            f"{method} on {task} needs R_SAC: pass --r_sac=<return>, "
                            "--r_sac_from=<reproduce root or finished SAC run>, or "
                            "--config.agent.r_sac=<return>")
                    try:  # ranges and the agent's config, as train checks them
                        runs.check_config(config)
                    except common.UserError as e:
                        raise common.UserError(f"{label}: {e}") from None
                    as_json = json.loads(config.to_json())
                    point = {k: common.lookup(as_json, k) for k in raw}
                    for seed in seeds:
                        name = run_name(method, seed, point,
                                        task=task if task_in_name else None)
                        if name not in out:
                            out[name] = Run(name, task, method, seed, point, overrides,
                                            os.path.join(root, name), perts)
    return list(out.values())


def _config(task: str, method: str, overrides: dict, label: str):
    try:
        return common.apply_overrides(configs.get_config(task, method), overrides)
    except common.UserError as e:
        raise common.UserError(f"{e} (in {label})") from None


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
            for probe in (os.path.join(path, run_name("sac", 0)), path):
                if os.path.exists(runs.config_path(probe)):
                    task = runs.read_run_config(probe)["task"]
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
            cfg = runs.read_run_config(path)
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


def check_existing(run_list: list[Run], previous: dict | None = None) -> None:
    """Refuses to reuse a run directory that holds another run or another configuration.

    Compares every key the planned run overrides, and every key the previous plan on this root
    overrode (``previous``: sweep.json's runs by name), against the run's saved config.json
    (defaults changed in code since are not flagged)."""
    previous = previous or {}
    for run in run_list:
        if not os.path.exists(runs.config_path(run.workdir)):
            continue
        saved = runs.read_run_config(run.workdir)
        for name in ("task", "method", "seed"):
            if saved.get(name) != getattr(run, name):
                raise common.UserError(f"{run.workdir} holds a run with {name}="
                                       f"{saved.get(name)!r}, not {getattr(run, name)!r}")
        config = configs.get_config(run.task, run.method)
        config.seed = run.seed
        config = common.apply_overrides(config, run.overrides)
        keys = set(run.overrides) | set(previous.get(run.name, {}).get("overrides", {}))
        common.check_saved_config(run.workdir, saved, config, keys)
