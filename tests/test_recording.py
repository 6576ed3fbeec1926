"""rerun recordings: what is logged is where it is (walls, point radius, world axes in 2D) and
the 3D views' eyes track the torso. Checked by reading the written .rrd back."""

import math

import numpy as np
import pytest
from rerun.chunk import RrdReader

import tasks
from smerl_dmc import recording


class ScriptedPolicy:
    """Latent 0 heads for the goal corner (+x, +y), latent 1 along +x: no learning needed."""

    num_latents = 2

    def __init__(self, action_size: int):
        self.action_size = action_size

    def flatten(self, observation):
        return np.concatenate([np.ravel(v) for v in observation.values()])

    def act(self, obs, z, deterministic=True):
        a = np.full((1, self.action_size), 0.8)
        if int(z[0]) == 1:
            a[0, 1:] = 0.0
        return a


def record(tmp_path, task, **load):
    env = tasks.load(task, seed=0, **load)
    policy = ScriptedPolicy(env.action_spec().shape[0])
    rollouts = [recording.collect_rollout(env, policy, z, planar_xy=task == "nav2d")
                for z in (0, 1)]
    path = str(tmp_path / f"{task}.rrd")
    recording.write_recording(path, rollouts, dt=env.control_timestep)
    return env, rollouts, path


def column(path, entity, name, *, static):
    """Rows of one component of ``entity`` (ordered by step for temporal data)."""
    rows, steps = [], []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path != entity or chunk.is_static != static:
            continue
        rb = chunk.to_record_batch()
        if name not in rb.schema.names:
            continue
        rows.extend(rb.column(name).to_pylist())
        if not static:
            steps.extend(rb.column("step").to_pylist())
    if not static:
        rows = [rows[i] for i in np.argsort(steps)]
    return rows


def blueprint_rows(path, name):
    reader = RrdReader(path)
    rows = []
    for chunk in reader.stream(store=reader.blueprints()[0]):
        rb = chunk.to_record_batch()
        if name in rb.schema.names:
            rows.extend(v for v in rb.column(name).to_pylist() if v is not None)
    return rows


def expected_box_corners_xy(model, g):
    """The corners of a box geom turned about z, from the compiled model's pose (pos, quat)."""
    w, _, _, qz = model.geom_quat[g]
    yaw = 2 * math.atan2(qz, w)
    u = np.array([math.cos(yaw), math.sin(yaw)])
    v = np.array([-u[1], u[0]])
    sx, sy = model.geom_size[g, :2]
    c = model.geom_pos[g, :2]
    return np.array([c + a * sx * u + b * sy * v for a in (-1, 1) for b in (-1, 1)])


def same_points(a, b, tol=1e-5):
    a, b = np.asarray(a, float), np.asarray(b, float)
    key = lambda p: np.lexsort((np.round(p[:, 1], 4), np.round(p[:, 0], 4)))  # noqa: E731
    return a.shape == b.shape and np.allclose(a[key(a)], b[key(b)], atol=tol)


@pytest.mark.parametrize("layout", ["center", "u"])
def test_wall_outlines_are_the_rotated_boxes(tmp_path, layout):
    env, rollouts, path = record(tmp_path, "nav2d", perturbation="wall", level=1.0,
                                 layout=layout)
    model = env.physics.model
    walls = [g for g in range(model.ngeom)
             if model.geom_type[g] == 6 and model.id2name(g, "geom").startswith("walls/")]
    assert len(walls) == (3 if layout == "u" else 1)
    outlines = rollouts[0].wall_outlines
    assert len(outlines) == len(walls)
    for outline, g in zip(outlines, walls, strict=True):
        assert same_points(outline, expected_box_corners_xy(model, g))
    # The centre wall is at 45 degrees: no edge of its outline is parallel to an axis.
    edges = np.diff(np.vstack([outlines[0], outlines[0][:1]]), axis=0)
    assert np.all(np.abs(edges) > 1e-3)
    # What the 2D view draws: each outline closed, in screen coordinates (x, -y).
    strips = column(path, "/latent_0/walls", "LineStrips2D:strips", static=True)[0]
    assert len(strips) == len(outlines)
    for strip, outline in zip(strips, outlines, strict=True):
        strip = np.array(strip)
        assert np.allclose(strip[0], strip[-1])
        assert np.allclose(strip[:-1], recording.to_screen(outline), atol=1e-5)


