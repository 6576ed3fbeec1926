"""rerun recordings of every latent's rollout, made for comparing behaviours (docs/recordings.md).

``collect_rollout`` runs one deterministic episode of one latent and buffers, per control step, the
pose of every visible MuJoCo geom, the torso (or point) position, every hinge joint's angle, the
task reward, the discriminator's log q(z|s'), the x-velocity and whether the perturbation is
active, plus the ``Scene`` the episode ran in: the goal, the static boxes (the perturbation's and
the world's own) and the perturbation's label and time window. ``write_recording`` sends all
latents' buffers column-wise (one ``send_columns`` per entity and episode, the fast path of
rerun 0.41) with a default blueprint whose first screen answers "how do the latents differ
here": one large view overlaying every latent, with the goal and the perturbation drawn and
labelled; the per-latent views are secondary. ``write_overlay_figure`` draws the same overlay
with matplotlib (a PNG for reports). Open the file with ``rerun FILE.rrd``.

Entity tree::

    /overlay/latent_k/path     (planar) static LineStrips2D of the point's xy path, labelled
                               "latent k (return R)"; /overlay/latent_k/point: Points2D per step
    /overlay/latent_k/torso_path  (locomotion) the same for the torso's (x, z) path;
                               /overlay/latent_k/torso: Points2D per step
    /overlay/goal              planar: the goal's circle (its radius) and centre, labelled;
                               locomotion: the goal line x = goal (cheetah_goal), labelled
    /overlay/start             (planar) the start
    /overlay/boxes             the outlines of the static boxes, each labelled with what it is
                               ("barrier D = 0.1 m (side +)", "wall center, L = 1 m", "box 0",
                               "obstacle h = 0.2 m"): world xy (planar) or x-z above the floor
    /overlay/floor, /overlay/arena, /overlay/axes   the floor line (x-z) or the arena's bound
                               and world axes (xy)
    /timeseries/torso_x/latent_k   (locomotion) Scalars: torso x per step (+ .../goal: x = goal)
    /timeseries/gait/latent_k      (locomotion) Scalars: the gait joint's angle (rad) per step
    /timeseries/perturbation_window  Scalars 0/1 per step, for a perturbation that acts over a
                               time window (force, motor): 1 on the steps it acts, its label
                               (level, joint or actuators, steps) as the series name;
                               /timeseries/events: TextLog at the window's first and last step
    /latent_k/world/<geom>     static shape (Boxes3D, Capsules3D, ...) + Transform3D per step
    /latent_k/world/path       static LineStrips3D of the whole torso path
    /latent_k/world/body       Transform3D per step (translation: the torso / point position)
                               + a static Points3D at its origin
    /latent_k/reward           Scalars: task reward per step
    /latent_k/disc_logp        Scalars: log q(z=k | s_{t+1})
    /latent_k/x_velocity       Scalars
    /latent_k/xy               (2D tasks) Points2D of the point at its radius, /latent_k/xy_path,
                               /latent_k/walls, /latent_k/goal, /latent_k/axes

A perturbation that is geometry (the barrier, the walls, the obstacle) is drawn, not plotted: it
is there on every step, so a 0/1 series of it would be a constant line. (Earlier recordings had
such a ``/latent_k/perturbation`` series per latent.)

3D views follow the torso: each view's eye starts beside the torso's first position
(``EYE_OFFSET``) and tracks ``/latent_k/world/body``, so a robot fills its view wherever it runs.

2D views show world axes, x to the right and y (planar) or z (locomotion) up. rerun's 2D views
always put +y down (view coordinates apply to 3D views only), so everything logged to a 2D view
is in screen coordinates ``(x, -y)`` (``to_screen``); ``/latent_k/axes`` draws the world's +x
and +y. Box outlines come from the compiled model's true pose (geom_xpos, geom_xmat,
geom_size): any rotation or layout draws where it is. The point is drawn at the radius of its
sphere geom.

Step 0 is the state after reset (reward 0); step t ≥ 1 is the state after the t-th action; a
perturbation active on step t acted during the t-th action.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from smerl_dmc import files

# mjtGeom
_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH = 0, 2, 3, 4, 5, 6, 7
_HINGE = 3  # mjtJoint
_LATENT_COLORS = np.array([
    [230, 80, 80], [60, 140, 230], [70, 180, 90], [240, 170, 40], [160, 90, 200],
    [40, 190, 190], [200, 120, 60], [120, 120, 120], [230, 100, 180], [150, 180, 60],
], dtype=np.uint8)
_GOAL_COLOR = [40, 170, 60]
_BOX_COLOR = [90, 90, 90]
_WINDOW_COLOR = [200, 60, 160]


# Where a 3D view's eye starts, relative to the torso's first position: 3.5 m to the side (-y),
# 1 m above; it then tracks the torso.
EYE_OFFSET = np.array([0.0, -3.5, 1.0])
#: the gait joint: the first hinge joint whose name contains one of these (in this order of
#: preference): the thigh or the hip swings once per stride
GAIT_JOINT_HINTS = ("thigh", "hip")


def latent_color(k: int) -> np.ndarray:
    return _LATENT_COLORS[k % len(_LATENT_COLORS)]


def to_screen(xy: np.ndarray) -> np.ndarray:
    """World (x, y) to the coordinates of rerun's 2D view (+y down): (x, -y)."""
    out = np.array(xy, dtype=float, copy=True)
    out[..., 1] *= -1.0
    return out


