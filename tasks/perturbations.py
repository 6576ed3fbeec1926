"""Test-time perturbations: one hook object each, attachable to any task it fits.

A perturbation is built against a task before the environment exists (so that its props are part
of the one compiled model), then ``install(env)`` adds its extra hooks to the environment
(``env.add_extra_hook``). Tasks never know which perturbation is on. Both environment backends
run the same hooks (tasks/environment.py).

- ``ObstaclePerturbation``: a static box prop, 2 cm thick (x), 80 cm wide (y), protruding h above
  the floor. One tall box is compiled for every level; its height is set at run time by moving it
  (``BoxObstacle.after_compile`` / ``initialize_episode``), h = 0 puts its top below the floor.
  On the Gym robots the box takes the contact parameters of the Gym model's default geom class
  (as the official obstacle XMLs' wall inherits them); on the dm robots MuJoCo's defaults.
- ``ForcePerturbation``: a generalised force on a named joint (``qfrc_applied``), written in
  ``before_step`` during the window (``mode='pulse'``: steps 10..15; ``'sustained'``: 10..end;
  ``'constant'``: every step of every episode, 1..end, the official code's effective test).
- ``MotorPerturbation``: zeroes the official code's actuators in ``data.ctrl`` (after the task has
  written the action) during steps 10..10+L.
- ``BarrierPerturbation`` (nav2d): one box across the start-goal line from one side, its tip
  reaching D across the line; the exact cost of passing it is stored with its level grid.
- ``WallPerturbation`` (nav2d): wall props across the start-goal line, three layouts (harder:
  most of their levels cannot be passed by any near-optimal policy).
  Both are defined on the task's *default* start-goal line (``task.reference_line``), so they
  stay fixed in the world when nav2d's ``start`` option displaces the point; a start where the
  point would touch one of their boxes is a ValueError. nav2d's own ``boxes`` option builds its
  boxes with the same prop (``Walls``).

Windows use the task's 1-based control step index (tasks/base.py): ``is_active(step)``.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
from dm_control import composer, mjcf

from tasks import detour
from tasks.robots import gym_default_geom_contact

# --------------------------------------------------------------------------------------------
# Levels and windows (the level grids are the task's: TaskSpec.levels, TaskSpec.grid)
# --------------------------------------------------------------------------------------------


def robot_kind(task) -> str:
    """The kind of a task's robot: ``"gym"`` for the Gym models, else ``"dm"`` (nav2d too)."""
    return getattr(task, "robot_kind", "dm")


WINDOW_START = 10  # the official perturbations start at control step 10
PULSE_END = 15  # the force pulse: steps 10..15 inclusive


def parse_level(level) -> float:
    """``level`` as a float, else ValueError."""
    try:
        return float(level)
    except (TypeError, ValueError):
        raise ValueError(f"level must be a number; got {level!r}") from None


def check_level(spec, perturbation: str, level, robot: str | None = None) -> float:
    """``level`` as a float inside the range of the task's (``spec``, a TaskSpec) grid of
    ``perturbation`` on the ``robot`` kind, else ValueError (values between grid points are
    allowed)."""
    level = parse_level(level)
    grid = spec.grid(perturbation, robot)
    lo, hi = float(grid[0]), float(grid[-1])
    if not (math.isfinite(level) and lo - 1e-9 <= level <= hi + 1e-9):
        raise ValueError(
            f"level {level} is outside the range [{lo:g}, {hi:g}] of {spec.name}/{perturbation}"
            f"; grid: {grid.tolist()}")
    return level


