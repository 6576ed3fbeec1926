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


def _import_wrappers():
    try:
        from gymnasium.wrappers import FlattenObservation
        from shimmy.dm_control_compatibility import DmControlCompatibilityV0
    except ImportError as err:
        raise ImportError(f"{_MISSING} ({err})") from err
    return DmControlCompatibilityV0, FlattenObservation


def make(name: str, *, perturbation: str | None = None, level: float = 0.0,
         seed: int | None = None, flatten: bool = True, **options: Any):
    """A ``gymnasium.Env`` of task ``name`` (arguments as ``tasks.load``, the locomotion tasks'
    ``robot="dm" | "gym"`` included; see module docstring).

    ``env.reset(seed=s)`` reseeds the wrapped environment's random state (shimmy's behaviour);
    ``env.unwrapped._env`` is the underlying ``tasks.load`` environment.
    """
    compat, flatten_obs = _import_wrappers()
    dm_env = registry.load(name, perturbation=perturbation, level=level, seed=seed, **options)
    env = compat(dm_env)
    return flatten_obs(env) if flatten else env
