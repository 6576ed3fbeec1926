"""Locomotion tasks on the dm_control.suite robots: cheetah_goal, walker_velocity, hopper_velocity.

Rewards and terminations follow the official SMERL repository's environments:

- ``cheetah_goal``: reward ``-|x - 3|``, terminate when ``|x - 3| < 0.5``; 500 steps of 0.05 s.
- ``walker_velocity`` / ``hopper_velocity``: reward ``min(v_x, 5) + 1 - 1e-3 * |ctrl|^2`` with
  ``v_x = dx / dt`` of the root x slide over the control step, terminate when unhealthy;
  200 steps of 0.01 s. ``ctrl`` is the applied control (after clipping and after a motor-failure
  perturbation zeroed entries, as the official code computes the cost on the zeroed action).

Healthy rules (checked on the dm models, see docs/tasks.md "Healthy thresholds"):

- walker: ``0.8 < torso z < 2.0`` and ``|pitch| < 1`` (official values, unchanged: the dm walker
  stands at 1.3 m against Gym's 1.25 m);
- hopper: state finite and ``|qpos (no root slides), qvel| < 100``, ``torso z > 0.7 * s``,
  ``|pitch| < 0.2`` with ``s`` the ratio of the dm hopper's standing torso height to Gym's
  (the dm hopper is smaller).

``robot="gym"`` runs the same tasks on the Gym models of the official code (tasks/robots.py)
with the official rules unscaled: walker ``0.8 < z < 2.0``, ``|pitch| < 1``; hopper finite,
``|qpos[2:], qvel| < 100``, ``z > 0.7``, ``|pitch| < 0.2``, where z is ``qpos`` of the root z
slide, as the official code reads it (``qpos[1]``: the torso's world z in the Gym models).
"""

from __future__ import annotations

import math

import numpy as np

from tasks.arenas import SUITE_FLOOR_FRICTION, PlanarArena
from tasks.base import SmerlTask
from tasks.robots import (
    CHEETAH,
    GYM_CHEETAH,
    GYM_HOPPER,
    GYM_WALKER,
    HOPPER,
    ROBOT_KINDS,
    ROBOTS_BY_KIND,
    WALKER,
    RobotSpec,
    SuiteRobot,
    gym_floor_contact,
)
from tasks.specs import ObstacleAnchor, TaskSpec, grid

# Standing torso heights used to scale the hopper threshold (torso body frame, world z).
GYM_HOPPER_STANDING_Z = 1.25
DM_HOPPER_STANDING_Z = 1.0  # torso body pos in dm_control/suite/hopper.xml
HOPPER_MIN_Z = 0.7 * DM_HOPPER_STANDING_Z / GYM_HOPPER_STANDING_Z  # 0.56
GYM_HOPPER_MIN_Z = 0.7  # the official rule, on the Gym hopper it was written for


def robot_spec(name: str, robot: str) -> RobotSpec:
    """The spec of robot ``name`` ("cheetah", "walker", "hopper") of kind ``robot``."""
    if robot not in ROBOT_KINDS:
        raise ValueError(f"unknown robot {robot!r}; valid robots: {', '.join(ROBOT_KINDS)}")
    return ROBOTS_BY_KIND[robot][name]


def _view(array: np.ndarray, index) -> callable:
    """A reader for array[index]: a live slice view when the indices are contiguous."""
    index = np.asarray(index, np.intp)
    if index.size and np.array_equal(index, np.arange(index[0], index[0] + index.size)):
        view = array[index[0]:index[0] + index.size]
        return lambda: view
    return lambda: array[index]


