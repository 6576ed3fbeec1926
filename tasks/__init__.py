"""The SMERL task suite on dm_control composer.

Public API (docs/interfaces.md, docs/tasks.md):

- ``load(name, *, perturbation=None, level=0.0, seed=None, **options) -> dm_env.Environment``
- ``TASKS``, ``PERTURBATIONS[name]``, ``levels(name, perturbation, robot="dm")``,
  ``options(name, pert)``; the locomotion tasks' ``robot`` option (``"dm"`` | ``"gym"``)
- building blocks for other code: the task classes, robots, the ``Perturbation`` hook base
  class and the two environment backends;
- the RARL adversary (tasks/adversary.py): ``load(..., adversary=bound)`` or
  ``attach_adversary(env, bound)`` installs an ``AdversaryHook`` as ``env.adversary``.
"""

from tasks.adversary import (
    ADVERSARY_AXES,
    ADVERSARY_BODIES,
    GYM_ADVERSARY_BODIES,
    ROBOT_ADVERSARY_BODIES,
    AdversaryHook,
)
from tasks.adversary import attach as attach_adversary
from tasks.environment import ComposerEnvironment, FastEnvironment
from tasks.locomotion import CheetahGoal, HopperVelocity, LocomotionVelocity, WalkerVelocity
from tasks.navigation import Nav2D
from tasks.perturbations import (
    BARRIER_SIDES,
    FORCE_CALIBRATION,
    FORCE_MODES,
    GYM_FORCE_CALIBRATION,
    GYM_LEVELS,
    GYM_MOTOR_FAILURE_ACTUATORS,
    LEVELS,
    MOTOR_FAILURE_ACTUATORS,
    OBSTACLE_SIZE_SCALE,
    OBSTACLE_X,
    ROBOT_FORCE_CALIBRATION,
    ROBOT_LEVELS,
    ROBOT_MOTOR_FAILURE_ACTUATORS,
    WALL_LAYOUTS,
    BarrierPerturbation,
    ForcePerturbation,
    MotorPerturbation,
    ObstaclePerturbation,
    Perturbation,
    WallPerturbation,
)
from tasks.registry import (
    BACKENDS,
    PERTURBATIONS,
    ROBOT_TASKS,
    TASKS,
    levels,
    load,
    options,
    reference_returns,
)
from tasks.robots import (
    GYM_ROBOTS,
    ROBOT_KINDS,
    ROBOTS,
    ROBOTS_BY_KIND,
    PointRobot,
    RobotSpec,
    SuiteRobot,
)

__all__ = [
    "ADVERSARY_AXES",
    "BARRIER_SIDES",
    "ADVERSARY_BODIES",
    "AdversaryHook",
    "BarrierPerturbation",
    "BACKENDS",
    "FORCE_CALIBRATION",
    "FORCE_MODES",
    "GYM_ADVERSARY_BODIES",
    "GYM_FORCE_CALIBRATION",
    "GYM_LEVELS",
    "GYM_MOTOR_FAILURE_ACTUATORS",
    "GYM_ROBOTS",
    "LEVELS",
    "MOTOR_FAILURE_ACTUATORS",
    "OBSTACLE_SIZE_SCALE",
    "OBSTACLE_X",
    "PERTURBATIONS",
    "ROBOTS",
    "ROBOTS_BY_KIND",
    "ROBOT_ADVERSARY_BODIES",
    "ROBOT_FORCE_CALIBRATION",
    "ROBOT_KINDS",
    "ROBOT_LEVELS",
    "ROBOT_MOTOR_FAILURE_ACTUATORS",
    "ROBOT_TASKS",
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
    "attach_adversary",
    "levels",
    "load",
    "options",
    "reference_returns",
]
