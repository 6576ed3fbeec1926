"""The SMERL task suite on dm_control composer.

Public API (docs/interfaces.md, docs/tasks.md):

- ``load(name, *, perturbation=None, level=0.0, seed=None, **options) -> dm_env.Environment``
- ``TASKS``, ``PERTURBATIONS[name]``, ``levels(name, perturbation)``, ``options(name, pert)``
- building blocks for other code (e.g. a RARL adversary hook): the task classes, robots, the
  ``Perturbation`` hook base class and the two environment backends.
"""

from tasks.environment import ComposerEnvironment, FastEnvironment
from tasks.locomotion import CheetahGoal, HopperVelocity, LocomotionVelocity, WalkerVelocity
from tasks.navigation import Nav2D
from tasks.perturbations import (
    FORCE_CALIBRATION,
    FORCE_MODES,
    LEVELS,
    MOTOR_FAILURE_ACTUATORS,
    OBSTACLE_X,
    WALL_LAYOUTS,
    ForcePerturbation,
    MotorPerturbation,
    ObstaclePerturbation,
    Perturbation,
    WallPerturbation,
)
from tasks.registry import BACKENDS, PERTURBATIONS, TASKS, levels, load, options
from tasks.robots import ROBOTS, PointRobot, RobotSpec, SuiteRobot

__all__ = [
    "BACKENDS",
    "FORCE_CALIBRATION",
    "FORCE_MODES",
    "LEVELS",
    "MOTOR_FAILURE_ACTUATORS",
    "OBSTACLE_X",
    "PERTURBATIONS",
    "ROBOTS",
    "TASKS",
    "WALL_LAYOUTS",
    "CheetahGoal",
    "ComposerEnvironment",
    "FastEnvironment",
    "ForcePerturbation",
    "HopperVelocity",
    "LocomotionVelocity",
    "MotorPerturbation",
    "Nav2D",
    "ObstaclePerturbation",
    "Perturbation",
    "PointRobot",
    "RobotSpec",
    "SuiteRobot",
    "WalkerVelocity",
    "WallPerturbation",
    "levels",
    "load",
    "options",
]
