"""nav2d: the official Point2D-center task on a MuJoCo point (tasks.robots.PointRobot).

Start (0, 0), goal (3.5, 3.5), action in [-1, 1]^2 = displacement per control step, arena
[-4, 4]^2, reward ``-|p - goal|`` after the step, terminate when ``|p - goal| <= 0.5``, 100 steps.
Observation ``point/position`` = (x, y). Control dt 0.1 s = 5 physics steps of 0.02 s in the
default world (the training task: no box), 200 steps of 0.5 ms in a world with a box (the
barrier, a wall, ``boxes``): solid contact, the point overlaps a box by at most one substep's
travel, 7.1 mm at full speed (docs/tasks.md "solid contact"). The time scale is arbitrary for a
kinematic task; the dead-beat servo moves the point by its action whatever the timestep.

Test worlds of one's own (``tasks.load("nav2d", boxes=[...], start=(x, y))``, docs/tasks.md):
``boxes`` are static boxes of the task's world, built by the same prop as the barrier and the
walls (``tasks.perturbations.Walls``: frictionless, near-hard contact, as high as the barrier);
``start`` displaces the point's start. Both are validated here (``parse_start``,
``parse_boxes``). The barrier and the walls stay where they are in the default world: they are
defined on the default start-goal line (``Nav2D.reference_line``), not on ``start``.
"""

from __future__ import annotations

import math

import numpy as np

from tasks import detour
from tasks.arenas import SUITE_FLOOR_FRICTION, PlanarArena
from tasks.base import SmerlTask
from tasks.perturbations import Walls, check_clear_of_start
from tasks.robots import POINT, PointRobot
from tasks.specs import BarrierGeometry, TaskSpec, grid

START = (0.0, 0.0)
GOAL = (3.5, 3.5)
GOAL_RADIUS = 0.5
BOUND = 4.0
CONTROL_TIMESTEP = 0.1
#: physics steps per control step in the default world (no box): the training task's physics,
#: unchanged bit for bit by the contact timestep below
SUBSTEPS = 5
#: physics steps per control step in a world with a box. Contact starts only once the sphere
#: overlaps a box, so the overlap reaches one substep's travel before the contact acts: at
#: most sqrt(2) / CONTACT_SUBSTEPS = 7.1 mm at full speed (|a|_inf = 1), then it is pushed
#: out (the 5 substeps of the default world let it 0.2-0.28 m in, and through slits narrower
#: than its diameter; docs/tasks.md "solid contact")
CONTACT_SUBSTEPS = 200
POINT_RADIUS = 0.25
#: the least half size of a box: the barrier's half-thickness, the thickness the walls were made
#: solid at with 5 substeps (one moved the point by up to 0.283 m: a box thinner than that
#: minus the point's radius could be tunnelled through, docs/tasks.md "walls are solid")
MIN_BOX_HALF_SIZE = 0.1
BOX_KEYS = ("center", "half_size", "angle")


def _numbers(value, n: int, what: str) -> tuple[float, ...]:
    """``value`` as ``n`` finite floats, else ValueError naming ``what``."""
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        out = ()
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise ValueError(f"{what} must be {n} finite numbers; got {value!r}")
    return out


def parse_start(start) -> tuple[float, float]:
    """The point's start ``(x, y)``: two finite numbers inside the arena ``[-BOUND, BOUND]^2``
    (where the slide joints let the point's centre go), else ValueError."""
    x, y = _numbers(start, 2, "nav2d start (x, y)")
    if max(abs(x), abs(y)) > BOUND:
        raise ValueError(f"nav2d start ({x:g}, {y:g}) is outside the arena "
                         f"[-{BOUND:g}, {BOUND:g}]^2")
    return x, y


def _box(spec, i: int) -> detour.Box:
    what = f"nav2d box {i}"
    if isinstance(spec, detour.Box):
        spec = {"center": spec.center, "half_size": spec.half_size, "angle": spec.yaw}
    if isinstance(spec, dict):
        unknown = sorted(set(spec) - set(BOX_KEYS))
        missing = [k for k in ("center", "half_size") if k not in spec]
        if unknown or missing:
            raise ValueError(f"{what}: a box is a dict with keys center (x, y), half_size "
                             f"(hx, hy) and optional angle (radians); "
                             + (f"unknown key(s) {', '.join(map(str, unknown))}" if unknown
                                else f"missing {', '.join(missing)}"))
        center = _numbers(spec["center"], 2, f"{what}: center (x, y)")
        half = _numbers(spec["half_size"], 2, f"{what}: half_size (hx, hy)")
        (angle,) = _numbers([spec.get("angle", 0.0)], 1, f"{what}: angle (radians)")
    elif isinstance(spec, (str, bytes)) or not hasattr(spec, "__len__"):
        raise ValueError(f"{what}: a box is a dict {{center, half_size, angle}} or a sequence "
                         f"(x, y, hx, hy, angle); got {spec!r}")
    else:
        x, y, hx, hy, angle = _numbers(spec, 5, f"{what}: (x, y, hx, hy, angle)")
        center, half = (x, y), (hx, hy)
    if min(half) <= 0:
        raise ValueError(f"{what}: half sizes must be positive; got ({half[0]:g}, {half[1]:g})")
    if min(half) < MIN_BOX_HALF_SIZE:
        raise ValueError(f"{what}: half sizes must be at least {MIN_BOX_HALF_SIZE:g} (the "
                         f"barrier's half-thickness: the point can tunnel through a thinner "
                         f"box); got ({half[0]:g}, {half[1]:g})")
    return detour.Box(center=center, half_size=half, yaw=angle)