class Perturbation:
    """Base hook object. Subclasses set ``name`` and implement what they need."""

    name = ""
    #: options accepted by tasks.load for this perturbation, with their defaults
    OPTIONS: dict = {}
    #: the TaskSpec fields (``TASK_FACTS``) and the robot facts (``ROBOT_FACTS``, of every robot
    #: kind of the task) this perturbation reads: a task spec that lists the perturbation
    #: without them is refused when it is defined (tasks/specs.py)
    TASK_FACTS: tuple[str, ...] = ()
    ROBOT_FACTS: tuple[str, ...] = ()
    #: whether ``set_level`` can change the level of a built environment (the level does not
    #: shape the compiled model)
    level_settable = False
    #: whether the perturbation draws nothing from the environment's RNG (a static box does;
    #: a force or motor window whose timing is drawn does not): with a task whose episodes are
    #: seed-free, the perturbed episodes are seed-free too (``env.seed_free_episodes``)
    seed_free = False

    def __init__(self, task, level: float):
        self._task = task
        self._level = float(level)

    @property
    def level(self) -> float:
        return self._level

    @property
    def task(self):
        return self._task

    def install(self, env) -> None:
        """Adds this perturbation's extra hooks to ``env`` (compiled once, never recompiled)."""
        del env

    def set_level(self, physics, level: float) -> None:
        """Changes the level of the built environment in place (``env.set_level`` calls it, and
        validates ``level`` first). Episodes after the next reset are then exactly those of an
        environment built at ``level``. Perturbations whose level shapes the compiled model
        raise ValueError."""
        del physics
        raise ValueError(
            f"the {self.name} perturbation's level shapes the compiled model, so it cannot be "
            f"changed in a built environment; build one at level {level} with tasks.load")

    def is_active(self, step: int) -> bool:
        raise NotImplementedError

    def window(self) -> tuple[int, float]:
        """(first, last) control step indices, inclusive; last may be inf."""
        return (1, math.inf)

    def describe(self) -> dict:
        first, last = self.window()
        return {
            "name": self.name,
            "level": self._level,
            "task": self._task.task_name,
            "window": [first, None if math.isinf(last) else last],
        }

    def __repr__(self):
        return f"{type(self).__name__}(level={self._level})"


class _WindowedPerturbation(Perturbation):
    """A perturbation acting on control steps ``WINDOW_START .. self._last`` (inclusive)."""

    _last: float = math.inf

    def window(self):
        return (WINDOW_START, self._last)

    def is_active(self, step: int) -> bool:
        return WINDOW_START <= step <= self._last


# --------------------------------------------------------------------------------------------
# Obstacle
# --------------------------------------------------------------------------------------------

OBSTACLE_HALF_SIZE = (0.01, 0.4)  # 2 cm thick along x, 80 cm wide
OBSTACLE_TALL = 1.0  # the compiled box is 1 m tall; its top is moved to h
OBSTACLE_BELOW = 0.01  # h = 0: the top sits this far below the floor (flush still touches)
#: the Gym robots' soft contacts (the cheetah's solimp starts at 0) let a geom sink more than
#: 1 cm into the floor: their h = 0 box sits 10 cm below it (h = 0 is then exactly no box)
GYM_OBSTACLE_BELOW = 0.1
#: the contact parameters a Gym robot's box takes from the model's default geom class (the
#: official wall geom sets only contype = conaffinity = 1, density, size and type; it inherits
#: the rest): ``tasks.robots.gym_default_geom_contact`` minus contype and conaffinity
OBSTACLE_INHERITED_FIELDS = ("friction", "solref", "solimp", "margin", "gap", "solmix",
                             "priority", "condim")


def obstacle_contact(task) -> dict:
    """The contact parameters the task's obstacle box sets: on a Gym robot those of the Gym
    model's default geom class (``OBSTACLE_INHERITED_FIELDS``, read from the model file), on a
    dm robot none (the box keeps MuJoCo's defaults, condim 3)."""
    if robot_kind(task) != "gym":
        return {}
    inherited = gym_default_geom_contact(task.robot.spec)
    return {k: inherited[k] for k in OBSTACLE_INHERITED_FIELDS}


