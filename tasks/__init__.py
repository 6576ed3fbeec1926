"""The SMERL task suite on dm_control composer.

Public API (docs/interfaces.md, docs/tasks.md):

- ``load(name, *, perturbation=None, level=0.0, seed=None, **options) -> dm_env.Environment``
- ``TASKS``, ``PERTURBATIONS[name]``, ``levels(name, perturbation, robot="dm")``,
  ``options(name, pert)``; the locomotion tasks' ``robot`` option (``"dm"`` | ``"gym"``)
- ``spec(name)``: the task's ``TaskSpec`` (tasks/specs.py): its episode length, robots (their
  facts: ``RobotFacts``, tasks/robots.py), level grids, perturbation anchors and plot geometry;
- building blocks for other code: the task classes, robots, the ``Perturbation`` hook base
  class and the two environment backends;
- the RARL adversary (tasks/adversary.py): ``load(..., adversary=bound)`` or
  ``attach_adversary(env, bound)`` installs an ``AdversaryHook`` as ``env.adversary``.
"""

from tasks.adversary import AdversaryHook
from tasks.adversary import attach as attach_adversary
from tasks.environment import ComposerEnvironment, FastEnvironment
from tasks.locomotion import CheetahGoal, HopperVelocity, LocomotionVelocity, WalkerVelocity
from tasks.navigation import Nav2D
from tasks.perturbations import (
    BARRIER_SIDES,
    FORCE_MODES,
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
    SPECS,
    TASKS,
    levels,
    load,
    options,
    reference_returns,
    spec,
)
from tasks.robots import (
    GYM_ROBOTS,
    POINT,
    ROBOT_KINDS,
    ROBOTS,
    ROBOTS_BY_KIND,
    AdversarySpec,
    ForceCalibration,
    PointRobot,
    RobotFacts,
    RobotSpec,
    SuiteRobot,
)
from tasks.specs import BarrierGeometry, ObstacleAnchor, TaskSpec

__all__ = [
    "BARRIER_SIDES",
    "AdversaryHook",
    "AdversarySpec",
    "BarrierGeometry",
    "BarrierPerturbation",
    "BACKENDS",
    "FORCE_MODES",
    "ForceCalibration",
    "GYM_ROBOTS",
    "PERTURBATIONS",
    "POINT",
    "ROBOTS",
    "ROBOTS_BY_KIND",
    "ROBOT_KINDS",
    "ROBOT_TASKS",
    "SPECS",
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
    "ObstacleAnchor",
    "ObstaclePerturbation",
    "Perturbation",
    "PointRobot",
    "RobotFacts",
    "RobotSpec",
    "SuiteRobot",
    "TaskSpec",
    "WalkerVelocity",
    "WallPerturbation",
    "attach_adversary",
    "levels",
    "load",
    "options",
    "reference_returns",
    "spec",
]