def box_corners(xpos: np.ndarray, xmat: np.ndarray, size: np.ndarray) -> np.ndarray:
    """The 8 world corners ``[8, 3]`` of a box geom: centre ``xpos``, rotation ``xmat`` (row-major
    3x3, MuJoCo's geom_xmat: columns are the box axes), half-sizes ``size``."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    rot = np.asarray(xmat, float).reshape(3, 3)
    return np.asarray(xpos, float) + (signs * np.asarray(size, float)) @ rot.T


def convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull ``[H, 2]`` of 2D points (monotone chain; duplicate and
    collinear points dropped)."""
    pts = sorted({(round(float(x), 12), round(float(y), 12)) for x, y in points})
    if len(pts) <= 2:
        return np.array(pts, float)

    def half(seq):
        out = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(reversed(pts))
    return np.array(lower[:-1] + upper[:-1], float)


def box_outline_xy(xpos: np.ndarray, xmat: np.ndarray, size: np.ndarray) -> np.ndarray:
    """The outline ``[H, 2]`` (counter-clockwise, world x/y) of a box geom seen from above: the
    hull of its corners' projections (the rotated rectangle for a box turned about z)."""
    return convex_hull_2d(box_corners(xpos, xmat, size)[:, :2])


def box_outline_xz(xpos: np.ndarray, xmat: np.ndarray, size: np.ndarray,
                   floor: float | None = 0.0) -> np.ndarray:
    """The outline ``[H, 2]`` (world x/z) of a box geom seen from the side (-y), the part above
    ``floor`` only (None: all of it); empty ``[0, 2]`` when it is all below."""
    hull = convex_hull_2d(box_corners(xpos, xmat, size)[:, [0, 2]])
    return hull if floor is None else clip_above(hull, floor)


def clip_above(polygon: np.ndarray, level: float) -> np.ndarray:
    """The part of a convex polygon ``[H, 2]`` with second coordinate >= ``level``
    (Sutherland-Hodgman against one half-plane); ``[0, 2]`` when none of it is."""
    poly = np.asarray(polygon, float)
    out = []
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        ina, inb = a[1] >= level, b[1] >= level
        if ina:
            out.append(a)
        if ina != inb:
            t = (level - a[1]) / (b[1] - a[1])
            out.append(a + t * (b - a))
    return np.array(out, float).reshape(-1, 2)


def circle(center, radius: float, n: int = 64) -> np.ndarray:
    """A closed polygon ``[n + 1, 2]`` round ``center``."""
    t = np.linspace(0.0, 2 * math.pi, n + 1)
    return np.asarray(center, float) + radius * np.stack([np.cos(t), np.sin(t)], axis=1)


def _body_sphere_radius(physics, body_xyz: np.ndarray) -> float | None:
    """Radius of the sphere geom centred on the tracked body (the nav2d point), or None."""
    model, data = physics.model, physics.data
    best, radius = 1e-6, None
    for g in range(model.ngeom):
        if model.geom_type[g] != _SPHERE:
            continue
        d = float(np.linalg.norm(data.geom_xpos[g] - body_xyz))
        if d <= best:
            best, radius = d, float(model.geom_size[g, 0])
    return radius


# --------------------------------------------------------------------------------------------
# The scene: goal, boxes, perturbation
# --------------------------------------------------------------------------------------------


def _fmt(v) -> str:
    return f"{float(v):g}"


def perturbation_label(info: dict | None) -> str | None:
    """What a perturbation is, in words, from its ``describe()`` (name, level and the facts of
    its kind): e.g. ``"force level 500 (-500 on joint bthigh, pulse)"``, ``"barrier D = 0.1 m
    (side +)"``. None without one."""
    if not info:
        return None
    name, level = info.get("name", "perturbation"), info.get("level")
    if name == "force" and "force" in info:
        return (f"force level {_fmt(level)} ({float(info['force']):+g} on joint "
                f"{str(info.get('joint', '?')).split('/')[-1]}, {info.get('mode', '')})")
    if name == "motor" and "actuators" in info:
        acts = ", ".join(str(a).split("/")[-1] for a in info["actuators"])
        return f"motor failure level {_fmt(level)} ({acts} zeroed)"
    if name == "obstacle" and "height" in info:
        return f"obstacle h = {_fmt(info['height'])} m"
    if name == "barrier" and "reach" in info:
        return f"barrier D = {_fmt(info['reach'])} m (side {info.get('side', '?')})"
    if name == "wall" and "layout" in info:
        return f"wall {info['layout']}, L = {_fmt(info.get('half_length', level))} m"
    return f"{name} level {_fmt(level)}" if level is not None else str(name)


def window_text(window) -> str:
    """``"steps 10–15"`` / ``"steps 10–end"`` for a (first, last) window (last None: the end)."""
    first, last = window
    return f"steps {first}–{'end' if last is None else last}"


@dataclasses.dataclass
class Scene:
    """What a view of the episodes draws besides the latents: the same for every latent.

    ``boxes``: (label, outline ``[H, 2]``) of every static box, in the view's plane: world
    (x, y) for a planar task, (x, z) above the floor otherwise. ``window``: (first, last)
    control steps (last None: the episode's end) of a perturbation that acts over time
    (force, motor); None for geometry (barrier, walls, obstacle) or none."""

    planar: bool
    start_xy: np.ndarray | None = None
    goal_xy: np.ndarray | None = None
    goal_radius: float | None = None
    goal_x: float | None = None
    bound: float | None = None
    boxes: list[tuple[str, np.ndarray]] = dataclasses.field(default_factory=list)
    perturbation: str | None = None
    perturbation_info: dict | None = None
    window: tuple[int, int | None] | None = None

    @property
    def window_label(self) -> str | None:
        if self.window is None or self.perturbation is None:
            return None
        return f"{self.perturbation}, {window_text(self.window)}"