class BoxObstacle(composer.Entity):
    """A static box (no joint) whose top is moved to ``height`` without recompiling.

    It collides with everything (contype = conaffinity = 1). ``contact`` (field -> value, e.g.
    ``obstacle_contact(task)``) sets its contact parameters; without it the box has MuJoCo's
    defaults (friction 1, solref (.02, 1), solimp (.9, .95, .001)) and condim 3."""

    def _build(self, x: float, height: float, name: str = "obstacle",
               below: float = OBSTACLE_BELOW, contact: dict | None = None):
        self._mjcf_root = mjcf.RootElement(model=name)
        self._below = float(below)
        self._x = float(x)
        self._height = float(height)
        self._contact = dict(contact or {})
        unknown = set(self._contact) - set(OBSTACLE_INHERITED_FIELDS)
        if unknown:
            raise ValueError(f"obstacle contact fields must be among {OBSTACLE_INHERITED_FIELDS}"
                             f"; got {sorted(unknown)}")
        hx, hy = OBSTACLE_HALF_SIZE
        self._geom = self._mjcf_root.worldbody.add(
            "geom", name="box", type="box", size=(hx, hy, OBSTACLE_TALL / 2),
            pos=self.geom_pos(height), contype=1, conaffinity=1, condim=3,
            rgba=(0.6, 0.3, 0.3, 1))
        for key, value in self._contact.items():
            setattr(self._geom, key, value)
        self._geom_id = None

    @property
    def mjcf_model(self):
        return self._mjcf_root

    @property
    def geom(self):
        return self._geom

    @property
    def height(self) -> float:
        return self._height

    @property
    def below(self) -> float:
        """How far below the floor the top sits at h = 0."""
        return self._below

    @property
    def contact(self) -> dict:
        """The contact parameters set on the box (empty: MuJoCo's defaults, condim 3)."""
        return dict(self._contact)

    def geom_pos(self, height: float) -> tuple[float, float, float]:
        half = OBSTACLE_TALL / 2
        z = height - half if height > 0 else -half - self._below
        return (self._x, 0.0, z)

    def set_height(self, physics, height: float) -> None:
        """Moves the compiled box so that its top is at ``height`` (h <= 0: below the floor)."""
        self._height = float(height)
        physics.model.geom_pos[self._geom_id] = self.geom_pos(self._height)

    def move(self, physics, height: float) -> None:
        """Moves the box of a compiled model to ``height`` and updates what the compiler derived
        from its position, so the model equals one compiled at ``height``: the body's inertial
        frame (the box's centre; the broad phase uses it) and, through ``mj_setConst``, the
        constants computed at qpos0 (light/camera offsets from the centre of mass). mj_setConst
        uses ``physics.data`` as scratch: reset the environment afterwards."""
        self.set_height(physics, height)
        model = physics.model
        body = int(model.geom_bodyid[self._geom_id])
        model.body_ipos[body] = model.geom_pos[self._geom_id]
        mujoco.mj_setConst(model.ptr, physics.data.ptr)

    def after_compile(self, physics, random_state):
        del random_state
        self._geom_id = int(physics.bind(self._geom).element_id)
        self.set_height(physics, self._height)

    def initialize_episode(self, physics, random_state):
        del random_state
        self.set_height(physics, self._height)


class ObstaclePerturbation(Perturbation):
    """The box at the task's ``spec.obstacle.x`` (for either robot), ``level`` m high.

    On the Gym robots its contact is the official wall's: the parameters of the Gym model's
    default geom class (``obstacle_contact``; cheetah friction .4 and solimp (0, .8, .01),
    walker friction .7, hopper condim 1, solimp (.8, .8, .01), margin .001). On the dm robots
    it keeps MuJoCo's defaults (friction 1, condim 3)."""

    name = "obstacle"
    TASK_FACTS = ("obstacle",)
    level_settable = True  # the box is moved at run time; the model is not recompiled

    def __init__(self, task, level: float):
        super().__init__(task, level)
        self._x = task.spec.obstacle.x
        below = GYM_OBSTACLE_BELOW if robot_kind(task) == "gym" else OBSTACLE_BELOW
        self._prop = BoxObstacle(x=self._x, height=self._level, below=below,
                                 contact=obstacle_contact(task))
        task.arena.attach(self._prop)

    @property
    def prop(self) -> BoxObstacle:
        return self._prop

    def set_level(self, physics, level: float) -> None:
        self._level = float(level)
        self._prop.move(physics, self._level)

    def is_active(self, step: int) -> bool:
        del step
        return self._level > 0

    def describe(self) -> dict:
        d = super().describe()
        hx, hy = OBSTACLE_HALF_SIZE
        d.update(
            height=self._level,
            prop_position=list(self._prop.geom_pos(self._level)),
            prop_half_size=[hx, hy, OBSTACLE_TALL / 2],
            prop_top_z=self._level if self._level > 0 else -self._prop.below,
            prop_contact={k: list(v) if isinstance(v, tuple) else v
                          for k, v in self._prop.contact.items()},
            prop_contact_from=("the Gym model's default geom class"
                               if robot_kind(self._task) == "gym" else "MuJoCo's defaults"),
        )
        return d


