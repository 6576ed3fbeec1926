"""The paper's few-shot evaluation protocol, as the official SMERL repository runs it.

For every level of a perturbation grid:

1. selection: each latent z runs ``n_select`` deterministic episodes; its mean return is recorded;
2. the latent with the best mean is selected (few-shot budget: K × n_select test episodes);
3. reporting: the selected latent runs ``n_report`` *fresh* episodes (environment seeds never
   used in the selection phase); their mean is the reported return for that level.

Episodes are rolled out in lock-step batches: one environment per episode, one batched policy call
per control step for every environment still running. Levels are spread over worker processes
(``workers``, default: every core) so an evaluation sweep keeps both cores of a laptop busy.

The module knows nothing about tasks or agents: it takes ``make_env(level, seed)`` returning a
dm_env environment and a *policy* with ``act(observations[N, D], latents[N], deterministic)``,
``flatten(observation) -> [D]`` and ``num_latents``. For multi-process evaluation, pass
``make_policy`` (a picklable zero-argument callable) instead of the policy object.

Episode return = sum of task rewards from the first step to LAST. The official rollout adds one
post-termination step's reward; that quirk is not copied.

Budgeted selection (opt-in, ``selection=`` and ``budget=``; docs/protocol.md, "Budgeted
selection"): the selection phase spends at most ``budget`` episodes in all, chosen by a strategy
(``exhaustive``, ``halving``, ``ucb``; ``select_with_budget``). The e-th selection episode of
latent z has the same seed whichever strategy asks for it, so ``exhaustive`` at
``budget = K × n_select`` is the default protocol, episode for episode.
"""

from __future__ import annotations

import concurrent.futures as futures
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import dm_env
import numpy as np

from smerl_dmc import processes

# Episode seeds are derived from (base seed, level index, phase, latent, episode): selection and
# reporting episodes never share a seed, so reported episodes are fresh ones.
SELECT_PHASE = 0
REPORT_PHASE = 1
TRAIN_PHASE = 2             # the end-of-training per-latent returns (launchers.train)
R_SAC_PHASE = 3             # the end-of-training stochastic episodes (R_SAC's measurement)
UNPERTURBED_LEVEL = 999_999  # level index of the unperturbed-task measurement

SELECTION_STRATEGIES = ("exhaustive", "halving", "ucb")
UCB_C = math.sqrt(2.0)      # UCB1's exploration constant (Auer et al. 2002: sqrt(2 ln t / n))


def episode_seed(base_seed: int, level_index: int, phase: int, latent: int, episode: int) -> int:
    """A stable 32-bit seed unique to one evaluation episode."""
    seq = np.random.SeedSequence([int(base_seed), int(level_index), int(phase), int(latent),
                                  int(episode)])
    return int(seq.generate_state(1, dtype=np.uint32)[0])


