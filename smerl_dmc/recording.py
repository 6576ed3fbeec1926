"""rerun recordings of every latent's rollout, for comparing behaviours offline.

``collect_rollout`` runs one deterministic episode of one latent and buffers, per control step, the
pose of every visible MuJoCo geom, the torso (or point) position, the task reward, the
discriminator's log q(z|s'), the x-velocity and whether the perturbation is active.
``write_recording`` sends all latents' buffers column-wise (one ``send_columns`` per entity and
episode, the fast path of rerun 0.41) with a default blueprint: one 3D view per latent (2D for
planar navigation) plus time series. Open the file with ``rerun FILE.rrd``.

Entity tree, per latent k::

    /latent_k/world/<geom>     static shape (Boxes3D, Capsules3D, ...) + Transform3D per step
    /latent_k/world/path       static LineStrips3D of the whole torso path
    /latent_k/world/body       Transform3D per step (translation: the torso / point position)
                               + a static Points3D at its origin
    /latent_k/reward           Scalars: task reward per step
    /latent_k/disc_logp        Scalars: log q(z=k | s_{t+1})
    /latent_k/x_velocity       Scalars
    /latent_k/perturbation     Scalars: 1 while the perturbation acts, else 0
    /latent_k/xy               (2D tasks) Points2D of the point at its radius, /latent_k/xy_path,
                               /latent_k/walls, /latent_k/axes

3D views follow the torso: each view's eye starts beside the torso's first position
(``EYE_OFFSET``) and tracks ``/latent_k/world/body``, so a robot fills its view wherever it runs.

2D views (planar navigation) show world axes, x to the right and y up. rerun's 2D views always
put +y down (view coordinates apply to 3D views only), so everything logged to a 2D view is in
screen coordinates ``(x, -y)`` (``to_screen``); ``/latent_k/axes`` draws the world's +x and +y.
The walls (``/latent_k/walls``) are the outlines of the perturbation prop's box geoms, from the
compiled model's true pose (geom_xpos, geom_xmat, geom_size): any rotation or layout draws where
it is. The point is drawn at the radius of its sphere geom.

Step 0 is the state after reset (reward 0); step t ≥ 1 is the state after the t-th action.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from smerl_dmc import files

# mjtGeom
_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH = 0, 2, 3, 4, 5, 6, 7
_LATENT_COLORS = np.array([
    [230, 80, 80], [60, 140, 230], [70, 180, 90], [240, 170, 40], [160, 90, 200],
    [40, 190, 190], [200, 120, 60], [120, 120, 120], [230, 100, 180], [150, 180, 60],
], dtype=np.uint8)


# Where a 3D view's eye starts, relative to the torso's first position: 3.5 m to the side (-y),
# 1 m above; it then tracks the torso.
EYE_OFFSET = np.array([0.0, -3.5, 1.0])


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


def _prop_box_geoms(env, physics) -> list[int]:
    """Box geoms of the perturbation's prop (every box geom of the model when the perturbation
    has no prop)."""
    model = physics.model
    prop = getattr(env.perturbation, "prop", None) if env.perturbation is not None else None
    if prop is not None:
        ids = np.atleast_1d(physics.bind(prop.mjcf_model.find_all("geom")).element_id)
    else:
        ids = np.arange(model.ngeom)
    return [int(g) for g in ids if model.geom_type[g] == _BOX]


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

    @property
    def num_steps(self) -> int:
        return len(self.reward) - 1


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
    xpos, xmat, body, rew, logp, xvel, active = [], [], [], [], [], [], []

    def snapshot(reward: float, lp: float):
        physics_now = env.physics
        m = env.measurements()
        xpos.append(np.array(physics_now.data.geom_xpos[geoms]))
        xmat.append(np.array(physics_now.data.geom_xmat[geoms]))
        body.append(np.asarray(m["body_xyz"], dtype=float))
        rew.append(reward)
        logp.append(lp)
        xvel.append(float(m["x_velocity"]))
        pert = env.perturbation
        active.append(float(pert.is_active(int(m["step"])) if pert is not None else 0.0))

    snapshot(0.0, np.nan)
    outlines, radius = [], None
    if planar_xy:
        data = physics.data
        outlines = [box_outline_xy(data.geom_xpos[g], data.geom_xmat[g], model.geom_size[g])
                    for g in _prop_box_geoms(env, physics)]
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
    )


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


def screen_bounds(rollouts: list[Rollout], margin: float = 0.5):
    """(x_range, y_range) of a 2D view, in screen coordinates, framing every path and wall."""
    xy = [to_screen(r.body_xyz[:, :2]) for r in rollouts]
    xy += [to_screen(o) for r in rollouts for o in r.wall_outlines if len(o)]
    pts = np.concatenate(xy)
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    return [float(lo[0]), float(hi[0])], [float(lo[1]), float(hi[1])]


def blueprint(latents: list[int], *, planar_xy: bool = False, torso_starts=None,
              bounds=None):
    """The default layout. ``torso_starts``: per latent, the torso's first position (3D views'
    eyes start beside it); ``bounds``: (x_range, y_range) of the 2D views (screen coordinates)."""
    import rerun.blueprint as rrb

    if planar_xy:
        extra = {}
        if bounds is not None:
            extra["visual_bounds"] = rrb.VisualBounds2D(x_range=bounds[0], y_range=bounds[1])
        views = [rrb.Spatial2DView(origin=f"/latent_{k}", name=f"z={k}",
                                   contents=["$origin/xy", "$origin/xy_path", "$origin/walls",
                                             "$origin/axes"], **extra)
                 for k in latents]
    else:
        starts = torso_starts if torso_starts is not None else [np.zeros(3)] * len(latents)
        views = [rrb.Spatial3DView(origin=f"/latent_{k}/world", name=f"z={k}",
                                   contents="$origin/**", eye_controls=eye_controls(k, start))
                 for k, start in zip(latents, starts, strict=True)]
    series = [
        rrb.TimeSeriesView(name=name, origin="/",
                           contents=[f"/latent_{k}/{name}" for k in latents])
        for name in ("reward", "disc_logp", "x_velocity", "perturbation")
    ]
    return rrb.Blueprint(
        rrb.Vertical(rrb.Grid(*views), rrb.Grid(*series), row_shares=[3, 2]),
        rrb.TimePanel(timeline="step", play_state="paused"),
        collapse_panels=True,
    )


def write_recording(path: str, rollouts: list[Rollout], *, dt: float,
                    recording_id: str = "smerl", properties: dict[str, Any] | None = None) -> str:
    """Writes all rollouts into one .rrd (atomically: a temp file renamed at the end)."""
    import rerun as rr

    if not rollouts:
        raise ValueError("no rollouts to record")
    planar = rollouts[0].planar_xy
    bp = blueprint([r.latent for r in rollouts], planar_xy=planar,
                   torso_starts=[r.body_xyz[0] for r in rollouts],
                   bounds=screen_bounds(rollouts) if planar else None)
    with files.atomic_path(path) as tmp:
        with rr.RecordingStream("smerl_dmc", recording_id=recording_id) as rec:
            rec.save(tmp, default_blueprint=bp)
            rec.set_log_time_enabled(False)
            if properties:
                rec.send_property("run", rr.AnyValues(**{k: str(v) for k, v in properties.items()}))
            for ro in rollouts:
                k = ro.latent
                color = latent_color(k)
                T = len(ro.reward)
                idx = [rr.TimeColumn("step", sequence=np.arange(T)),
                       rr.TimeColumn("sim_time", duration=np.arange(T) * dt)]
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
                                     ("x_velocity", ro.x_velocity),
                                     ("perturbation", ro.perturbation_active)):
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
                            colors=[[90, 90, 90]], radii=[0.015]), static=True)
                    rec.log(f"{base}/axes", rr.Arrows2D(
                        origins=[[0.0, 0.0], [0.0, 0.0]], vectors=to_screen(np.eye(2)),
                        labels=["+x", "+y"], colors=[[220, 60, 60], [60, 180, 60]]), static=True)
            rec.flush()
    return path

