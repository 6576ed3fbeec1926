"""Gymnasium access to the task suite (through shimmy), e.g. for Stable-Baselines3.

    import tasks.gym
    env = tasks.gym.make("cheetah_goal", seed=0)               # a gymnasium.Env
    env = tasks.gym.make("cheetah_goal", perturbation="force", level=500.0)
    env = tasks.gym.make("hopper_velocity", robot="gym", seed=0)  # the paper's Gym hopper

    from stable_baselines3 import SAC
    SAC("MlpPolicy", env).learn(10_000)

``make`` builds ``tasks.load(name, perturbation=..., level=..., seed=..., **options)`` and wraps
it in shimmy's ``DmControlCompatibilityV0`` (dm_env -> Gymnasium: Dict observation space, Box
action space, ``terminated`` on a zero discount, ``truncated`` at the time limit) and, with
``flatten=True`` (default), ``gymnasium.wrappers.FlattenObservation`` (one float vector, what
SB3's ``MlpPolicy`` needs; keys in sorted order, Gymnasium's Dict convention).

Between the two, a ``TaskEnv`` wrapper keeps Gymnasium's conventions that shimmy does not:

- ``env.reset(options={"level": L})`` moves the environment to level ``L`` of its perturbation
  before the reset (``tasks.load``'s ``set_level``: the episode, and every later one, is then
  that of an environment built at ``L``; ValueError outside the level grid's range, without a
  perturbation, or for a perturbation whose level shapes the model, e.g. nav2d's walls).
  ``RESET_OPTIONS`` lists the options; any other key is refused with a ValueError naming them
  (shimmy ignores ``options``). ``options=None`` or ``{}`` is a plain reset.
- ``step`` after the episode ended (``terminated`` or ``truncated`` returned, no ``reset``
  since) warns once through ``gymnasium.logger.warn`` (a ``UserWarning``), as Gymnasium's own
  environments do (CartPole's "You are calling 'step()' even though this environment has
  already returned terminated = True"); the step itself is dm_env's: the wrapped environment
  starts a new episode.

``shimmy`` is optional: ``pip install shimmy imageio`` (shimmy imports Gymnasium's MuJoCo
renderer, which needs ``imageio``); ``gymnasium`` is a core dependency (its package data holds
the Gym robot models, ``robot="gym"``). The training stack of this project does not use
shimmy.
"""

from __future__ import annotations

from typing import Any

import tasks.registry as registry

_MISSING = ("tasks.gym needs the optional packages shimmy and gymnasium (and imageio, which "
            "shimmy's import needs): pip install shimmy gymnasium imageio")


#: what ``reset(options=...)`` takes (module docstring)
RESET_OPTIONS = ("level",)


def _import_wrappers():
    try:
        from gymnasium.wrappers import FlattenObservation
        from shimmy.dm_control_compatibility import DmControlCompatibilityV0
    except ImportError as err:
        raise ImportError(f"{_MISSING} ({err})") from err
    return DmControlCompatibilityV0, FlattenObservation


def _task_wrapper():
    import gymnasium

    class TaskEnv(gymnasium.Wrapper):
        """Reset options applied or refused, and a warning for a step after the episode's end
        (module docstring)."""

        def __init__(self, env):
            super().__init__(env)
            self._ended: str | None = None  # "terminated" / "truncated" until the next reset

        def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
            if options is not None and not isinstance(options, dict):
                raise ValueError(f"reset options must be a dict; got {options!r}; valid keys: "
                                 + ", ".join(RESET_OPTIONS))
            options = dict(options or {})
            unknown = sorted(set(options) - set(RESET_OPTIONS), key=str)
            if unknown:
                raise ValueError(f"unknown reset option(s) {', '.join(map(repr, unknown))}; "
                                 f"valid: {', '.join(RESET_OPTIONS)}")
            if "level" in options:
                self.env.unwrapped._env.set_level(options["level"])
            self._ended = None
            return self.env.reset(seed=seed)

        def step(self, action):
            if self._ended is not None:
                gymnasium.logger.warn(
                    f"You are calling 'step()' even though this environment has already "
                    f"returned {self._ended} = True. You should always call 'reset()' once you "
                    f"receive '{self._ended} = True' -- any further steps are undefined "
                    "behavior (this one starts a new episode of the wrapped dm_env).")
            obs, reward, terminated, truncated, info = self.env.step(action)
            self._ended = ("terminated" if terminated else "truncated" if truncated else None)
            return obs, reward, terminated, truncated, info

    return TaskEnv


def make(name: str, *, perturbation: str | None = None, level: float = 0.0,
         seed: int | None = None, flatten: bool = True, **options: Any):
    """A ``gymnasium.Env`` of task ``name`` (arguments as ``tasks.load``, the locomotion tasks'
    ``robot="dm" | "gym"`` included; see module docstring).

    ``env.reset(seed=s)`` reseeds the wrapped environment's random state (shimmy's behaviour),
    ``env.reset(options={"level": L})`` moves it to level ``L`` (``RESET_OPTIONS``);
    ``env.unwrapped._env`` is the underlying ``tasks.load`` environment.
    """
    compat, flatten_obs = _import_wrappers()
    dm_env = registry.load(name, perturbation=perturbation, level=level, seed=seed, **options)
    env = _task_wrapper()(compat(dm_env))
    return flatten_obs(env) if flatten else env