def _prop_geoms(physics, prop) -> list[int]:
    ids = np.atleast_1d(physics.bind(prop.mjcf_model.find_all("geom")).element_id)
    return [int(g) for g in ids if physics.model.geom_type[g] == _BOX]


def _world_boxes(env, physics, label: str | None) -> list[tuple[str, int]]:
    """(label, geom id) of the perturbation prop's box geoms and of the task's own boxes
    (``env.task.boxes_prop``: nav2d's ``boxes`` option)."""
    out = []
    pert = env.perturbation
    prop = getattr(pert, "prop", None) if pert is not None else None
    if prop is not None:  # (every box of the perturbation carries its label)
        out += [(label or pert.name, g) for g in _prop_geoms(physics, prop)]
    own = getattr(getattr(env, "task", None), "boxes_prop", None)
    if own is not None:
        out += [(f"box {i}", g) for i, g in enumerate(_prop_geoms(physics, own))]
    return out


def collect_scene(env, body_xyz0: np.ndarray, *, planar_xy: bool) -> Scene:
    """The scene of ``env`` after a reset (duck-typed: ``env.task.goal`` a point (x, y) or a
    line x, ``env.task.goal_radius``, ``env.task.bound``; ``env.perturbation``)."""
    physics = env.physics
    model, data = physics.model, physics.data
    pert = env.perturbation
    info = None
    if pert is not None:
        info = pert.describe() if hasattr(pert, "describe") else {"name": pert.name,
                                                                   "level": pert.level}
    label = perturbation_label(info)
    scene = Scene(planar=planar_xy, perturbation=label, perturbation_info=info)
    task = getattr(env, "task", None)
    goal = getattr(task, "goal", None)
    if goal is not None:
        g = np.asarray(goal, float)
        if planar_xy and g.shape == (2,):
            scene.goal_xy = g
            radius = getattr(task, "goal_radius", None)
            scene.goal_radius = None if radius is None else float(radius)
        elif g.ndim == 0:
            scene.goal_x = float(g)
    if planar_xy:
        scene.start_xy = np.asarray(body_xyz0, float)[:2].copy()
        bound = getattr(task, "bound", None)
        scene.bound = None if bound is None else float(bound)
    for name, g in _world_boxes(env, physics, label):
        if planar_xy:
            outline = box_outline_xy(data.geom_xpos[g], data.geom_xmat[g], model.geom_size[g])
        else:
            outline = box_outline_xz(data.geom_xpos[g], data.geom_xmat[g], model.geom_size[g])
        if len(outline):
            scene.boxes.append((name, outline))
    if pert is not None and getattr(pert, "prop", None) is None:  # acts over time
        first, last = pert.window()
        scene.window = (int(first), None if math.isinf(last) else int(last))
    return scene


# --------------------------------------------------------------------------------------------
# Rollouts
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Rollout:
    """One latent's episode, buffered as arrays (T+1 states, T actions)."""

    latent: int
    geom_names: list[str]
    geom_types: np.ndarray          # [G]
    geom_sizes: np.ndarray          # [G, 3]
    geom_rgba: np.ndarray           # [G, 4]
    geom_xpos: np.ndarray           # [T+1, G, 3]
    geom_xquat: np.ndarray          # [T+1, G, 4]  xyzw (rerun order)
    body_xyz: np.ndarray            # [T+1, 3]
    reward: np.ndarray              # [T+1]  (0 at step 0)
    disc_logp: np.ndarray           # [T+1]  (nan at step 0)
    x_velocity: np.ndarray          # [T+1]
    perturbation_active: np.ndarray  # [T+1] float 0/1
    task_return: float
    planar_xy: bool = False
    wall_outlines: list[np.ndarray] = dataclasses.field(default_factory=list)  # [H, 2] world xy
    point_radius: float | None = None  # (planar) radius of the point's sphere geom
    joint_names: list[str] = dataclasses.field(default_factory=list)  # hinge joints
    joint_angles: np.ndarray | None = None  # [T+1, J] (rad)
    scene: Scene | None = None

    @property
    def num_steps(self) -> int:
        return len(self.reward) - 1

    @property
    def gait_joint(self) -> str | None:
        """The joint whose angle the gait plot shows (``GAIT_JOINT_HINTS``), or None."""
        return gait_joint(self.joint_names)

    def joint_angle(self, name: str) -> np.ndarray:
        return self.joint_angles[:, self.joint_names.index(name)]


def gait_joint(names) -> str | None:
    """The first hinge joint whose name has a ``GAIT_JOINT_HINTS`` word (roots excluded), else
    the first non-root hinge, else None."""
    candidates = [n for n in names if "root" not in n]
    for hint in GAIT_JOINT_HINTS:
        for n in candidates:
            if hint in n:
                return n
    return candidates[0] if candidates else None


def _visible_geoms(physics) -> list[int]:
    model = physics.model
    keep = []
    for g in range(model.ngeom):
        if model.geom_rgba[g, 3] == 0 or model.geom_group[g] >= 3:
            continue
        if model.geom_type[g] not in (_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX):
            continue
        keep.append(g)
    return keep


def _hinges(physics) -> tuple[list[str], np.ndarray]:
    model = physics.model
    ids = [j for j in range(model.njnt) if model.jnt_type[j] == _HINGE]
    names = [(model.id2name(j, "joint") or f"joint_{j}").split("/")[-1] for j in ids]
    return names, np.array([int(model.jnt_qposadr[j]) for j in ids], np.intp)