class EnvCache:
    """Builds ``make_env(level, seed)`` environments, reusing built ones where they allow it.

    - An environment with ``reseed(seed)`` (every ``tasks.load`` environment) is reused for later
      episodes at the same level: ``reseed`` gives it exactly the state a fresh
      ``make_env(level, seed)`` would have.
    - One whose ``level_settable`` is true (``tasks.load`` with a force, motor or obstacle
      perturbation) is also reused at *other* levels: ``set_level(level)`` then ``reseed(seed)``
      make it exactly a fresh ``make_env(level, seed)``. This assumes, as ``tasks.load`` with
      fixed task and options does, that ``make_env`` builds environments that differ from level
      to level only in the perturbation's level.

    Results therefore do not depend on the cache (tests/test_evaluation.py), but the cost of
    building (compiling) a MuJoCo model is paid once per slot of a whole sweep instead of once
    per episode. ``built`` counts the environments built so far.
    """

    def __init__(self, make_env: Callable[[float, int], dm_env.Environment]):
        self.make_env = make_env
        self._free: dict[float, list] = {}
        self._seed_free: dict[float, bool] = {}
        self._next: dict[tuple[float, int], Any] = {}  # built for (level, seed) by seed_free
        self.built = 0

    def _take(self, level: float):
        pool = self._free.get(level)
        if pool and hasattr(pool[-1], "reseed"):
            return pool.pop()
        for other, envs in self._free.items():  # an env of another level that can move here
            if other != level and envs and getattr(envs[-1], "level_settable", False):
                env = envs.pop()
                env.set_level(level)
                return env
        return None

    def get(self, level: float, seeds: Sequence[int]) -> list:
        level = float(level)
        envs = []
        for s in seeds:
            env = self._next.pop((level, int(s)), None)
            if env is not None:
                envs.append(env)
                continue
            env = self._take(level)
            if env is not None:
                env.reseed(int(s))
            else:
                env = self.make_env(level, int(s))
                self.built += 1
            envs.append(env)
        return envs

    def release(self, level: float, envs: Sequence) -> None:
        self._free.setdefault(float(level), []).extend(envs)

    def seed_free(self, level: float, seed: int) -> bool:
        """Whether the environments of ``level`` run the same episode whatever their seed under
        deterministic actions (``seed_free_episodes``; False for an environment without it).
        Looks at the environment the next ``get(level, [seed])`` returns (built here if none
        is free, and kept for it)."""
        level = float(level)
        if level not in self._seed_free:
            env, = self.get(level, [seed])
            self._seed_free[level] = bool(getattr(env, "seed_free_episodes", False))
            self._next[(level, int(seed))] = env
        return self._seed_free[level]


def check_budget(strategy: str, budget: int, num_latents: int) -> None:
    """Refuses (ValueError, one line naming what is valid) an unknown strategy or a budget the
    strategy cannot spend: below 1 episode, or ``exhaustive`` with fewer than one per latent."""
    if strategy not in SELECTION_STRATEGIES:
        raise ValueError(f"unknown selection strategy {strategy!r}; valid: "
                         + ", ".join(SELECTION_STRATEGIES))
    if isinstance(budget, bool) or int(budget) != budget or budget < 1:
        raise ValueError(f"selection budget {budget!r} is out of range; valid: an integer >= 1 "
                         "(episodes in all)")
    if strategy == "exhaustive" and budget < num_latents:
        raise ValueError(f"exhaustive selection needs at least one episode per latent: budget "
                         f"{budget} < K = {num_latents}; valid: budget >= {num_latents}")


def _best(latents: Sequence[int], returns: dict) -> int:
    """The tried latent with the highest mean (ties: the first in ``latents``)."""
    tried = [z for z in latents if returns[z]]
    return tried[int(np.argmax([np.mean(returns[z]) for z in tried]))]


