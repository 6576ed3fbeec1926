"""Task specs: what a task owns, checked when the spec is defined.

Each task module defines its tasks' ``TaskSpec`` next to their classes (tasks/navigation.py,
tasks/locomotion.py) and lists them in its ``SPECS``; ``tasks.registry`` collects those into
``{name: spec}`` (``tasks.spec(name)``). A task owns its episode length, its robots (one
``RobotFacts`` per robot kind: the robot's own facts travel with it, tasks/robots.py), the
paper's level grid of each perturbation it takes, the anchors of those perturbations in its
world (``ObstacleAnchor``, ``BarrierGeometry``) and the geometry a report draws (``planar``,
``extent``). A fact a perturbation needs and the spec lacks is a ValueError here, when the
spec is built, not inside an episode.
"""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Mapping

import numpy as np

from tasks.perturbations import PERTURBATION_CLASSES
from tasks.robots import ROBOT_KINDS, RobotFacts


def grid(start: float, stop: float, step: float) -> np.ndarray:
    """``start, start + step, ..., stop``, rounded to 6 decimals."""
    n = int(round((stop - start) / step)) + 1
    return np.round(start + step * np.arange(n), 6)


@dataclasses.dataclass(frozen=True)
class ObstacleAnchor:
    """Where the obstacle stands in a task's world and how its heights fit each robot kind.

    ``x``: the wall's centre x (world; the official position, for either robot).
    ``size_scale``: per robot kind, the factor on the paper's obstacle heights: the robot's size
    against the Gym model's (hip height above the foot sole at the standing reset pose,
    ``python -m tasks.calibration``).
    """

    x: float
    size_scale: Mapping[str, float]

    def __post_init__(self):
        object.__setattr__(self, "size_scale", types.MappingProxyType(dict(self.size_scale)))
        if not math.isfinite(self.x):
            raise ValueError(f"obstacle x must be finite; got {self.x!r}")
        for kind, scale in self.size_scale.items():
            if not (math.isfinite(scale) and scale > 0):
                raise ValueError(f"obstacle size scale of robot kind {kind!r} must be a "
                                 f"positive finite number; got {scale!r}")