def _quat_xyzw(xmat: np.ndarray) -> np.ndarray:
    """Row-major 3x3 rotation matrices [..., 9] to quaternions [..., 4] in xyzw order."""
    import mujoco

    flat = xmat.reshape(-1, 9)
    out = np.empty((len(flat), 4))
    q = np.empty(4)
    for i, m in enumerate(flat):
        mujoco.mju_mat2Quat(q, m)
        out[i] = (q[1], q[2], q[3], q[0])
    return out.reshape(xmat.shape[:-1] + (4,))


def collect_rollout(env, policy, latent: int, *, deterministic: bool = True,
                    planar_xy: bool = False) -> Rollout:
    """Runs one episode of ``latent``; ``env`` must expose ``physics``, ``measurements()`` and
    ``perturbation`` (docs/interfaces.md)."""
    ts = env.reset()
    physics = env.physics
    geoms = _visible_geoms(physics)
    model = physics.model
    names = []
    for g in geoms:
        name = model.id2name(g, "geom") or f"geom_{g}"
        names.append(name.replace("/", "_"))
    joint_names, qadr = _hinges(physics)
    xpos, xmat, body, rew, logp, xvel, active, angles = [], [], [], [], [], [], [], []

    def snapshot(reward: float, lp: float):
        physics_now = env.physics
        m = env.measurements()
        xpos.append(np.array(physics_now.data.geom_xpos[geoms]))
        xmat.append(np.array(physics_now.data.geom_xmat[geoms]))
        angles.append(np.array(physics_now.data.qpos[qadr]))
        body.append(np.asarray(m["body_xyz"], dtype=float))
        rew.append(reward)
        logp.append(lp)
        xvel.append(float(m["x_velocity"]))
        pert = env.perturbation
        active.append(float(pert.is_active(int(m["step"])) if pert is not None else 0.0))

    snapshot(0.0, np.nan)
    scene = collect_scene(env, body[0], planar_xy=planar_xy)
    outlines, radius = [], None
    if planar_xy:
        outlines = [o for _, o in scene.boxes]
        radius = _body_sphere_radius(physics, body[0])
    has_disc = hasattr(policy, "discriminator_log_prob")
    z = np.array([latent])
    total = 0.0
    while not ts.last():
        obs = policy.flatten(ts.observation)[None]
        action = np.asarray(policy.act(obs, z, deterministic=deterministic))[0]
        ts = env.step(action)
        total += ts.reward
        lp = np.nan
        if has_disc:
            lp = float(policy.discriminator_log_prob(policy.flatten(ts.observation)[None], z)[0])
        snapshot(float(ts.reward), lp)
    return Rollout(
        latent=int(latent), geom_names=names,
        geom_types=np.array(model.geom_type[geoms]), geom_sizes=np.array(model.geom_size[geoms]),
        geom_rgba=np.array(model.geom_rgba[geoms]),
        geom_xpos=np.stack(xpos), geom_xquat=_quat_xyzw(np.stack(xmat)),
        body_xyz=np.stack(body), reward=np.array(rew), disc_logp=np.array(logp),
        x_velocity=np.array(xvel), perturbation_active=np.array(active), task_return=total,
        planar_xy=planar_xy, wall_outlines=outlines, point_radius=radius,
        joint_names=joint_names, joint_angles=np.stack(angles),
        scene=scene,
    )


# --------------------------------------------------------------------------------------------
# The rerun recording
# --------------------------------------------------------------------------------------------


def _shape_archetype(rr, gtype: int, size: np.ndarray, rgba: np.ndarray):
    color = (np.clip(rgba, 0, 1) * 255).astype(np.uint8)
    if gtype == _BOX:
        return rr.Boxes3D(half_sizes=[size], colors=[color], fill_mode="solid")
    if gtype == _SPHERE:
        return rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=[color], fill_mode="solid")
    if gtype == _ELLIPSOID:
        return rr.Ellipsoids3D(half_sizes=[size], colors=[color], fill_mode="solid")
    if gtype == _CAPSULE:
        return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]],
                             translations=[[0, 0, -size[1]]], colors=[color])
    if gtype == _CYLINDER:
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=[color],
                              fill_mode="solid")
    if gtype == _PLANE:  # infinite planes are clipped to a 20 m x 4 m strip
        hx = size[0] if size[0] > 0 else 10.0
        hy = min(size[1], 2.0) if size[1] > 0 else 2.0
        return rr.Boxes3D(half_sizes=[[min(hx, 10.0), hy, 0.001]], colors=[color],
                          fill_mode="solid")
    raise ValueError(f"unsupported geom type {gtype}")


def eye_controls(latent: int, torso_start: np.ndarray):
    """A 3D view's eye: beside the torso's first position, looking at it, tracking the torso."""
    import rerun.blueprint as rrb

    start = np.asarray(torso_start, float)
    return rrb.EyeControls3D(position=start + EYE_OFFSET, look_target=start, eye_up=[0, 0, 1],
                             tracking_entity=f"/latent_{latent}/world/body")


def view_plane(rollout: Rollout) -> np.ndarray:
    """The path an overlay draws: world (x, y) of the point (planar) or (x, z) of the torso."""
    return rollout.body_xyz[:, :2] if rollout.planar_xy else rollout.body_xyz[:, [0, 2]]


def _goal_top(rollouts) -> float:
    return max(1.0, float(max(np.max(r.body_xyz[:, 2]) for r in rollouts)) + 0.3)