# --------------------------------------------------------------------------------------------
# Force
# --------------------------------------------------------------------------------------------


FORCE_MODES = ("pulse", "sustained", "constant")
#: the first control step of each force mode's window (the last: PULSE_END for 'pulse', else
#: the episode's end)
FORCE_FIRST_STEP = {"pulse": WINDOW_START, "sustained": WINDOW_START, "constant": 1}


class ForcePerturbation(_WindowedPerturbation):
    """The robot's calibrated push (``task.robot.spec.force``: joint, sign, scale).

    Modes (``FORCE_MODES``): ``'pulse'`` applies it on control steps 10..15 (the paper's test as
    written), ``'sustained'`` on 10..end, ``'constant'`` on every step of every episode, 1..end:
    the official code's effective test (it writes ``qfrc_applied[4] = -F`` and never clears it,
    so after the first episode on an env instance the torque is on from the first step to the
    last). On the Gym robots the level is the paper's force magnitude unscaled (scale 1)."""

    name = "force"
    OPTIONS = {"mode": "pulse", "scale": None}
    ROBOT_FACTS = ("force",)
    level_settable = True  # the level only sets the applied force

    def __init__(self, task, level: float, mode: str = "pulse", scale: float | None = None):
        super().__init__(task, level)
        if mode not in FORCE_MODES:
            raise ValueError(f"force mode must be one of {FORCE_MODES}; got {mode!r}")
        self._mode = mode
        cal = task.robot.spec.force
        if cal is None:
            raise ValueError(f"the {task.robot.spec.name} robot has no force calibration")
        self._calibration = cal
        if scale is not None:
            try:
                scale = float(scale)
            except (TypeError, ValueError):
                scale = math.nan
            if not (math.isfinite(scale) and scale > 0):
                # (the direction is the calibration's sign: a negative scale would flip it)
                raise ValueError(f"force scale must be a positive finite number (or None for "
                                 f"the calibrated {cal.scale}); got {scale!r}")
        self._scale = cal.scale if scale is None else scale
        self._apply_level(level)
        self._joint = task.robot.joint(cal.joint)
        self._dof = None
        self._qfrc = None
        self._first = FORCE_FIRST_STEP[mode]
        self._last = PULSE_END if mode == "pulse" else math.inf

    @property
    def mode(self) -> str:
        return self._mode

    def window(self):
        return (self._first, self._last)

    def is_active(self, step: int) -> bool:
        return self._first <= step <= self._last

    @property
    def force(self) -> float:
        """The generalised force applied on the joint inside the window (N m)."""
        return self._force

    @property
    def joint_name(self) -> str:
        return self._joint.full_identifier

    def install(self, env) -> None:
        env.add_extra_hook("after_compile", self.after_compile)
        env.add_extra_hook("initialize_episode", self.initialize_episode)
        env.add_extra_hook("before_step", self.before_step)
        self.after_compile(env.physics, env.random_state)

    def _apply_level(self, level: float) -> None:
        self._level = float(level)
        self._force = self._calibration.sign * self._scale * self._level

    def set_level(self, physics, level: float) -> None:
        del physics
        self._apply_level(level)

    def after_compile(self, physics, random_state):
        del random_state
        self._dof = int(physics.bind(self._joint).dofadr)
        self._qfrc = physics.data.ptr.qfrc_applied

    def initialize_episode(self, physics, random_state):
        del physics, random_state
        self._qfrc[self._dof] = 0.0  # (mj_resetData clears it already; explicit for clarity)

    def before_step(self, physics, action, random_state):
        del physics, action, random_state
        step = self._task.step_count
        self._qfrc[self._dof] = self._force if self.is_active(step) else 0.0


    def describe(self) -> dict:
        d = super().describe()
        d.update(mode=self._mode, joint=self.joint_name, dof=self._dof, force=self._force,
                 sign=self._calibration.sign, scale=self._scale,
                 official_joint=self._calibration.official_joint)
        return d