def test_2d_view_has_world_y_up_and_the_point_at_its_radius(tmp_path):
    env, rollouts, path = record(tmp_path, "nav2d", perturbation="wall", level=0.5)
    ro = rollouts[0]
    # rerun's 2D view draws +y downwards; logged y is -(world y), so world y points up.
    pos = np.array([p[0] for p in column(path, "/latent_0/xy", "Points2D:positions",
                                         static=False)])
    assert np.allclose(pos[:, 0], ro.body_xyz[:, 0], atol=1e-5)
    assert np.allclose(pos[:, 1], -ro.body_xyz[:, 1], atol=1e-5)
    assert ro.body_xyz[-1, 1] > ro.body_xyz[0, 1] + 1.0  # latent 0 went up in world y ...
    assert pos[-1, 1] < pos[0, 1] - 1.0                  # ... which is up on the screen
    vectors = column(path, "/latent_0/axes", "Arrows2D:vectors", static=True)[0]
    labels = column(path, "/latent_0/axes", "Arrows2D:labels", static=True)[0]
    assert dict(zip(labels, map(tuple, vectors), strict=True)) == {"+x": (1.0, 0.0),
                                                                   "+y": (0.0, -1.0)}
    # The point is drawn at the radius of its sphere geom in the compiled model.
    model = env.physics.model
    radius = float(model.geom_size[model.name2id("point/point", "geom"), 0])
    assert radius == pytest.approx(0.25) and ro.point_radius == pytest.approx(radius)
    radii = column(path, "/latent_0/xy", "Points2D:radii", static=False)
    assert len(radii) == len(ro.reward)
    assert np.allclose([r[0] for r in radii], radius)
    # The 2D views frame every path and wall.
    (x0, x1), (y0, y1) = blueprint_rows(path, "VisualBounds2D:range")[0][0].values()
    for r in rollouts:
        xy = recording.to_screen(r.body_xyz[:, :2])
        assert np.all((xy[:, 0] > x0) & (xy[:, 0] < x1) & (xy[:, 1] > y0) & (xy[:, 1] < y1))


def test_3d_views_track_the_torso(tmp_path):
    _, rollouts, path = record(tmp_path, "cheetah_goal")
    eyes = {row[0]: i for i, row in enumerate(
        blueprint_rows(path, "EyeControls3D:tracking_entity"))}
    targets = blueprint_rows(path, "EyeControls3D:look_target")
    positions = blueprint_rows(path, "EyeControls3D:position")
    assert set(eyes) == {f"/latent_{r.latent}/world/body" for r in rollouts}
    for ro in rollouts:
        i = eyes[f"/latent_{ro.latent}/world/body"]
        start = ro.body_xyz[0]
        assert np.allclose(targets[i][0], start, atol=1e-5)
        assert np.allclose(positions[i][0], start + recording.EYE_OFFSET, atol=1e-5)
        # The tracked entity is the torso: its frame moves with the torso at every step.
        moves = column(path, f"/latent_{ro.latent}/world/body", "Transform3D:translation",
                       static=False)
        assert np.allclose(np.array([m[0] for m in moves]), ro.body_xyz, atol=1e-5)
        assert np.ptp(ro.body_xyz[:, 0]) > 0.1  # it did move


def test_box_outline_of_a_tilted_box():
    # Turned 90 degrees about x: the box's z half-size becomes its footprint's y half-extent.
    xmat = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float).ravel()
    outline = recording.box_outline_xy(np.array([1.0, 2.0, 0.3]), xmat, np.array([0.5, 0.1, 0.2]))
    assert same_points(outline, [[0.5, 1.8], [1.5, 1.8], [1.5, 2.2], [0.5, 2.2]])