def screen_bounds(rollouts: list[Rollout], margin: float = 0.5, *, scene: bool = False):
    """(x_range, y_range) of a 2D view, in screen coordinates, framing every path and wall
    (``scene``: also the goal and the scene's boxes, as the overlay view draws them)."""
    xy = [to_screen(view_plane(r)) for r in rollouts]
    xy += [to_screen(o) for r in rollouts for o in r.wall_outlines if len(o)]
    sc = rollouts[0].scene if scene else None
    if sc is not None:
        xy += [to_screen(o) for _, o in sc.boxes]
        if sc.goal_xy is not None:
            xy.append(to_screen(circle(sc.goal_xy, sc.goal_radius or 0.0)))
        if sc.goal_x is not None:
            xy.append(to_screen(np.array([[sc.goal_x, 0.0], [sc.goal_x, _goal_top(rollouts)]])))
    pts = np.concatenate(xy)
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    return [float(lo[0]), float(hi[0])], [float(lo[1]), float(hi[1])]


def overlay_name(scene: Scene | None, planar: bool) -> str:
    what = "paths (x, y)" if planar else "torso paths (x, z)"
    parts = ["goal"] if scene is not None and (scene.goal_xy is not None
                                               or scene.goal_x is not None) else []
    if scene is not None and scene.perturbation and scene.window is None:
        parts.append(scene.perturbation)
    if scene is not None and any(label.startswith("box") for label, _ in scene.boxes):
        parts.append("boxes")
    return f"all latents: {what}" + (f" with {', '.join(parts)}" if parts else "")


def blueprint(latents: list[int], *, planar_xy: bool = False, torso_starts=None,
              bounds=None, overlay_bounds=None, scene: Scene | None = None,
              gait: str | None = None):
    """The default layout: on top, the view overlaying every latent (large) beside the
    series that compare them; below, the per-latent views (secondary). ``torso_starts``: per
    latent, the torso's first position (3D views' eyes start beside it); ``bounds`` /
    ``overlay_bounds``: (x_range, y_range) of the per-latent and the overlay 2D views (screen
    coordinates); ``gait``: the gait joint's name (locomotion)."""
    import rerun.blueprint as rrb

    def bounds2d(b):
        return {} if b is None else {
            "visual_bounds": rrb.VisualBounds2D(x_range=b[0], y_range=b[1])}

    overlay = rrb.Spatial2DView(origin="/overlay", contents="$origin/**",
                                name=overlay_name(scene, planar_xy), **bounds2d(overlay_bounds))
    window = []
    if scene is not None and scene.window is not None:
        window = [rrb.TimeSeriesView(
            name=f"perturbation window (1 = on): {scene.window_label}", origin="/",
            contents=["/timeseries/perturbation_window"])]

    def latent_series(name):
        return rrb.TimeSeriesView(name=f"{name}, all latents", origin="/",
                                  contents=[f"/latent_{k}/{name}" for k in latents])

    if planar_xy:
        views = [rrb.Spatial2DView(origin=f"/latent_{k}", name=f"z={k}",
                                   contents=["$origin/xy", "$origin/xy_path", "$origin/walls",
                                             "$origin/goal", "$origin/axes"],
                                   **bounds2d(bounds))
                 for k in latents]
        side = rrb.Vertical(latent_series("reward"), latent_series("disc_logp"), *window)
        top = rrb.Horizontal(overlay, side, column_shares=[3, 1])
        layout = rrb.Vertical(top, rrb.Grid(*views), row_shares=[3, 1])
    else:
        starts = torso_starts if torso_starts is not None else [np.zeros(3)] * len(latents)
        views = [rrb.Spatial3DView(origin=f"/latent_{k}/world", name=f"z={k}",
                                   contents="$origin/**", eye_controls=eye_controls(k, start))
                 for k, start in zip(latents, starts, strict=True)]
        torso_x = rrb.TimeSeriesView(
            name="torso x (m), all latents" + (
                f"; goal x = {scene.goal_x:g}" if scene and scene.goal_x is not None else ""),
            origin="/timeseries/torso_x", contents="$origin/**")
        gait_view = rrb.TimeSeriesView(
            name=f"gait: {gait or 'joint'} angle (rad), all latents", origin="/timeseries/gait",
            contents="$origin/**")
        series = rrb.Horizontal(torso_x, gait_view, *window,
                                column_shares=[2, 2] + [1] * len(window))
        secondary = rrb.Horizontal(
            rrb.Grid(*views),
            rrb.Vertical(latent_series("reward"), latent_series("disc_logp"),
                         latent_series("x_velocity")),
            column_shares=[3, 1])
        layout = rrb.Vertical(overlay, series, secondary, row_shares=[2, 1.5, 1])
    return rrb.Blueprint(layout, rrb.TimePanel(timeline="step", play_state="paused"),
                         collapse_panels=True)


def _label(ro: Rollout) -> str:
    return f"latent {ro.latent} (return {ro.task_return:.2f})"


