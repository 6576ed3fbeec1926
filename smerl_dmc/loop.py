"""EnvironmentLoop: steps a dm_env environment and an Acme-style agent, one update per step.

    loop = EnvironmentLoop(env, agent, on_episode=CsvLogger(workdir / "metrics.csv").write)
    episodes = loop.run(50_000)                 # list of per-episode metric dicts
    checkpoint.save(path, loop.state_dict())    # agent + environment + loop: resumable

``run(num_steps)`` continues where the previous call stopped (also mid-episode), so
``run(n); run(m)`` equals ``run(n + m)``, and so does ``run(n)``, save, load in a new process,
``run(m)``: ``state_dict()`` holds the agent's state, the environment's (``env.get_state()``),
the last timestep and the loop's counters and running means.

Each finished episode gives one flat dict (see smerl_dmc.metrics): the loop's own counters
(``episode``, ``env_steps``, ``episode_length``, ``task_return``), the agent's ``last_episode``
summary when it has one (latent, gate_open, intrinsic_return, ...), the means of the dicts
``agent.update()`` returned during the episode (losses, temperature, ...; NaN before learning
starts, for the keys the agent declares in ``agent.stat_keys``), ``updates`` (how many of those
there were), ``steps_per_second`` (env steps incl. updates per wall-clock second during the
episode) and ``wall_time`` (seconds spent in run()).

Divergence is caught where it shows first: with ``check_finite`` (the default), a non-finite
action, an infinite value in ``update()``'s dict, or a NaN in one of the keys the agent declares
always finite (``agent.finite_stat_keys``) raises ``NonFiniteError`` naming the env step and the
quantity, before the step's episode row is produced. The checks read values the loop already
holds (no random numbers, no extra device synchronisation).
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import dm_env
import numpy as np

from smerl_dmc.metrics import MeanAccumulator

EpisodeCallback = Callable[[dict[str, Any]], Any]


class NonFiniteError(ArithmeticError):
    """Training diverged: ``quantity`` (an action, a loss, a parameter) was ``value`` (NaN or
    infinite) at env step ``step`` (1-based: the step being taken)."""

    def __init__(self, step: int, quantity: str, value: Any):
        self.step, self.quantity, self.value = int(step), str(quantity), value
        super().__init__(f"{quantity} is {value} at env step {step}")


def _first_nonfinite(action: np.ndarray):
    flat = np.asarray(action, dtype=np.float64).ravel()
    return flat[~np.isfinite(flat)][0]


def _encode_timestep(ts: dm_env.TimeStep | None) -> dict | None:
    if ts is None:
        return None
    obs = ts.observation
    if isinstance(obs, Mapping):
        obs = {"mapping": True, "items": {k: np.array(v, copy=True) for k, v in obs.items()}}
    else:
        obs = {"mapping": False, "items": np.array(obs, copy=True)}
    return {"step_type": int(ts.step_type), "reward": ts.reward, "discount": ts.discount,
            "observation": obs}


def _decode_timestep(state: dict | None) -> dm_env.TimeStep | None:
    if state is None:
        return None
    obs = state["observation"]
    observation = (collections.OrderedDict(obs["items"]) if obs["mapping"] else obs["items"])

    def scalar(v):
        return v if v is None or isinstance(v, float) else np.asarray(v)[()]

    return dm_env.TimeStep(dm_env.StepType(state["step_type"]), scalar(state["reward"]),
                           scalar(state["discount"]), observation)


class EnvironmentLoop:
    """Runs ``agent`` on ``env``: observe_first / select_action / observe / update each step."""

    def __init__(self, env: dm_env.Environment, agent, *,
                 on_episode: EpisodeCallback | None = None, check_finite: bool = True):
        self.env = env
        self.agent = agent
        self.on_episode = on_episode
        self.check_finite = bool(check_finite)
        self._finite_keys = frozenset(getattr(agent, "finite_stat_keys", ()))
        self.env_steps = 0
        self.episodes = 0
        self.wall_time = 0.0
        self._timestep: dm_env.TimeStep | None = None
        self._episode_return = 0.0
        self._episode_length = 0
        self._episode_updates = 0
        self._episode_wall = 0.0
        self._episode_steps_timed = 0
        self._t_last = time.perf_counter()
        self._update_means = MeanAccumulator()
        # Keys of update()'s dicts, known before learning starts if the agent declares them.
        self._update_keys: tuple[str, ...] = tuple(getattr(agent, "stat_keys", ()))

    def run(self, num_steps: int) -> list[dict[str, Any]]:
        """Take ``num_steps`` environment steps; returns the episodes finished meanwhile."""
        finished = []
        agent = self.agent
        self.start_clock()
        for _ in range(int(num_steps)):
            observation = self.begin_step()
            self.step(agent.select_action(observation))
            row = self.end_step(agent.update())
            if row is not None:
                finished.append(row)
        self.stop_clock()
        return finished

    # A step in three phases, so that a population (agents/population.py) can act for all its
    # members at once between the first two and update them all at once between the last two.
    def start_clock(self) -> None:
        """Starts counting wall time (``run`` does; a caller driving the phases does too)."""
        self._t_last = time.perf_counter()

    def stop_clock(self) -> None:
        now = time.perf_counter()
        self._episode_wall += now - self._t_last
        self.wall_time += now - self._t_last
        self._t_last = now

    def begin_step(self):
        """Starts an episode when none is running; returns the observation to act on."""
        if self._timestep is None or self._timestep.last():
            self._timestep = self.env.reset()
            self.agent.observe_first(self._timestep)
            self._episode_return, self._episode_length, self._episode_updates = 0.0, 0, 0
            self._episode_wall, self._episode_steps_timed = 0.0, 0
            self._update_means.reset()
        return self._timestep.observation

    def step(self, action: np.ndarray) -> None:
        """Steps the environment with ``action`` and lets the agent observe the transition."""
        if self.check_finite and not np.isfinite(action).all():
            raise NonFiniteError(self.env_steps + 1, "action", _first_nonfinite(action))
        self._timestep = self.env.step(action)
        self.agent.observe(action, self._timestep)

    def end_step(self, stats: Mapping[str, Any] | None) -> dict[str, Any] | None:
        """Counts the step with the update's statistics (None before learning); returns the
        episode's row when the step ended it (and calls ``on_episode``)."""
        if stats:
            if self.check_finite:
                self._check_stats(stats)
            self._episode_updates += 1
            self._update_means.add(stats)
            if not self._update_keys:
                self._update_keys = tuple(stats)
        self.env_steps += 1
        self._episode_length += 1
        self._episode_steps_timed += 1
        self._episode_return += float(self._timestep.reward or 0.0)
        if not self._timestep.last():
            return None
        self.stop_clock()
        row = self._episode_row()
        if self.on_episode is not None:
            self.on_episode(row)
        return row

    def _check_stats(self, stats: Mapping[str, Any]) -> None:
        for key, value in stats.items():
            value = float(value)
            if math.isinf(value) or (value != value and key in self._finite_keys):
                raise NonFiniteError(self.env_steps + 1, key, value)

    def _episode_row(self) -> dict[str, Any]:
        self.episodes += 1
        row: dict[str, Any] = {"episode": self.episodes, "env_steps": self.env_steps,
                               "episode_length": self._episode_length,
                               "task_return": self._episode_return}
        summary = getattr(self.agent, "last_episode", None)
        if summary:
            row.update(summary)
        row["updates"] = self._episode_updates
        row.update(self._update_means.means(self._update_keys))
        row["steps_per_second"] = (self._episode_steps_timed / self._episode_wall
                                   if self._episode_wall > 0 else float("nan"))
        row["wall_time"] = self.wall_time
        return row

    # ----------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        get_state = getattr(self.env, "get_state", None)
        if get_state is None:
            raise TypeError(f"{type(self.env).__name__} has no get_state(): the environment "
                            "cannot be checkpointed, so the loop cannot either")
        return {
            "kind": "EnvironmentLoop",
            "agent": self.agent.state_dict(),
            "env": get_state(),
            "timestep": _encode_timestep(self._timestep),
            "counters": {"env_steps": self.env_steps, "episodes": self.episodes,
                         "wall_time": self.wall_time},
            "episode": {"return": self._episode_return, "length": self._episode_length,
                        "updates": self._episode_updates},
            "update_means": self._update_means.state_dict(),
            "update_keys": list(self._update_keys),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if not isinstance(state, Mapping) or state.get("kind") != "EnvironmentLoop":
            from smerl_dmc.checkpoint import CheckpointError
            raise CheckpointError("the checkpoint does not hold an EnvironmentLoop state")
        self.agent.load_state_dict(state["agent"])
        self.env.set_state(state["env"])
        self._timestep = _decode_timestep(state["timestep"])
        counters = state["counters"]
        self.env_steps = int(counters["env_steps"])
        self.episodes = int(counters["episodes"])
        self.wall_time = float(counters["wall_time"])
        self._episode_return = float(state["episode"]["return"])
        self._episode_length = int(state["episode"]["length"])
        self._episode_updates = int(state["episode"]["updates"])
        self._episode_wall, self._episode_steps_timed = 0.0, 0
        self._update_means.load_state_dict(state["update_means"])
        self._update_keys = tuple(state["update_keys"])