# --------------------------------------------------------------------------------------------
# Motor failure
# --------------------------------------------------------------------------------------------

class MotorPerturbation(_WindowedPerturbation):
    """Zeroes the robot's ``task.robot.spec.motor_failure`` actuators."""

    name = "motor"
    ROBOT_FACTS = ("motor_failure",)
    level_settable = True  # the level only sets the window's length

    def __init__(self, task, level: float):
        super().__init__(task, level)
        names = task.robot.spec.motor_failure
        if not names:
            raise ValueError(f"the {task.robot.spec.name} robot has no motor-failure actuators")
        self._names = names
        self._index = np.asarray([task.robot.actuator_index(n) for n in names], np.intp)
        self._apply_level(level)
        self._ctrl = None

    @property
    def actuator_indices(self) -> np.ndarray:
        return self._index.copy()

    def install(self, env) -> None:
        env.add_extra_hook("after_compile", self.after_compile)
        env.add_extra_hook("before_step", self.before_step)
        self.after_compile(env.physics, env.random_state)

    def _apply_level(self, level: float) -> None:
        self._level = float(level)
        self._last = WINDOW_START + int(round(self._level))

    def set_level(self, physics, level: float) -> None:
        del physics
        self._apply_level(level)

    def after_compile(self, physics, random_state):
        del random_state
        self._ctrl = physics.data.ptr.ctrl

    def before_step(self, physics, action, random_state):
        # Runs after task.before_step wrote the action into data.ctrl.
        del physics, action, random_state
        step = self._task.step_count
        if self.is_active(step):
            self._ctrl[self._index] = 0.0


    def describe(self) -> dict:
        d = super().describe()
        d.update(actuators=list(self._names), actuator_indices=self._index.tolist(),
                 duration=int(round(self._level)))
        return d


# --------------------------------------------------------------------------------------------
# nav2d walls and the barrier
# --------------------------------------------------------------------------------------------

WALL_LAYOUTS = ("center", "offset", "u")
#: The barrier (geometry: the task's ``spec.barrier``, a ``BarrierGeometry``): a straight box
#: perpendicular to the start-goal line through the path's midpoint, standing on one side of the
#: line (``side``) and reaching across it by the level D (m; D < 0: its tip stops short of the
#: line). It is long enough that its far end lies beyond the arena: the only way past is round
#: its tip.
BARRIER_SIDES = ("+", "-")


def reference_line(task) -> tuple[np.ndarray, np.ndarray]:
    """(start, goal) of the line the barrier and the walls are placed on: the task's default
    start-goal line (``task.reference_line``, nav2d's (0, 0) -> (3.5, 3.5)) where it has one,
    else its start and goal. A displaced start does not move them."""
    line = getattr(task, "reference_line", None)
    return line if line is not None else (task.start, task.goal)


def check_clear_of_start(boxes, start, radius: float, names) -> None:
    """ValueError unless the point (a sphere of ``radius``) at ``start`` is clear of every box
    (``detour.Box``; ``names``: how to call each in the message)."""
    p = np.asarray(start, np.float64)
    for box, name in zip(boxes, names, strict=True):
        d = float(box.distance(p))
        if d < radius:
            where = f"({p[0]:g}, {p[1]:g})"
            what = f"contains the start {where}" if d == 0.0 else (
                f"touches the point at the start {where} (distance {d:.3g} < the point's "
                f"radius {radius:g})")
            raise ValueError(f"{name} {what}; move the start or the box")


def _path_frame(start, goal):
    """(midpoint, unit path direction u, unit left normal n) of the start-goal line."""
    s = np.asarray(start, np.float64)
    g = np.asarray(goal, np.float64)
    u = (g - s) / np.linalg.norm(g - s)
    return (s + g) / 2, u, np.array([-u[1], u[0]])