def _log_overlay(rec, rr, rollouts: list[Rollout], scene: Scene, idx_of) -> None:
    """The ``/overlay`` and ``/timeseries`` entities (module docstring)."""
    planar = scene.planar
    boxes = [to_screen(np.vstack([o, o[:1]])) for _, o in scene.boxes]
    if boxes:
        rec.log("/overlay/boxes", rr.LineStrips2D(
            boxes, colors=[_BOX_COLOR], radii=[0.02], labels=[lb for lb, _ in scene.boxes],
            show_labels=True, draw_order=10.0), static=True)
    if planar:
        if scene.goal_xy is not None:
            r = scene.goal_radius or 0.0
            rec.log("/overlay/goal", rr.LineStrips2D(
                [to_screen(circle(scene.goal_xy, r))], colors=[_GOAL_COLOR], radii=[0.02],
                labels=[f"goal (r = {r:g})"], show_labels=True, draw_order=11.0), static=True)
            rec.log("/overlay/goal/center", rr.Points2D(
                [to_screen(scene.goal_xy)], radii=[0.05], colors=[_GOAL_COLOR]), static=True)
        if scene.start_xy is not None:
            rec.log("/overlay/start", rr.Points2D(
                [to_screen(scene.start_xy)], radii=[0.07], colors=[[30, 30, 30]],
                labels=["start"], show_labels=True, draw_order=12.0), static=True)
        if scene.bound is not None:
            b = scene.bound
            square = np.array([[-b, -b], [b, -b], [b, b], [-b, b], [-b, -b]])
            rec.log("/overlay/arena", rr.LineStrips2D(
                [to_screen(square)], colors=[[170, 170, 170]], radii=[0.01],
                labels=[f"arena bound ±{b:g}"]), static=True)
        rec.log("/overlay/axes", rr.Arrows2D(
            origins=[[0.0, 0.0], [0.0, 0.0]], vectors=to_screen(np.eye(2)),
            labels=["+x", "+y"], colors=[[220, 60, 60], [60, 180, 60]]), static=True)
    else:
        xs = np.concatenate([r.body_xyz[:, 0] for r in rollouts])
        lo, hi = float(xs.min()) - 1.0, float(xs.max()) + 1.0
        if scene.goal_x is not None:
            lo, hi = min(lo, scene.goal_x - 1.0), max(hi, scene.goal_x + 1.0)
        rec.log("/overlay/floor", rr.LineStrips2D(
            [to_screen(np.array([[lo, 0.0], [hi, 0.0]]))], colors=[[120, 100, 80]],
            radii=[0.01], labels=["floor z = 0"]), static=True)
        if scene.goal_x is not None:
            top = _goal_top(rollouts)
            rec.log("/overlay/goal", rr.LineStrips2D(
                [to_screen(np.array([[scene.goal_x, 0.0], [scene.goal_x, top]]))],
                colors=[_GOAL_COLOR], radii=[0.02], labels=[f"goal x = {scene.goal_x:g}"],
                show_labels=True, draw_order=11.0), static=True)
    longest = max(rollouts, key=lambda r: len(r.reward))
    for ro in rollouts:
        k, color, idx = ro.latent, latent_color(ro.latent), idx_of(ro)
        T = len(ro.reward)
        xy = to_screen(view_plane(ro))
        name = "path" if planar else "torso_path"
        rec.log(f"/overlay/latent_{k}/{name}", rr.LineStrips2D(
            [xy], colors=[color], radii=[0.025], labels=[_label(ro)], show_labels=True,
            draw_order=20.0), static=True)
        radius = ro.point_radius if (planar and ro.point_radius is not None) else 0.06
        rec.send_columns(f"/overlay/latent_{k}/{'point' if planar else 'torso'}", idx,
                         rr.Points2D.columns(positions=xy, radii=np.full(T, radius),
                                             colors=np.tile(color, (T, 1))))
        if not planar:
            rec.log(f"/timeseries/torso_x/latent_{k}", rr.SeriesLines(
                colors=[color], names=[f"latent {k}"]), static=True)
            rec.send_columns(f"/timeseries/torso_x/latent_{k}", idx,
                             rr.Scalars.columns(scalars=ro.body_xyz[:, 0]))
            joint = ro.gait_joint
            if joint is not None:
                rec.log(f"/timeseries/gait/latent_{k}", rr.SeriesLines(
                    colors=[color], names=[f"latent {k}: {joint}"]), static=True)
                rec.send_columns(f"/timeseries/gait/latent_{k}", idx,
                                 rr.Scalars.columns(scalars=ro.joint_angle(joint)))
    if not planar and scene.goal_x is not None:
        rec.log("/timeseries/torso_x/goal", rr.SeriesLines(
            colors=[_GOAL_COLOR], names=[f"goal x = {scene.goal_x:g}"]), static=True)
        rec.send_columns("/timeseries/torso_x/goal", idx_of(longest), rr.Scalars.columns(
            scalars=np.full(len(longest.reward), scene.goal_x)))
    if scene.window is not None:
        label = scene.window_label
        rec.log("/timeseries/perturbation_window", rr.SeriesLines(
            colors=[_WINDOW_COLOR], names=[f"{label} (1 = on)"],
            interpolation_mode="StepAfter"), static=True)
        rec.send_columns("/timeseries/perturbation_window", idx_of(longest),
                         rr.Scalars.columns(scalars=longest.perturbation_active))
        on = np.flatnonzero(longest.perturbation_active > 0)
        if len(on):
            rec.set_time("step", sequence=int(on[0]))
            rec.log("/timeseries/events", rr.TextLog(f"{label}: on", level="WARN"))
            rec.set_time("step", sequence=int(on[-1]))
            rec.log("/timeseries/events", rr.TextLog(
                f"{label}: last step on" + (" (the episode's end)"
                                            if on[-1] == len(longest.reward) - 1 else ""),
                level="INFO"))
            rec.reset_time()