def parse_boxes(boxes, start, goal) -> list[detour.Box]:
    """The static boxes of a nav2d world, validated (ValueError naming the box and the problem).

    ``boxes``: a sequence of boxes, each ``{"center": (x, y), "half_size": (hx, hy), "angle": a}``
    (``angle`` in radians about z, default 0), a ``(x, y, hx, hy, angle)`` sequence or a
    ``tasks.detour.Box``. Every number must be finite, the half sizes at least
    ``MIN_BOX_HALF_SIZE``; a box may not contain the goal, nor touch the point at the start
    (its sphere, radius ``POINT_RADIUS``, would start inside it)."""
    if boxes is None:
        return []
    if isinstance(boxes, (str, bytes, dict, detour.Box)) or not hasattr(boxes, "__iter__"):
        raise ValueError(f"nav2d boxes must be a list of boxes; got {boxes!r}")
    out = [_box(b, i) for i, b in enumerate(boxes)]
    goal = np.asarray(goal, np.float64)
    for i, box in enumerate(out):
        if float(box.distance(goal)) == 0.0:
            raise ValueError(f"nav2d box {i} ({_describe(box)}) contains the goal "
                             f"({goal[0]:g}, {goal[1]:g})")
    check_clear_of_start(out, start, POINT_RADIUS,
                         [f"nav2d box {i} ({_describe(b)})" for i, b in enumerate(out)])
    return out


def _describe(box: detour.Box) -> str:
    return (f"center ({box.center[0]:g}, {box.center[1]:g}), half_size ({box.half_size[0]:g}, "
            f"{box.half_size[1]:g}), angle {box.yaw:g}")


class Nav2D(SmerlTask):
    task_name = "nav2d"
    seed_free_episodes = True  # the start is fixed and nothing is drawn (initialize_robot)

    def __init__(self, max_episode_steps: int | None = None, start=START, goal=GOAL,
                 goal_radius: float = GOAL_RADIUS, boxes=None):
        if max_episode_steps is None:
            max_episode_steps = NAV2D.episode_steps
        start = parse_start(start)
        box_list = parse_boxes(boxes, start, goal)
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
        self._boxes = box_list
        self._boxes_prop = None
        self._built_boxes: list[detour.Box] = []
        if box_list:  # (none: the default world's model, unchanged)
            self._boxes_prop = self.add_boxes(box_list, name="boxes", geom_prefix="box")

    def add_boxes(self, boxes, *, name: str, geom_prefix: str = "wall") -> Walls:
        """Builds static boxes (``detour.Box``) into this world and returns their prop (a
        ``Walls``, attached to the arena): the world's own ``boxes``, the barrier and the walls
        are all built here, with the point's contact and the barrier's height. The first box
        switches the world to the contact timestep (``CONTACT_SUBSTEPS``; solid contact,
        docs/tasks.md); a world without one keeps the default world's physics bit for bit.
        Only before the environment is built (it compiles the model)."""
        boxes = list(boxes)
        if self._robot.compiled:
            raise RuntimeError("nav2d boxes must be added before the environment is built")
        if boxes and not self.solid_contact:
            h = CONTROL_TIMESTEP / CONTACT_SUBSTEPS
            self._robot.set_physics_timestep(h)
            self.set_timesteps(control_timestep=CONTROL_TIMESTEP, physics_timestep=h)
        robot = self._robot
        prop = Walls(boxes, solimp=robot.SOLIMP, solref=robot.contact_solref,
                     half_height=self.spec.barrier.half_height, name=name, geom_prefix=geom_prefix)
        self._arena.attach(prop)
        self._built_boxes += boxes
        return prop

    @property
    def built_boxes(self) -> list[detour.Box]:
        """Every box built into this world (its own ``boxes`` and a perturbation's, where they
        stood when built): what ``tasks.detour`` needs for the exact passing cost."""
        return list(self._built_boxes)

    @property
    def solid_contact(self) -> bool:
        """Whether the world steps at the contact timestep (it has a box)."""
        return self.physics_steps_per_control_step == CONTACT_SUBSTEPS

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
    def goal_radius(self) -> float:
        return self._goal_radius

    @property
    def bound(self) -> float:
        return BOUND

    @property
    def reference_line(self) -> tuple[np.ndarray, np.ndarray]:
        """The default start-goal line, ``(START, GOAL)``: the frame the barrier and the walls
        are defined in (tasks/perturbations.py). They stay fixed in the world when ``start`` is
        displaced."""
        return np.array(START, np.float64), np.array(GOAL, np.float64)

    @property
    def boxes(self) -> list[detour.Box]:
        """The world's own static boxes (the ``boxes`` option; not a perturbation)."""
        return list(self._boxes)

    @property
    def boxes_prop(self) -> Walls | None:
        """The prop holding ``boxes`` (None without boxes)."""
        return self._boxes_prop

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
    # 0.1 m half-thick: with the 5 substeps of the default world one substep moved the point by
    # up to sqrt(2) / 5 = 0.283 m and 0.25 + 0.1 = 0.35 m kept it from tunnelling; a world with
    # a box now steps at CONTACT_SUBSTEPS (at most 7.1 mm per substep, docs/tasks.md "solid
    # contact"; tests/test_nav2d_barrier.py sweeps approach phases and speeds against every
    # level). The barrier is 4 m long: its far end lies beyond the arena (BOUND).
    barrier=BarrierGeometry(length=4.0, half_thickness=0.1, half_height=0.5),
)
SPECS = (NAV2D,)