class _SuiteRobotTask(SmerlTask):
    def __init__(self, spec: RobotSpec, max_episode_steps: int):
        if spec.kind == "gym":
            # The Gym floor's own contact parameters; angles in the Gym XML's unit.
            robot = SuiteRobot(spec)
            arena = PlanarArena(angle=robot.mjcf_model.compiler.angle or "degree",
                                floor_contact=gym_floor_contact(spec))
            # composer's arena gives every body (the attachment frame included) at least
            # 1e-5 kg; that massive static frame is the kinematic tree's root and shifts its
            # centre of mass, which changes the round-off of everything computed around it.
            # Massless, the frame leaves the Gym robot's numbers exactly as gymnasium's.
            arena.mjcf_model.compiler.boundmass = None
            arena.mjcf_model.compiler.boundinertia = None
        else:
            arena = PlanarArena(floor_friction=SUITE_FLOOR_FRICTION[spec.name])
            robot = SuiteRobot(spec)
        super().__init__(arena, robot, physics_timestep=spec.physics_timestep,
                         substeps=spec.substeps, max_episode_steps=max_episode_steps)

    @property
    def robot_kind(self) -> str:
        """``"dm"`` (dm_control.suite's robot) or ``"gym"`` (Gym's, the paper's)."""
        return self._robot.spec.kind

    def initialize_robot(self, physics, random_state):
        self._robot.initialize_state(physics, random_state)

    def body_xyz(self) -> np.ndarray:
        return self._robot.torso_xyz()


class CheetahGoal(_SuiteRobotTask):
    """Run to x = 3 and stop there (reaching |x - 3| < 0.5 ends the episode)."""

    task_name = "cheetah_goal"

    def __init__(self, goal: float = 3.0, goal_radius: float = 0.5,
                 max_episode_steps: int | None = None, robot: str = "dm"):
        super().__init__(CHEETAH if robot == "dm" else robot_spec("cheetah", robot),
                         CHEETAH_GOAL.episode_steps if max_episode_steps is None
                         else max_episode_steps)
        self._goal = float(goal)
        self._goal_radius = float(goal_radius)

    @property
    def spec(self) -> TaskSpec:
        return CHEETAH_GOAL

    @property
    def goal(self) -> float:
        return self._goal

    def reward_and_termination(self):
        d = abs(self._robot.x() - self._goal)
        return -d, d < self._goal_radius


class LocomotionVelocity(_SuiteRobotTask):
    """Run forward: reward min(v_x, 5) + 1 - 1e-3 |ctrl|^2, terminate when unhealthy."""

    def __init__(self, spec: RobotSpec, *, z_range: tuple[float, float], max_pitch: float,
                 state_bound: float | None, max_episode_steps: int,
                 max_velocity: float = 5.0, alive_bonus: float = 1.0, ctrl_cost: float = 1e-3):
        super().__init__(spec, max_episode_steps)
        self.task_name = f"{spec.name}_velocity"
        self._z_lo, self._z_hi = (float(z_range[0]), float(z_range[1]))
        self._max_pitch = float(max_pitch)
        self._state_bound = state_bound
        self._max_velocity = float(max_velocity)
        self._alive_bonus = float(alive_bonus)
        self._ctrl_cost = float(ctrl_cost)
        self._state_views = None
        # the height the health rule tests: the torso body's world z (dm: its rootz is a
        # displacement), or the root z slide's qpos as the official code reads it (Gym)
        robot = self._robot
        self._height = robot.root_z if spec.kind == "gym" else robot.torso_height

    def after_compile(self, physics, random_state):
        super().after_compile(physics, random_state)
        robot = self._robot
        roots = {robot.spec.root_x, robot.spec.root_z}
        qadr = [int(physics.bind(j).qposadr) for j in robot.joints if j.name not in roots]
        dadr = [int(physics.bind(j).dofadr) for j in robot.joints]
        data = physics.data.ptr
        self._state_views = (_view(data.qpos, qadr), _view(data.qvel, dadr))

    def healthy(self) -> bool:
        robot = self._robot
        z = self._height()
        pitch = robot.pitch()
        ok = self._z_lo < z < self._z_hi and abs(pitch) < self._max_pitch
        if ok and self._state_bound is not None:
            bound = self._state_bound
            q, v = self._state_views
            values = q().tolist() + v().tolist()  # (a few entries: Python is cheaper here)
            total = sum(values)
            ok = (max(values) < bound and min(values) > -bound
                  and total - total == 0.0)  # (the sum catches a NaN that max/min may skip)
        return ok

    def reward_and_termination(self):
        ctrl = self._ctrl
        v = self._x_velocity
        cost = self._ctrl_cost * float(ctrl.dot(ctrl))
        reward = min(v, self._max_velocity) + self._alive_bonus - cost
        return reward, not self.healthy()