def wall_segments(layout: str, half_length: float, start, goal) -> list[tuple[float, ...]]:
    """Wall centre lines ``(x0, y0, x1, y1)`` of a layout (see docs/tasks.md).

    ``u`` is the path direction start->goal, ``w`` the perpendicular (rotated -90 deg), ``m`` the
    midpoint of the path, ``L`` the level (half-length):

    - ``center``: one wall through ``m`` along ``w``, from ``-L`` to ``L``;
    - ``offset``: the same wall shifted by ``L/2`` along ``+w``: it still cuts the path, but the
      way round its ``-w`` end is shorter than round its ``+w`` end;
    - ``u``: a cup across the path, opening towards the start: the ``center`` wall plus two arms
      parallel to the path at ``w = +-L``, reaching back ``L/2`` towards the start (a trap for a
      greedy, straight-line controller).
    """
    if layout not in WALL_LAYOUTS:
        raise ValueError(f"wall layout must be one of {WALL_LAYOUTS}; got {layout!r}")
    L = float(half_length)
    if L <= 0:
        return []
    m, u, n = _path_frame(start, goal)
    w = -n
    segs = []
    if layout == "offset":
        c = m + 0.5 * L * w
        segs.append((c - L * w, c + L * w))
    else:
        segs.append((m - L * w, m + L * w))
    if layout == "u":
        for side in (-1.0, 1.0):
            a = m + side * L * w
            segs.append((a, a - 0.5 * L * u))
    return [tuple(float(v) for v in (*p0, *p1)) for p0, p1 in segs]


def segment_box(segment, geometry) -> detour.Box:
    """The wall box around a centre line: as long as the segment, ``geometry.half_thickness``
    thick (``geometry``: the task's ``BarrierGeometry``)."""
    x0, y0, x1, y1 = segment
    return detour.Box(center=((x0 + x1) / 2, (y0 + y1) / 2),
                      half_size=(0.5 * math.hypot(x1 - x0, y1 - y0), geometry.half_thickness),
                      yaw=math.atan2(y1 - y0, x1 - x0))


def barrier_box(reach: float, side: str, start, goal, geometry) -> detour.Box:
    """The barrier at level ``reach`` (D): along the left normal n of the start-goal line it
    spans ``[-D, geometry.length - D]`` (side ``+``: it stands on the left of the line, looking
    from start to goal, and its tip reaches D into the right half) or the mirror image (``-``);
    ``geometry.half_thickness`` thick (``geometry``: the task's ``BarrierGeometry``)."""
    if side not in BARRIER_SIDES:
        raise ValueError(f"barrier side must be one of {BARRIER_SIDES}; got {side!r}")
    m, _, n = _path_frame(start, goal)
    sign = 1.0 if side == "+" else -1.0
    length = geometry.length
    c = m + sign * (0.5 * length - float(reach)) * n
    return detour.Box(center=(float(c[0]), float(c[1])),
                      half_size=(0.5 * length, geometry.half_thickness),
                      yaw=math.atan2(n[1], n[0]))