def select_with_budget(strategy: str, budget: int, latents: Sequence[int],
                       run: Callable[[list[tuple[int, int]]], Sequence[float]], *,
                       ucb_c: float = UCB_C) -> dict:
    """Chooses a latent spending at most ``budget`` selection episodes.

    ``run(pairs)`` rolls out one episode per ``(latent, episode index)`` pair and returns their
    returns; latent z's episodes are always asked for in order (index 0, 1, 2, ...), so the
    index, hence the seed, of an episode does not depend on the strategy. Strategies
    (docs/protocol.md, "Budgeted selection"):

    - ``exhaustive``: every latent ``budget // K`` episodes, in one call (the default
      protocol's layout); the highest mean is selected.
    - ``halving`` (successive halving, Karnin et al. 2013; Jamieson & Talwalkar 2016): rounds
      over the surviving latents S, ``ceil(log2 K)`` of them planned; each round gives every
      survivor ``max(1, left // (|S| × rounds left))`` more episodes (``left``: the budget not
      yet spent), then keeps the ``ceil(|S| / 2)`` with the highest means over all their
      episodes. A round that cannot give every survivor one episode is not started. The
      survivor with the highest mean is selected.
    - ``ucb`` (UCB1, Auer et al. 2002): every latent once, then, until the budget is spent, the
      latent with the highest ``m̃_z + ucb_c × sqrt(ln t / n_z)``: ``t`` episodes spent so far,
      ``n_z`` latent z's, ``m̃_z`` its mean return min-max normalised by the range of every
      selection return observed so far at this level (0 for all when the range is 0); the
      latent with the highest (raw) mean is selected.

    A budget below K (``halving``, ``ucb``) tries the first ``budget`` latents once each and
    selects the best of them; with one latent, ``halving`` and ``ucb`` select it and spend
    nothing. Ties go to the first latent in ``latents`` order. Returns the selected latent, the
    episodes spent per latent, their returns and means (None: never tried) and the order in
    which the ``[latent, episode]`` pairs were spent.
    """
    latents = [int(z) for z in latents]
    if not latents:
        raise ValueError("no latents to select from")
    check_budget(strategy, budget, len(latents))
    budget = int(budget)
    returns: dict[int, list[float]] = {z: [] for z in latents}
    order: list[list[int]] = []

    def spend(zs: Sequence[int], n: int) -> None:
        pairs = [(z, len(returns[z]) + i) for z in zs for i in range(n)]
        if len(order) + len(pairs) > budget:  # the strategies below never ask for this
            raise AssertionError(f"selection would spend {len(order) + len(pairs)} > {budget}")
        values = np.asarray(run(pairs), dtype=np.float64)
        if values.shape != (len(pairs),):
            raise ValueError(f"run() returned {values.shape} returns for {len(pairs)} episodes")
        for (z, _), value in zip(pairs, values, strict=True):
            returns[z].append(float(value))
        order.extend([z, e] for z, e in pairs)

    k = len(latents)
    if strategy == "exhaustive":
        spend(latents, budget // k)
        selected = _best(latents, returns)
    elif k == 1:
        selected = latents[0]
    elif budget < k:
        spend(latents[:budget], 1)
        selected = _best(latents, returns)
    elif strategy == "halving":
        survivors = list(latents)
        rounds_left = math.ceil(math.log2(k))
        while len(survivors) > 1:
            left = budget - len(order)
            n = max(1, left // (len(survivors) * max(rounds_left, 1)))
            if n * len(survivors) > left:
                break
            spend(survivors, n)
            rounds_left -= 1
            ranked = sorted(survivors, key=lambda z: -float(np.mean(returns[z])))  # stable
            keep = set(ranked[:math.ceil(len(survivors) / 2)])
            survivors = [z for z in survivors if z in keep]
        selected = _best(survivors, returns)
    else:  # ucb
        spend(latents, 1)
        while len(order) < budget:
            observed = np.concatenate([returns[z] for z in latents])
            lo, hi = float(observed.min()), float(observed.max())
            means = np.array([np.mean(returns[z]) for z in latents])
            scaled = (means - lo) / (hi - lo) if hi > lo else np.zeros(k)
            counts = np.array([len(returns[z]) for z in latents], dtype=np.float64)
            index = scaled + ucb_c * np.sqrt(math.log(len(order)) / counts)
            spend([latents[int(np.argmax(index))]], 1)
        selected = _best(latents, returns)
    return {
        "strategy": strategy,
        "budget": budget,
        "selected_latent": int(selected),
        "episodes": [len(returns[z]) for z in latents],
        "returns": [returns[z] for z in latents],
        "means": [float(np.mean(returns[z])) if returns[z] else None for z in latents],
        "order": order,
        "spent": len(order),
    }


def rollout_batch(
    envs: Sequence[dm_env.Environment],
    policy: Any,
    latents: Sequence[int],
    *,
    deterministic: bool = True,
    max_steps: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Runs one episode in each env in lock-step; returns (returns[N], lengths[N])."""
    n = len(envs)
    latents = np.asarray(latents, dtype=np.int64)
    if latents.shape != (n,):
        raise ValueError(f"need one latent per environment, got {latents.shape} for {n} envs")
    timesteps = [env.reset() for env in envs]
    obs = np.stack([policy.flatten(ts.observation) for ts in timesteps])
    returns = np.zeros(n)
    lengths = np.zeros(n, dtype=np.int64)
    running = np.ones(n, dtype=bool)
    steps = 0
    while running.any():
        idx = np.flatnonzero(running)
        actions = np.asarray(policy.act(obs[idx], latents[idx], deterministic=deterministic))
        for j, i in enumerate(idx):
            ts = envs[i].step(actions[j])
            returns[i] += ts.reward
            lengths[i] += 1
            if ts.last():
                running[i] = False
            else:
                obs[i] = policy.flatten(ts.observation)
        steps += 1
        if max_steps is not None and steps >= max_steps:
            break
    return returns, lengths


def run_episodes(cache: EnvCache, level: float, policy: Any, latents: Sequence[int],
                 seeds: Sequence[int], max_batch: int = 8, *, deterministic: bool = True,
                 ) -> tuple[np.ndarray, np.ndarray]:
    """One episode per (latent, seed), in lock-step batches of reused envs (deterministic
    actions unless ``deterministic=False``: then the policy's own sampling noise).

    Where the level's environments are seed-free (``env.seed_free_episodes``: nav2d) and the
    actions deterministic, every episode of a latent is the same episode: each latent runs once
    and its return and length stand for all its seeds (the same seeds, selections and lengths
    as running them all, tests/test_evaluation.py; a real policy's copies, each run in its own
    batch, would differ only in the last bits of the batched policy call)."""
    latents = [int(z) for z in latents]
    seeds = [int(s) for s in seeds]
    if deterministic and len(set(latents)) < len(latents) and cache.seed_free(level, seeds[0]):
        first = {}
        for i, z in enumerate(latents):
            first.setdefault(z, i)
        unique = list(first)
        r, n = _run_batches(cache, level, policy, unique, [seeds[first[z]] for z in unique],
                            max_batch, deterministic)
        where = [unique.index(z) for z in latents]
        return r[where], n[where]
    return _run_batches(cache, level, policy, latents, seeds, max_batch, deterministic)


def _run_batches(cache, level, policy, latents, seeds, max_batch, deterministic):
    returns, lengths = [], []
    for i in range(0, len(seeds), max_batch):
        envs = cache.get(level, seeds[i:i + max_batch])
        r, n = rollout_batch(envs, policy, latents[i:i + max_batch],
                             deterministic=deterministic)
        cache.release(level, envs)
        returns.append(r)
        lengths.append(n)
    return np.concatenate(returns), np.concatenate(lengths)


def evaluate_level(
    make_env: Callable[[float, int], dm_env.Environment],
    policy: Any,
    level: float,
    level_index: int,
    *,
    n_select: int = 5,
    n_report: int = 5,
    seed: int = 0,
    latents: Sequence[int] | None = None,
    cache: EnvCache | None = None,
    max_batch: int = 8,
) -> dict:
    """Selection then reporting at one perturbation level. Returns a JSON-ready dict.

    Episodes run in lock-step batches of at most ``max_batch`` environments, which are reused
    (reseeded) batch after batch when they support it (see ``EnvCache``).
    """
    cache = cache or EnvCache(make_env)
    if n_select < 1 or n_report < 1:
        raise ValueError(f"n_select and n_report must be >= 1, got {n_select}, {n_report}")
    latent_ids = list(range(policy.num_latents)) if latents is None else [int(z) for z in latents]
    # Selection: every latent, n_select episodes each, all in one lock-step batch.
    sel_latents = [z for z in latent_ids for _ in range(n_select)]
    sel_seeds = [episode_seed(seed, level_index, SELECT_PHASE, z, e)
                 for z in latent_ids for e in range(n_select)]
    sel_returns, sel_lengths = run_episodes(cache, level, policy, sel_latents, sel_seeds,
                                         max_batch)
    per_latent = sel_returns.reshape(len(latent_ids), n_select)
    means = per_latent.mean(axis=1)
    best = int(np.argmax(means))
    selected = latent_ids[best]
    # Reporting: fresh episodes (seeds from the report phase) of the selected latent.
    rep_seeds, rep_returns, rep_lengths = _report(cache, level, level_index, policy, selected,
                                                  n_report, seed, max_batch)
    return {
        "level": float(level),
        "latents": latent_ids,
        "select_returns": per_latent.tolist(),
        "select_means": means.tolist(),
        "select_seeds": sel_seeds,
        "selected_latent": selected,
        "report_returns": rep_returns.tolist(),
        "report_lengths": rep_lengths.tolist(),
        "report_seeds": rep_seeds,
        "reported_return": float(rep_returns.mean()),
        "env_steps": int(sel_lengths.sum() + rep_lengths.sum()),
    }


def _report(cache, level, level_index, policy, selected, n_report, seed, max_batch):
    """The reporting phase: ``n_report`` fresh episodes (report-phase seeds) of the selected
    latent; ``(seeds, returns, lengths)``."""
    seeds = [episode_seed(seed, level_index, REPORT_PHASE, selected, e) for e in range(n_report)]
    returns, lengths = run_episodes(cache, level, policy, [selected] * n_report, seeds,
                                    max_batch)
    return seeds, returns, lengths


def evaluate_level_budgeted(
    make_env: Callable[[float, int], dm_env.Environment],
    policy: Any,
    level: float,
    level_index: int,
    *,
    selection: str,
    budget: int,
    n_report: int = 5,
    seed: int = 0,
    latents: Sequence[int] | None = None,
    cache: EnvCache | None = None,
    max_batch: int = 8,
    ucb_c: float = UCB_C,
) -> dict:
    """``evaluate_level`` with a budgeted selection phase (``select_with_budget``): at most
    ``budget`` selection episodes in all, chosen by the strategy ``selection``; the e-th episode
    of latent z has the seed ``episode_seed(seed, level_index, SELECT_PHASE, z, e)``, as in
    ``evaluate_level``. Reporting is unchanged: ``n_report`` fresh episodes of the selected
    latent. ``select_returns`` and ``select_seeds`` hold one list per latent (as long as its
    ``select_episodes``), ``select_means`` None for a latent never tried, ``select_order`` the
    ``[latent, episode]`` pairs in the order they were spent."""
    cache = cache or EnvCache(make_env)
    if n_report < 1:
        raise ValueError(f"n_report must be >= 1, got {n_report}")
    latent_ids = list(range(policy.num_latents)) if latents is None else [int(z) for z in latents]
    steps = [0]

    def run(pairs):
        seeds = [episode_seed(seed, level_index, SELECT_PHASE, z, e) for z, e in pairs]
        returns, lengths = run_episodes(cache, level, policy, [z for z, _ in pairs], seeds,
                                        max_batch)
        steps[0] += int(lengths.sum())
        return returns

    chosen = select_with_budget(selection, budget, latent_ids, run, ucb_c=ucb_c)
    selected = chosen["selected_latent"]
    rep_seeds, rep_returns, rep_lengths = _report(cache, level, level_index, policy, selected,
                                                  n_report, seed, max_batch)
    return {
        "level": float(level),
        "latents": latent_ids,
        "selection": selection,
        "budget": int(budget),
        "select_episodes": chosen["episodes"],
        "select_spent": chosen["spent"],
        "select_returns": chosen["returns"],
        "select_means": chosen["means"],
        "select_seeds": [[episode_seed(seed, level_index, SELECT_PHASE, z, e) for e in range(n)]
                         for z, n in zip(latent_ids, chosen["episodes"], strict=True)],
        "select_order": chosen["order"],
        "selected_latent": selected,
        "report_returns": rep_returns.tolist(),
        "report_lengths": rep_lengths.tolist(),
        "report_seeds": rep_seeds,
        "reported_return": float(rep_returns.mean()),
        "env_steps": steps[0] + int(rep_lengths.sum()),
    }


_WORKER: dict[str, Any] = {}


def _worker_init(make_env, make_policy, num_threads: int, parent_pid: int | None = None) -> None:
    # first of all: a worker ends with its parent, SIGKILL of the parent included (it would
    # otherwise finish its level, holding its policy's memory, for nobody)
    if parent_pid is not None:
        processes.die_with_parent(parent_pid)
    import torch

    torch.set_num_threads(num_threads)
    _WORKER["make_env"] = make_env
    _WORKER["cache"] = EnvCache(make_env)  # one per worker: its environments serve every level
    _WORKER["policy"] = make_policy()


def worker_pool(workers: int, make_env, make_policy) -> futures.ProcessPoolExecutor:
    """The evaluation's worker processes (spawned, one torch thread each), each with its own
    environment cache and policy (``make_policy()``); each dies with this process
    (``smerl_dmc.processes.die_with_parent``: no orphaned worker outlives a killed parent)."""
    ctx = multiprocessing.get_context("spawn")
    return futures.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init,
                                       initargs=(make_env, make_policy, 1, os.getpid()))


def _level(make_env, policy, level, level_index, cache, kwargs) -> dict:
    """One level: the default protocol, or the budgeted one when ``kwargs`` name a selection."""
    fn = evaluate_level_budgeted if "selection" in kwargs else evaluate_level
    return fn(make_env, policy, level, level_index, cache=cache, **kwargs)


def _evaluate_level_in_worker(level, level_index, kwargs):
    return _level(_WORKER["make_env"], _WORKER["policy"], level, level_index,
                  _WORKER["cache"], kwargs)


def evaluate_perturbation(
    make_env: Callable[[float, int], dm_env.Environment],
    levels: Sequence[float],
    *,
    policy: Any = None,
    make_policy: Callable[[], Any] | None = None,
    n_select: int = 5,
    n_report: int = 5,
    seed: int = 0,
    workers: int | None = None,
    progress: Callable[[int, int, dict], None] | None = None,
    max_batch: int = 8,
    selection: str | None = None,
    budget: int | None = None,
    ucb_c: float = UCB_C,
) -> dict:
    """The whole protocol over a level grid.

    Give either ``policy`` (evaluated in this process) or ``make_policy`` (a picklable factory; the
    levels are then spread over ``workers`` processes, default ``os.cpu_count()``).
    ``progress(done, total, level_result)`` is called as levels finish. ``max_batch``: the
    most environments a lock-step batch runs (see ``evaluate_level``). ``selection`` (a
    strategy of ``SELECTION_STRATEGIES``) with ``budget``: the budgeted selection phase
    (``evaluate_level_budgeted``; ``n_select`` is then unused); None, the default protocol,
    whose output is unchanged by these arguments.
    """
    if (policy is None) == (make_policy is None):
        raise ValueError("give exactly one of policy= or make_policy=")
    if (selection is None) != (budget is None):
        raise ValueError("give selection= and budget= together (or neither)")
    levels = [float(x) for x in levels]
    kwargs = dict(n_select=n_select, n_report=n_report, seed=seed, max_batch=max_batch)
    if selection is not None:
        kwargs = dict(selection=selection, budget=budget, n_report=n_report, seed=seed,
                      max_batch=max_batch, ucb_c=ucb_c)
    start = time.perf_counter()
    results: list[dict | None] = [None] * len(levels)
    if policy is not None:
        cache = EnvCache(make_env)
        for i, level in enumerate(levels):
            results[i] = _level(make_env, policy, level, i, cache, kwargs)
            if progress:
                progress(i + 1, len(levels), results[i])
    else:
        workers = workers or os.cpu_count() or 1
        workers = max(1, min(workers, len(levels)))
        with worker_pool(workers, make_env, make_policy) as pool:
            jobs = {pool.submit(_evaluate_level_in_worker, level, i, kwargs): i
                    for i, level in enumerate(levels)}
            for done, job in enumerate(futures.as_completed(jobs), start=1):
                i = jobs[job]
                results[i] = job.result()
                if progress:
                    progress(done, len(levels), results[i])
    seconds = time.perf_counter() - start
    env_steps = int(sum(r["env_steps"] for r in results))
    out = {
        "levels": levels,
        "n_select": n_select,
        "n_report": n_report,
        "seed": seed,
        "per_level": results,
        "selected_latent": [r["selected_latent"] for r in results],
        "reported_return": [r["reported_return"] for r in results],
        "select_means": [r["select_means"] for r in results],
        "env_steps": env_steps,
        "seconds": seconds,
        "env_steps_per_second": env_steps / max(seconds, 1e-9),
    }
    if selection is not None:
        del out["n_select"]
        out.update({"selection": selection, "budget": int(budget),
                    "select_episodes": [r["select_episodes"] for r in results]})
        if selection == "ucb":
            out["ucb_c"] = float(ucb_c)
    return out