@dataclasses.dataclass(frozen=True)
class BarrierGeometry:
    """The boxes of a task's barrier and walls (tasks/perturbations.py).

    ``half_thickness``: wall and barrier half-thickness. A wall is solid when no physics substep
    can carry the point's centre past its mid-plane (MuJoCo then pushes the point back out on
    the side it came from, else *through* the wall), so the point's radius plus this must
    exceed the point's largest displacement per substep. ``half_height``: their half-height.
    ``length``: the barrier's length, so that its far end lies beyond the arena and the only way
    past is round its tip. ``sides``: the sides of the start-goal line it may stand on.
    """

    length: float
    half_thickness: float
    half_height: float
    sides: tuple[str, ...] = ("+", "-")

    def __post_init__(self):
        for name in ("length", "half_thickness", "half_height"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"barrier {name} must be a positive finite number; "
                                 f"got {value!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class TaskSpec:
    """Everything the suite knows of one task, in one place.

    Fields:
      name: the task's name (``tasks.load(name)``); ``task_class.task_name``.
      task_class: the composer task (tasks/base.py ``SmerlTask``); built as
        ``task_class(robot=kind)`` when the task has a robot option, else ``task_class()``.
      episode_steps: control steps per episode (the time limit; training and the agents'
        buffers read it from here).
      robots: robot kind -> the robot's facts (``RobotFacts``). A task with more than one kind
        has the ``robot`` option of ``tasks.load``.
      default_robot: the kind ``tasks.load`` builds without a ``robot`` option: the one the
        task's paper preset trains and evaluates (the locomotion tasks: ``"gym"``, the Gym
        models of the official code).
      levels: perturbation -> the paper's level grid, in the order ``tasks.PERTURBATIONS``
        lists them. The obstacle's heights are scaled per robot kind (``obstacle.size_scale``),
        see ``grid``.
      planar: whether the robot moves in the ground plane, so a path plot shows x against y
        (in ``extent``); else x against height.
      extent: (xmin, xmax, ymin, ymax), the world window a path plot of a planar task shows;
        None for a task that is not planar.
      obstacle: where the obstacle stands (tasks that take the obstacle perturbation).
      barrier: the barrier's and walls' geometry (tasks that take the barrier or the walls).
    """

    name: str
    task_class: type
    episode_steps: int
    robots: Mapping[str, RobotFacts]
    levels: Mapping[str, tuple[float, ...]]
    planar: bool = False
    extent: tuple[float, float, float, float] | None = None
    obstacle: ObstacleAnchor | None = None
    barrier: BarrierGeometry | None = None
    default_robot: str = "dm"

    def __post_init__(self):
        freeze = object.__setattr__
        freeze(self, "robots", types.MappingProxyType(dict(self.robots)))
        freeze(self, "levels", types.MappingProxyType(
            {p: tuple(float(v) for v in np.asarray(g, np.float64).ravel().tolist())
             for p, g in dict(self.levels).items()}))
        if self.extent is not None:
            freeze(self, "extent", tuple(float(v) for v in self.extent))
        self._check()

    def _fail(self, message: str):
        raise ValueError(f"task spec {self.name!r}: {message}")

    def _check(self) -> None:
        if self.default_robot not in self.robots:
            self._fail(f"default_robot {self.default_robot!r} is not one of its robots "
                       f"({', '.join(self.robots)})")
        if getattr(self.task_class, "task_name", self.name) != self.name:
            self._fail(f"its task class {self.task_class.__name__} is named "
                       f"{self.task_class.task_name!r}")
        if isinstance(self.episode_steps, bool) or not (
                isinstance(self.episode_steps, int) and self.episode_steps >= 1):
            self._fail(f"episode_steps must be an integer >= 1; got {self.episode_steps!r}")
        if "dm" not in self.robots:
            self._fail(f"needs a 'dm' robot (the default); has {', '.join(self.robots)}")
        for kind, robot in self.robots.items():
            if kind not in ROBOT_KINDS:
                self._fail(f"unknown robot kind {kind!r}; valid kinds: {', '.join(ROBOT_KINDS)}")
            if not isinstance(robot, RobotFacts) or robot.kind != kind:
                self._fail(f"robots[{kind!r}] must be the RobotFacts of a {kind!r} robot; "
                           f"got {robot!r}")
        if not self.levels:
            self._fail("has no perturbations (levels is empty)")
        for pert, values in self.levels.items():
            cls = PERTURBATION_CLASSES.get(pert)
            if cls is None:
                self._fail(f"unknown perturbation {pert!r}; valid perturbations: "
                           f"{', '.join(PERTURBATION_CLASSES)}")
            if not values or not all(math.isfinite(v) for v in values):
                self._fail(f"the {pert} level grid must be non-empty and finite; got {values!r}")
            for fact in cls.TASK_FACTS:
                if getattr(self, fact) is None:
                    self._fail(f"the {pert} perturbation needs the task's {fact!r}")
            for kind, robot in self.robots.items():
                for fact in cls.ROBOT_FACTS:
                    if not getattr(robot, fact):
                        self._fail(f"the {pert} perturbation needs the {kind!r} robot's "
                                   f"{fact!r} (robot {robot.name!r})")
        if self.obstacle is not None:
            missing = [k for k in self.robots if k not in self.obstacle.size_scale]
            if missing:
                self._fail(f"obstacle.size_scale lacks robot kind(s) {', '.join(missing)}")
        if self.planar:
            e = self.extent
            if e is None or len(e) != 4 or not all(math.isfinite(v) for v in e) \
                    or not (e[0] < e[1] and e[2] < e[3]):
                self._fail(f"a planar task needs extent = (xmin, xmax, ymin, ymax); got {e!r}")
        elif self.extent is not None:
            self._fail("extent is the path window of a planar task; this one is not planar")

    # -- derived ------------------------------------------------------------------------------
    @property
    def perturbations(self) -> tuple[str, ...]:
        """The perturbations the task takes, in order."""
        return tuple(self.levels)

    @property
    def robot_kinds(self) -> tuple[str, ...]:
        return tuple(self.robots)

    @property
    def robot_option(self) -> bool:
        """Whether ``tasks.load`` takes a ``robot`` option for this task."""
        return len(self.robots) > 1

    def robot(self, kind: str | None = None) -> RobotFacts:
        """The facts of the task's ``kind`` robot (default ``default_robot``)."""
        kind = self.default_robot if kind is None else kind
        if kind not in self.robots:
            raise ValueError(f"unknown robot {kind!r} for task {self.name!r}; valid robots: "
                             f"{', '.join(self.robots)}")
        return self.robots[kind]

    def grid(self, perturbation: str, robot: str | None = None) -> np.ndarray:
        """The level grid of ``perturbation`` on the ``robot`` kind (a new array): the
        paper's, the obstacle's heights times ``obstacle.size_scale[robot]``."""
        robot = self.default_robot if robot is None else robot
        values = np.asarray(self.levels[perturbation], np.float64)
        if perturbation == "obstacle":
            values = np.round(self.obstacle.size_scale[robot] * values, 6)
        return values

    def build(self, robot: str | None = None):
        """The composer task on the ``robot`` kind (default ``default_robot``)."""
        if self.robot_option:
            robot = self.default_robot if robot is None else robot
            return self.task_class(robot=robot)
        return self.task_class()