#: The best return of any policy passing the barrier (either side: they are mirror images),
#: computed exactly by trajectory optimisation of the kinematic point with 1 mm clearance
#: (tasks/detour.py; regenerate with ``python -m tasks.detour``, 86 s), and the best return
#: without it (4.5·sqrt(2): four steps along the diagonal). Their difference is the paper's
#: Figure 8 quantity R_M(π*_M) − R_M(π*_M′) for the barrier at level D.
NAV2D_OPTIMAL_RETURN = -4.5 * math.sqrt(2)
BARRIER_PASSING_RETURN = {  # level D: best return passing the barrier
    -0.25: -6.366904660484741,  # cost 0.0029, 4 steps, clearance 0.2510
    -0.225: -6.440015217330537,  # cost 0.0761, 4 steps, clearance 0.2510
    -0.2: -6.511973107622314,  # cost 0.1480, 4 steps, clearance 0.2510
    -0.175: -6.582526163583246,  # cost 0.2186, 4 steps, clearance 0.2510
    -0.15: -6.651508808909496,  # cost 0.2875, 4 steps, clearance 0.2510
    -0.125: -6.718817879122146,  # cost 0.3549, 4 steps, clearance 0.2510
    -0.1: -6.784395108961969,  # cost 0.4204, 4 steps, clearance 0.2510
    -0.075: -6.848214476338828,  # cost 0.4843, 4 steps, clearance 0.2510
    -0.05: -6.910273032525428,  # cost 0.5463, 4 steps, clearance 0.2510
    -0.025: -6.970584242439442,  # cost 0.6066, 5 steps, clearance 0.2510
    0.0: -7.02917312922627,  # cost 0.6652, 4 steps, clearance 0.2510
    0.025: -7.0860727546476125,  # cost 0.7221, 4 steps, clearance 0.2510
    0.05: -7.14132160105768,  # cost 0.7774, 4 steps, clearance 0.2510
    0.075: -7.219335242286125,  # cost 0.8554, 4 steps, clearance 0.2510
    0.1: -7.301921809578445,  # cost 0.9380, 4 steps, clearance 0.2510
    0.125: -7.381946626890237,  # cost 1.0180, 4 steps, clearance 0.2510
    0.15: -7.45950421844995,  # cost 1.0955, 4 steps, clearance 0.2510
    0.175: -7.534685709706269,  # cost 1.1707, 4 steps, clearance 0.2510
    0.2: -7.607578748698483,  # cost 1.2436, 4 steps, clearance 0.2510
    0.225: -7.678267510281048,  # cost 1.3143, 4 steps, clearance 0.2510
    0.25: -7.746832756770697,  # cost 1.3829, 4 steps, clearance 0.2510
    0.275: -7.819088085087186,  # cost 1.4551, 4 steps, clearance 0.2510
    0.3: -7.916774472997694,  # cost 1.5528, 4 steps, clearance 0.2510
}


class Walls(composer.Entity):
    """Static boxes (``detour.Box``; contype 2: they collide with the point only,
    frictionless), ``half_height`` high. nav2d builds them through ``Nav2D.add_boxes``, which
    gives them the point's contact and the world its contact timestep."""

    def _build(self, boxes, solimp, solref, half_height: float, name: str = "walls",
               geom_prefix: str = "wall"):
        self._mjcf_root = mjcf.RootElement(model=name)
        self._geoms = []
        self._geom_ids = None
        for i, box in enumerate(boxes):
            yaw = box.yaw
            quat = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
            self._geoms.append(self._mjcf_root.worldbody.add(
                "geom", name=f"{geom_prefix}{i}", type="box",
                size=(*box.half_size, half_height),
                pos=(*box.center, half_height), quat=quat,
                contype=2, conaffinity=2, condim=1, solimp=solimp, solref=solref,
                rgba=(0.5, 0.5, 0.5, 1)))

    @property
    def mjcf_model(self):
        return self._mjcf_root

    @property
    def geoms(self):
        return tuple(self._geoms)

    def after_compile(self, physics, random_state):
        del random_state
        self._geom_ids = [int(physics.bind(g).element_id) for g in self._geoms]

    def move(self, physics, index: int, center) -> None:
        """Translates box ``index`` of a compiled model to ``center`` (x, y) and updates what
        the compiler derived from its position (as ``BoxObstacle.move``): the body's inertial
        frame and, through ``mj_setConst``, the qpos0 constants. Only for an entity of one box
        (its body's inertial frame is that box's centre). Reset the environment afterwards."""
        if len(self._geoms) != 1:
            raise ValueError("only a one-box Walls entity can be moved")
        model = physics.model
        g = self._geom_ids[index]
        model.geom_pos[g][:2] = center
        model.body_ipos[int(model.geom_bodyid[g])] = model.geom_pos[g]
        mujoco.mj_setConst(model.ptr, physics.data.ptr)