def write_recording(path: str, rollouts: list[Rollout], *, dt: float,
                    recording_id: str = "smerl", properties: dict[str, Any] | None = None) -> str:
    """Writes all rollouts into one .rrd (atomically: a temp file renamed at the end)."""
    import rerun as rr

    if not rollouts:
        raise ValueError("no rollouts to record")
    planar = rollouts[0].planar_xy
    scene = rollouts[0].scene
    if scene is None:  # (a Rollout built by hand)
        scene = Scene(planar=planar, boxes=[("box", o) for o in rollouts[0].wall_outlines])
    gait = rollouts[0].gait_joint if not planar else None
    bp = blueprint([r.latent for r in rollouts], planar_xy=planar,
                   torso_starts=[r.body_xyz[0] for r in rollouts],
                   bounds=screen_bounds(rollouts) if planar else None,
                   overlay_bounds=screen_bounds(rollouts, scene=True), scene=scene, gait=gait)

    def idx_of(ro):
        T = len(ro.reward)
        return [rr.TimeColumn("step", sequence=np.arange(T)),
                rr.TimeColumn("sim_time", duration=np.arange(T) * dt)]

    with files.atomic_path(path) as tmp:
        with rr.RecordingStream("smerl_dmc", recording_id=recording_id) as rec:
            rec.save(tmp, default_blueprint=bp)
            rec.set_log_time_enabled(False)
            if properties:
                rec.send_property("run", rr.AnyValues(**{k: str(v) for k, v in properties.items()}))
            if scene.perturbation:
                rec.send_property("perturbation", rr.AnyValues(
                    label=scene.perturbation,
                    window="" if scene.window is None else window_text(scene.window)))
            _log_overlay(rec, rr, rollouts, scene, idx_of)
            for ro in rollouts:
                k = ro.latent
                color = latent_color(k)
                T = len(ro.reward)
                idx = idx_of(ro)
                base = f"/latent_{k}"
                rec.log(f"{base}/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
                for g, name in enumerate(ro.geom_names):
                    ent = f"{base}/world/{name}"
                    rec.log(ent, _shape_archetype(rr, int(ro.geom_types[g]), ro.geom_sizes[g],
                                                  ro.geom_rgba[g]), static=True)
                    rec.send_columns(ent, idx, rr.Transform3D.columns(
                        translation=ro.geom_xpos[:, g], quaternion=ro.geom_xquat[:, g]))
                rec.log(f"{base}/world/path", rr.LineStrips3D([ro.body_xyz], colors=[color]),
                        static=True)
                # The torso as a moving frame (what the 3D view's eye tracks) with a point at it.
                rec.log(f"{base}/world/body", rr.Points3D([[0.0, 0.0, 0.0]], radii=[0.05],
                                                          colors=[color]), static=True)
                rec.send_columns(f"{base}/world/body", idx,
                                 rr.Transform3D.columns(translation=ro.body_xyz))
                for name, values in (("reward", ro.reward), ("disc_logp", ro.disc_logp),
                                     ("x_velocity", ro.x_velocity)):
                    rec.log(f"{base}/{name}", rr.SeriesLines(colors=[color], names=[f"z={k}"]),
                            static=True)
                    rec.send_columns(f"{base}/{name}", idx, rr.Scalars.columns(scalars=values))
                if planar:  # 2D view: screen coordinates (x, -y), world y up (module docstring)
                    xy = to_screen(ro.body_xyz[:, :2])
                    radius = ro.point_radius if ro.point_radius is not None else 0.1
                    rec.log(f"{base}/xy_path", rr.LineStrips2D([xy], colors=[color]), static=True)
                    rec.send_columns(f"{base}/xy", idx, rr.Points2D.columns(
                        positions=xy, radii=np.full(T, radius), colors=np.tile(color, (T, 1))))
                    if ro.wall_outlines:
                        rec.log(f"{base}/walls", rr.LineStrips2D(
                            [to_screen(np.vstack([o, o[:1]])) for o in ro.wall_outlines],
                            colors=[_BOX_COLOR], radii=[0.015]), static=True)
                    if scene.goal_xy is not None:
                        rec.log(f"{base}/goal", rr.LineStrips2D(
                            [to_screen(circle(scene.goal_xy, scene.goal_radius or 0.0))],
                            colors=[_GOAL_COLOR], radii=[0.015]), static=True)
                    rec.log(f"{base}/axes", rr.Arrows2D(
                        origins=[[0.0, 0.0], [0.0, 0.0]], vectors=to_screen(np.eye(2)),
                        labels=["+x", "+y"], colors=[[220, 60, 60], [60, 180, 60]]), static=True)
            rec.flush()
    return path


# --------------------------------------------------------------------------------------------
# The report figure: the same overlay, with matplotlib
# --------------------------------------------------------------------------------------------


def _mpl_color(k: int):
    return tuple(latent_color(k) / 255.0)


def _shade_window(ax, scene: Scene, longest: Rollout, *, label: bool) -> None:
    on = np.flatnonzero(longest.perturbation_active > 0)
    if scene.window is None or not len(on):
        return
    color = np.array(_WINDOW_COLOR) / 255
    ax.axvspan(on[0] - 0.5, on[-1] + 0.5, color=color, alpha=0.15,
               label=scene.window_label if label else None)
    name = (scene.perturbation_info or {}).get("name", "perturbation")
    ax.annotate(f" {name} on, {window_text(scene.window)}", (on[-1] + 0.5, 1.0),
                xycoords=("data", "axes fraction"), va="top", fontsize=7, color=color)


def write_overlay_figure(path: str, rollouts: list[Rollout], *, title: str | None = None,
                         dt: float | None = None) -> str:
    """A PNG of the overlay view (atomically): planar tasks, every latent's xy path with the
    start, the goal (its radius) and every box, labelled; locomotion, the torso's (x, z) path
    with the floor, the goal line and the obstacle, the torso x and the gait joint's angle
    against time with the perturbation's window shaded and labelled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    if not rollouts:
        raise ValueError("no rollouts to draw")
    scene = rollouts[0].scene or Scene(planar=rollouts[0].planar_xy)
    longest = max(rollouts, key=lambda r: len(r.reward))
    if scene.planar:
        fig, ax = plt.subplots(figsize=(7.5, 6.5))
        axes = [ax]
        if scene.bound is not None:
            b = scene.bound
            ax.plot([-b, b, b, -b, -b], [-b, -b, b, b, -b], color="0.75", lw=1,
                    label=f"arena bound ±{b:g}")
        seen = set()
        for lb, o in scene.boxes:
            own = lb.startswith("box ")
            ax.add_patch(Polygon(o, closed=True, facecolor="0.7" if own else "0.45",
                                 edgecolor="0.2", alpha=0.9,
                                 label=None if lb in seen else lb))
            seen.add(lb)
            if own:  # (the world's own boxes, by number; the perturbation's: the legend)
                ax.annotate(lb, o.mean(0), fontsize=8, ha="center", va="center")
        if scene.goal_xy is not None:
            r = scene.goal_radius or 0.0
            g = circle(scene.goal_xy, r)
            ax.fill(g[:, 0], g[:, 1], color=np.array(_GOAL_COLOR) / 255, alpha=0.25,
                    label=f"goal ({scene.goal_xy[0]:g}, {scene.goal_xy[1]:g}), r = {r:g}")
            ax.plot(*scene.goal_xy, marker="*", ms=12, color=np.array(_GOAL_COLOR) / 255)
        if scene.start_xy is not None:
            ax.plot(*scene.start_xy, "ko", ms=7,
                    label=f"start ({scene.start_xy[0]:g}, {scene.start_xy[1]:g})")
        for ro in rollouts:
            xy = view_plane(ro)
            ax.plot(xy[:, 0], xy[:, 1], "-o", ms=3, lw=1.8, color=_mpl_color(ro.latent),
                    label=_label(ro), alpha=0.9)
            if ro.point_radius:  # the point itself where the episode ended
                ring = circle(xy[-1], ro.point_radius, 32)
                ax.plot(ring[:, 0], ring[:, 1], lw=1.2, color=_mpl_color(ro.latent))
        pts = np.concatenate([view_plane(r) for r in rollouts]
                             + [o for _, o in scene.boxes]
                             + ([circle(scene.goal_xy, scene.goal_radius or 0.0)]
                                if scene.goal_xy is not None else []))
        if scene.bound is not None:
            pts = np.clip(pts, -scene.bound - 0.3, scene.bound + 0.3)
        lo, hi = pts.min(0) - 0.4, pts.max(0) + 0.4
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title((f"{title}\n" if title else "")
                     + "paths of every latent (dots: steps; ring: the point at the end)"
                     + (f"\n{scene.perturbation}" if scene.perturbation else ""), fontsize=10)
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    else:
        fig, axes = plt.subplots(3, 1, figsize=(10, 9.5),
                                 gridspec_kw={"height_ratios": [1.2, 1, 1]})
        ax = axes[0]
        xs = np.concatenate([r.body_xyz[:, 0] for r in rollouts])
        lo, hi = float(xs.min()) - 0.5, float(xs.max()) + 0.5
        if scene.goal_x is not None:
            lo, hi = min(lo, scene.goal_x - 0.7), max(hi, scene.goal_x + 0.7)
        ax.axhline(0.0, color=(0.47, 0.39, 0.31), lw=1, label="floor z = 0")
        for lb, o in scene.boxes:
            ax.add_patch(Polygon(o, closed=True, facecolor="0.4", edgecolor="0.1", lw=1.5,
                                 label=lb))
            lo, hi = min(lo, float(o[:, 0].min()) - 0.5), max(hi, float(o[:, 0].max()) + 0.5)
        if scene.goal_x is not None:
            ax.axvline(scene.goal_x, color=np.array(_GOAL_COLOR) / 255, ls="--", lw=1.5,
                       label=f"goal x = {scene.goal_x:g}")
        for ro in rollouts:
            xz = view_plane(ro)
            ax.plot(xz[:, 0], xz[:, 1], lw=1.5, color=_mpl_color(ro.latent), label=_label(ro))
            ax.plot(*xz[0], "o", ms=4, color=_mpl_color(ro.latent))
        ax.set_xlim(lo, hi)
        top = max(1.0, max(float(r.body_xyz[:, 2].max()) for r in rollouts) + 0.2,
                  max((float(o[:, 1].max()) + 0.2 for _, o in scene.boxes), default=0.0))
        ax.set_ylim(-0.05, top)
        ax.set_xlabel("torso x (m)")
        ax.set_ylabel("torso z (m)")
        ax.set_title("torso path (x, z) of every latent" + (
            f" — {scene.perturbation}" if scene.perturbation else ""), fontsize=10)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
        unit = f"control step (dt = {dt:g} s)" if dt else "control step"
        ax = axes[1]
        for ro in rollouts:
            ax.plot(ro.body_xyz[:, 0], lw=1.3, color=_mpl_color(ro.latent),
                    label=f"latent {ro.latent}")
        if scene.goal_x is not None:
            ax.axhline(scene.goal_x, color=np.array(_GOAL_COLOR) / 255, ls="--", lw=1.5,
                       label=f"goal x = {scene.goal_x:g}")
        _shade_window(ax, scene, longest, label=True)
        ax.set_xlabel(unit)
        ax.set_ylabel("torso x (m)")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
        ax = axes[2]
        joint = rollouts[0].gait_joint
        if joint is not None:
            for ro in rollouts:
                ax.plot(ro.joint_angle(joint), lw=1.0, color=_mpl_color(ro.latent),
                        label=f"latent {ro.latent}")
        _shade_window(ax, scene, longest, label=True)
        ax.set_xlabel(unit)
        ax.set_ylabel(f"{joint or 'joint'} angle (rad)")
        ax.set_title(f"gait: the {joint} joint's angle" if joint else "gait", fontsize=10)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    if title and not scene.planar:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    with files.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png", bbox_inches="tight")
    plt.close(fig)
    return path
