"""nav2d: the official Point2D-center task on a MuJoCo point (tasks.robots.PointRobot).

Start (0, 0), goal (3.5, 3.5), action in [-1, 1]^2 = displacement per control step, arena
[-4, 4]^2, reward ``-|p - goal|`` after the step, terminate when ``|p - goal| <= 0.5``, 100 steps.
Observation ``point/position`` = (x, y). Control dt 0.1 s = 5 physics steps of 0.02 s (the time
scale is arbitrary for a kinematic task; this one keeps wall contacts stiff, docs/tasks.md).
"""

from __future__ import annotations

import math

import numpy as np

from tasks.arenas import SUITE_FLOOR_FRICTION, PlanarArena
from tasks.base import SmerlTask
from tasks.robots import POINT, PointRobot
from tasks.specs import BarrierGeometry, TaskSpec, grid

START = (0.0, 0.0)
GOAL = (3.5, 3.5)
GOAL_RADIUS = 0.5
BOUND = 4.0
CONTROL_TIMESTEP = 0.1
SUBSTEPS = 5
POINT_RADIUS = 0.25


class Nav2D(SmerlTask):
    task_name = "nav2d"

    def __init__(self, max_episode_steps: int | None = None, start=START, goal=GOAL,
                 goal_radius: float = GOAL_RADIUS):
        if max_episode_steps is None:
            max_episode_steps = NAV2D.episode_steps
        h = CONTROL_TIMESTEP / SUBSTEPS
        arena = PlanarArena(floor_friction=SUITE_FLOOR_FRICTION["point"],
                            floor_size=(BOUND + 1, BOUND + 1, 0.1))
        robot = PointRobot(control_timestep=CONTROL_TIMESTEP, physics_timestep=h, bound=BOUND,
                           radius=POINT_RADIUS)
        super().__init__(arena, robot, physics_timestep=h, substeps=SUBSTEPS,
                         max_episode_steps=max_episode_steps)
        self._start = np.asarray(start, np.float64)
        self._goal = np.asarray(goal, np.float64)
        self._goal_radius = float(goal_radius)
        self._gx, self._gy = float(self._goal[0]), float(self._goal[1])
        arena.mjcf_model.worldbody.add(
            "site", name="goal", type="cylinder", pos=(*self._goal, 0.005),
            size=(self._goal_radius, 0.005), rgba=(0.2, 0.8, 0.2, 0.5))

    @property
    def spec(self) -> TaskSpec:
        return NAV2D

    @property
    def start(self) -> np.ndarray:
        return self._start.copy()

    @property
    def goal(self) -> np.ndarray:
        return self._goal.copy()

    @property
    def bound(self) -> float:
        return BOUND

    def initialize_robot(self, physics, random_state):
        del random_state
        self._robot.set_position(physics, self._start)

    def body_xyz(self) -> np.ndarray:
        return self._robot.body_xyz()

    def reward_and_termination(self):
        x, y = self._robot.xy()
        d = math.hypot(x - self._gx, y - self._gy)
        return -d, d <= self._goal_radius


NAV2D = TaskSpec(
    name="nav2d", task_class=Nav2D, episode_steps=100, robots={"dm": POINT},
    levels={
        # D from -0.25 (the tip just touches the straight path's swept disc: passing is free)
        # to 0.30 in 2.5 cm steps; the cost of passing grows from 0 to about 4 ε (docs/tasks.md)
        "barrier": grid(-0.25, 0.30, 0.025),
        "wall": grid(0.0, 3.0, 0.25),  # the wall's half-length
    },
    planar=True,
    extent=(-1.0, 4.5, -1.0, 4.5),  # start, goal and the detours round a barrier or a wall
    # One substep moves the point by at most sqrt(2) / SUBSTEPS = 0.283 m (the action is a
    # per-control-step displacement in [-1, 1]^2), and contact starts once the sphere (radius
    # 0.25) touches the face: 0.25 + 0.1 = 0.35 m leaves a 24% margin (tests/test_tasks.py
    # sweeps approach phases and speeds against every level). The barrier is 4 m long: its far
    # end lies beyond the arena (BOUND).
    barrier=BarrierGeometry(length=4.0, half_thickness=0.1, half_height=0.5),
)
SPECS = (NAV2D,)