class WalkerVelocity(LocomotionVelocity):
    task_name = "walker_velocity"

    def __init__(self, max_episode_steps: int | None = None, robot: str = "dm"):
        spec = WALKER if robot == "dm" else robot_spec("walker", robot)
        if max_episode_steps is None:
            max_episode_steps = WALKER_VELOCITY.episode_steps
        super().__init__(spec, z_range=(0.8, 2.0), max_pitch=1.0, state_bound=None,
                         max_episode_steps=max_episode_steps)

    @property
    def spec(self) -> TaskSpec:
        return WALKER_VELOCITY


class HopperVelocity(LocomotionVelocity):
    task_name = "hopper_velocity"

    def __init__(self, max_episode_steps: int | None = None, robot: str = "dm"):
        spec = HOPPER if robot == "dm" else robot_spec("hopper", robot)
        min_z = HOPPER_MIN_Z if spec.kind == "dm" else GYM_HOPPER_MIN_Z
        if max_episode_steps is None:
            max_episode_steps = HOPPER_VELOCITY.episode_steps
        super().__init__(spec, z_range=(min_z, math.inf), max_pitch=0.2,
                         state_bound=100.0, max_episode_steps=max_episode_steps)

    @property
    def spec(self) -> TaskSpec:
        return HOPPER_VELOCITY


# --------------------------------------------------------------------------------------------
# Specs: episode lengths, robots, the paper's level grids and the obstacle's anchor
# --------------------------------------------------------------------------------------------

#: the paper's force (N) and motor-failure (steps) grids of the velocity tasks
_VELOCITY_FORCE = grid(10.0, 190.0, 10.0)
_MOTOR = grid(10.0, 100.0, 10.0)
#: the obstacle heights are the paper's times the robot's size against Gym's (``size_scale``):
#: the hip's height above the foot sole at the standing reset pose, dm / Gym (``python -m
#: tasks.calibration``): hopper 0.7036 / 1.0100 m = 0.697; walker 1.0000 / 1.0100 = 0.990 and
#: cheetah 0.6238 / 0.6236 = 1.000 are the same size within a grid step, so their grids are the
#: paper's. The Gym robots take the paper's heights unscaled (the models they were made for).
_SAME_SIZE = {"dm": 1.0, "gym": 1.0}

CHEETAH_GOAL = TaskSpec(
    name="cheetah_goal", task_class=CheetahGoal, episode_steps=500,
    robots={"dm": CHEETAH, "gym": GYM_CHEETAH}, default_robot="gym",
    levels={"obstacle": grid(0.0, 0.55, 0.05), "force": grid(100.0, 1900.0, 100.0),
            "motor": _MOTOR},
    obstacle=ObstacleAnchor(x=0.001, size_scale=_SAME_SIZE),  # the official wall position
)
WALKER_VELOCITY = TaskSpec(
    name="walker_velocity", task_class=WalkerVelocity, episode_steps=200,
    robots={"dm": WALKER, "gym": GYM_WALKER}, default_robot="gym",
    levels={"obstacle": grid(0.0, 0.575, 0.025), "force": _VELOCITY_FORCE, "motor": _MOTOR},
    obstacle=ObstacleAnchor(x=2.5, size_scale=_SAME_SIZE),
)
HOPPER_VELOCITY = TaskSpec(
    name="hopper_velocity", task_class=HopperVelocity, episode_steps=200,
    robots={"dm": HOPPER, "gym": GYM_HOPPER}, default_robot="gym",
    levels={"obstacle": grid(0.0, 0.575, 0.025), "force": _VELOCITY_FORCE, "motor": _MOTOR},
    obstacle=ObstacleAnchor(x=2.5, size_scale={"dm": 0.697, "gym": 1.0}),
)
SPECS = (CHEETAH_GOAL, WALKER_VELOCITY, HOPPER_VELOCITY)