class WallPerturbation(Perturbation):
    """Walls across the task's default start-goal line (``wall_segments`` on
    ``reference_line(task)``: fixed in the world, whatever the start; ``spec.barrier`` sizes
    them)."""

    seed_free = True  # static boxes

    name = "wall"
    OPTIONS = {"layout": "center"}
    TASK_FACTS = ("barrier",)

    def __init__(self, task, level: float, layout: str = "center"):
        super().__init__(task, level)
        self._layout = layout
        self._geometry = geometry = task.spec.barrier
        self._segments = wall_segments(layout, self._level, *reference_line(task))
        self._boxes = [segment_box(sg, geometry) for sg in self._segments]
        check_clear_of_start(self._boxes, task.start, task.robot.radius,
                             [f"the {layout} wall at level {self._level:g} (box {i})"
                              for i in range(len(self._boxes))])
        # (the task builds them: the point's contact, and a box switches its world to the
        # contact timestep; L = 0 builds none and leaves the default world's physics)
        self._prop = task.add_boxes(self._boxes, name="walls")

    @property
    def layout(self) -> str:
        return self._layout

    @property
    def segments(self):
        return list(self._segments)

    @property
    def boxes(self) -> list[detour.Box]:
        return list(self._boxes)

    @property
    def prop(self) -> Walls:
        return self._prop

    def is_active(self, step: int) -> bool:
        del step
        return bool(self._segments)

    def describe(self) -> dict:
        d = super().describe()
        d.update(layout=self._layout, half_length=self._level,
                 segments=[list(s) for s in self._segments],
                 half_thickness=self._geometry.half_thickness,
                 point_radius=self._task.robot.radius)
        return d


class BarrierPerturbation(Perturbation):
    """The one-sided nav2d barrier (``barrier_box``): level D = how far its tip reaches across
    the default start-goal line (m; ``reference_line(task)``: the barrier stays fixed in the
    world when the start is displaced). The test whose levels span SMERL's ε-ball: passing it
    costs the best policy ``reference_returns`` (exact, precomputed from the default start) in
    the training world."""

    seed_free = True  # static boxes

    name = "barrier"
    OPTIONS = {"side": "+"}
    TASK_FACTS = ("barrier",)
    level_settable = True  # the box is translated at run time; the model is not recompiled

    def __init__(self, task, level: float, side: str = "+"):
        super().__init__(task, level)
        self._side = side
        self._geometry = geometry = task.spec.barrier
        self._box = barrier_box(self._level, side, *reference_line(task), geometry)
        self._check_start(self._level)
        self._prop = task.add_boxes([self._box], name="barrier")  # (see WallPerturbation)

    @property
    def side(self) -> str:
        return self._side

    @property
    def boxes(self) -> list[detour.Box]:
        return [self._box]

    @property
    def prop(self) -> Walls:
        return self._prop

    @staticmethod
    def reference_returns(levels) -> dict:
        """The exact best returns behind the level grid: the training task's optimum and, per
        level, the best return in the training task of a policy that passes the barrier (NaN
        for a level off the stored grid)."""
        passing = [BARRIER_PASSING_RETURN.get(round(float(lv), 6), math.nan) for lv in levels]
        return {"train_optimum": NAV2D_OPTIMAL_RETURN, "passing_optimum": passing,
                "source": "tasks/detour.py trajectory optimisation (1 mm clearance)"}

    def _check_start(self, level: float) -> None:
        check_clear_of_start(self._boxes_at(level), self._task.start, self._task.robot.radius,
                             [f"the barrier at level {level:g} (side {self._side})"])

    def _boxes_at(self, level: float) -> list[detour.Box]:
        return [barrier_box(level, self._side, *reference_line(self._task), self._geometry)]

    def set_level(self, physics, level: float) -> None:
        self._check_start(float(level))  # (before anything moves)
        self._level = float(level)
        self._box = self._boxes_at(self._level)[0]
        self._prop.move(physics, 0, self._box.center)

    def is_active(self, step: int) -> bool:
        del step
        return True

    def describe(self) -> dict:
        d = super().describe()
        d.update(side=self._side, reach=self._level, center=list(self._box.center),
                 half_size=list(self._box.half_size), yaw=self._box.yaw,
                 point_radius=self._task.robot.radius)
        return d


PERTURBATION_CLASSES = {
    "obstacle": ObstaclePerturbation,
    "force": ForcePerturbation,
    "motor": MotorPerturbation,
    "wall": WallPerturbation,
    "barrier": BarrierPerturbation,
}
