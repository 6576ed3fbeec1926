"""rerun recordings: what is logged is where it is (walls, point radius, world axes in 2D) and
the 3D views' eyes track the torso. Checked by reading the written .rrd back."""

import math
import uuid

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
    _, rollouts, path = record(tmp_path, "cheetah_goal", robot="dm")  # (moves > 0.1 m here)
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


# -- recordings made for comparing behaviours: the overlay, the goal, the perturbation --------


def entities(path):
    return {c.entity_path for c in RrdReader(path).stream()}


def blueprint_tree(path):
    """{entity: {component: value}} of the embedded blueprint, and its root container."""
    reader = RrdReader(path)
    tree = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        rb = chunk.to_record_batch()
        for name in rb.schema.names:
            if ":" in name:
                values = [v for v in rb.column(name).to_pylist() if v is not None]
                if values:
                    tree.setdefault(chunk.entity_path, {})[name.split(":")[1]] = values[-1]
    root = uuid.UUID(bytes=bytes(tree["/viewport"]["root_container"][0]))
    return tree, f"/container/{root}"


def view_areas(path):
    """{view name: (space origin, share of the screen)} of the default layout (horizontal and
    vertical containers split by their shares, a grid equally)."""
    tree, root = blueprint_tree(path)
    out = {}

    def walk(entity, area):
        node = tree[entity]
        if "space_origin" in node:
            out[node["display_name"][0]] = (node["space_origin"][0], area)
            return
        children = node["contents"]
        kind = node["container_kind"][0]
        shares = node.get({2: "col_shares", 3: "row_shares"}.get(kind, ""), [1.0] * len(children))
        shares = np.asarray(shares[:len(children)], float)
        for child, share in zip(children, shares / shares.sum(), strict=True):
            walk("/" + child, area * share)

    walk(root, 1.0)
    return out


def labels(path, entity, archetype):
    return column(path, entity, f"{archetype}:labels", static=True)[0]


def test_first_screen_is_the_overlay_of_every_latent(tmp_path):
    for task, load in (("nav2d", dict(perturbation="barrier", level=0.1)),
                       ("cheetah_goal", dict(perturbation="force", level=1000.0))):
        _, rollouts, path = record(tmp_path, task, **load)
        areas = view_areas(path)
        overlay = [(name, a) for name, (origin, a) in areas.items() if origin == "/overlay"]
        assert len(overlay) == 1
        name, area = overlay[0]
        assert name.startswith("all latents:") and area >= 0.4, (name, area)
        assert area == max(a for _, a in areas.values())
        per_latent = [a for n, (_, a) in areas.items() if n.startswith("z=")]
        assert len(per_latent) == len(rollouts) and max(per_latent) < area / 4
        # the overlay's space holds every latent's path and the scene
        paths = [f"/overlay/latent_{r.latent}/{'path' if task == 'nav2d' else 'torso_path'}"
                 for r in rollouts]
        assert set(paths) | {"/overlay/goal", "/overlay/boxes" if task == "nav2d"
                             else "/overlay/floor"} <= entities(path)


def test_nav2d_overlay_draws_every_latent_the_goal_and_the_barrier(tmp_path):
    env, rollouts, path = record(tmp_path, "nav2d", perturbation="barrier", level=0.1)
    for ro in rollouts:
        k = ro.latent
        strip = column(path, f"/overlay/latent_{k}/path", "LineStrips2D:strips", static=True)[0]
        assert np.allclose(strip[0], recording.to_screen(ro.body_xyz[:, :2]), atol=1e-5)
        assert labels(path, f"/overlay/latent_{k}/path", "LineStrips2D") == [
            f"latent {k} (return {ro.task_return:.2f})"]
        colors = column(path, f"/overlay/latent_{k}/path", "LineStrips2D:colors", static=True)
        assert colors[0][0] == int.from_bytes(bytes([*recording.latent_color(k), 255]), "big")
    assert len({tuple(map(tuple, r.body_xyz[:, :2])) for r in rollouts}) == 2  # they differ
    # the goal: its circle at the goal radius, labelled
    ring = np.array(column(path, "/overlay/goal", "LineStrips2D:strips", static=True)[0][0])
    world = recording.to_screen(ring)
    assert np.allclose(np.linalg.norm(world - env.task.goal, axis=1), env.task.goal_radius)
    assert labels(path, "/overlay/goal", "LineStrips2D") == ["goal (r = 0.5)"]
    # the barrier: the compiled box, labelled with what it is
    model = env.physics.model
    g = model.name2id("barrier/wall0", "geom")
    strips = column(path, "/overlay/boxes", "LineStrips2D:strips", static=True)[0]
    assert len(strips) == 1
    assert same_points(recording.to_screen(np.array(strips[0][:-1])),
                       expected_box_corners_xy(model, g))
    assert labels(path, "/overlay/boxes", "LineStrips2D") == ["barrier D = 0.1 m (side +)"]
    # geometry is drawn, not plotted: no constant 0/1 "perturbation" series
    names = entities(path)
    assert not any(e.startswith("/latent_") and e.endswith("/perturbation") for e in names)
    assert "/timeseries/perturbation_window" not in names


def test_nav2d_own_boxes_and_start_are_drawn(tmp_path):
    box = {"center": (2.0, 1.0), "half_size": (0.3, 0.6), "angle": 0.4}
    env, rollouts, path = record(tmp_path, "nav2d", perturbation="wall", level=1.0,
                                 layout="u", start=(-1.0, 1.0), boxes=[box])
    assert labels(path, "/overlay/boxes", "LineStrips2D") == ["wall u, L = 1 m"] * 3 + ["box 0"]
    model = env.physics.model
    own = recording.to_screen(np.array(column(path, "/overlay/boxes", "LineStrips2D:strips",
                                              static=True)[0][3][:-1]))
    assert same_points(own, expected_box_corners_xy(model, model.name2id("boxes/box0", "geom")))
    assert len(rollouts[0].wall_outlines) == 4  # the per-latent views draw it too
    start = column(path, "/overlay/start", "Points2D:positions", static=True)[0]
    assert np.allclose(recording.to_screen(np.array(start)), [[-1.0, 1.0]])
    assert np.allclose(rollouts[0].body_xyz[0, :2], (-1.0, 1.0))


@pytest.mark.parametrize("perturbation, level, options, label, window", [
    ("force", 1000.0, {}, "force level 1000 (-1000 on joint bshin, pulse)", (10, 15)),
    ("force", 500.0, {"mode": "constant"}, "force level 500 (-500 on joint bshin, constant)",
     (1, None)),
    ("motor", 20.0, {}, "motor failure level 20 (", (10, 30)),
])
def test_locomotion_overlay_goal_line_gait_and_window(tmp_path, perturbation, level, options,
                                                      label, window):
    env, rollouts, path = record(tmp_path, "cheetah_goal", perturbation=perturbation,
                                 level=level, **options)
    scene = rollouts[0].scene
    assert scene.perturbation.startswith(label) and scene.window == window
    for ro in rollouts:
        k = ro.latent
        strip = column(path, f"/overlay/latent_{k}/torso_path", "LineStrips2D:strips",
                       static=True)[0][0]
        assert np.allclose(recording.to_screen(np.array(strip)), ro.body_xyz[:, [0, 2]],
                           atol=1e-5)
        xs = column(path, f"/timeseries/torso_x/latent_{k}", "Scalars:scalars", static=False)
        assert np.allclose([x[0] for x in xs], ro.body_xyz[:, 0])
        # the gait plot: the back thigh's hinge angle, read off the physics every step
        assert ro.gait_joint == "bthigh"
        gait = column(path, f"/timeseries/gait/latent_{k}", "Scalars:scalars", static=False)
        assert np.allclose([a[0] for a in gait], ro.joint_angle("bthigh"))
        assert np.ptp(ro.joint_angle("bthigh")) > 0.05
    # the goal line x = 3, in the path view and as a series beside torso x
    line = recording.to_screen(np.array(
        column(path, "/overlay/goal", "LineStrips2D:strips", static=True)[0][0]))
    assert np.allclose(line[:, 0], 3.0) and line[0, 1] == 0.0 and line[1, 1] >= 1.0
    assert labels(path, "/overlay/goal", "LineStrips2D") == ["goal x = 3"]
    goal = column(path, "/timeseries/torso_x/goal", "Scalars:scalars", static=False)
    assert len(goal) == max(len(r.reward) for r in rollouts) and {g[0] for g in goal} == {3.0}
    # the window: 1 exactly on the steps the hook acts, its label naming level and steps
    longest = max(rollouts, key=lambda r: len(r.reward))
    active = [v[0] for v in column(path, "/timeseries/perturbation_window", "Scalars:scalars",
                                   static=False)]
    steps = np.arange(len(active))
    last = len(active) - 1 if window[1] is None else window[1]
    assert active == [float(window[0] <= t <= last) for t in steps]
    assert active == list(longest.perturbation_active)
    name = column(path, "/timeseries/perturbation_window", "SeriesLines:names", static=True)[0]
    end = "end" if window[1] is None else window[1]
    assert name == [f"{scene.perturbation}, steps {window[0]}–{end} (1 = on)"]
    events = column(path, "/timeseries/events", "TextLog:text", static=False)
    assert events[0][0].endswith(": on") and "last step on" in events[1][0]
    assert not any(e.startswith("/latent_") and e.endswith("/perturbation")
                   for e in entities(path))


def test_obstacle_drawn_at_its_height_above_the_floor(tmp_path):
    env, rollouts, path = record(tmp_path, "cheetah_goal", perturbation="obstacle", level=0.2)
    strips = column(path, "/overlay/boxes", "LineStrips2D:strips", static=True)[0]
    assert labels(path, "/overlay/boxes", "LineStrips2D") == ["obstacle h = 0.2 m"]
    xz = recording.to_screen(np.array(strips[0]))
    x = tasks.spec("cheetah_goal").obstacle.x
    assert np.allclose(sorted({round(v, 6) for v in xz[:, 0]}), [x - 0.01, x + 0.01])
    assert np.allclose(sorted({round(v, 6) for v in xz[:, 1]}), [0.0, 0.2])  # floor to top
    assert "/timeseries/perturbation_window" not in entities(path)
    # level 0: the box is below the floor, nothing is drawn
    _, rollouts, path = record(tmp_path, "cheetah_goal", perturbation="obstacle", level=0.0)
    assert rollouts[0].scene.boxes == [] and "/overlay/boxes" not in entities(path)


def test_clip_above_keeps_the_part_over_the_floor():
    square = np.array([[0.0, -1.0], [1.0, -1.0], [1.0, 1.0], [0.0, 1.0]])
    assert same_points(recording.clip_above(square, 0.0), [[0, 0], [1, 0], [1, 1], [0, 1]])
    assert recording.clip_above(square, 2.0).shape == (0, 2)


@pytest.mark.parametrize("task, load", [
    ("nav2d", dict(perturbation="barrier", level=0.1, boxes=[(2.5, 0.5, 0.3, 0.3, 0.0)])),
    ("cheetah_goal", dict(perturbation="force", level=1000.0)),
])
def test_overlay_figure_is_a_png_of_every_latent(tmp_path, task, load):
    import matplotlib.image

    env, rollouts, _ = record(tmp_path, task, **load)
    png = recording.write_overlay_figure(str(tmp_path / f"{task}.png"), rollouts,
                                         dt=env.control_timestep, title=task)
    with open(png, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    image = matplotlib.image.imread(png)
    assert image.shape[0] > 300 and image.shape[1] > 300 and image.std() > 0.05
    # each latent's colour is in the picture
    rgb = (image[..., :3] * 255).round().reshape(-1, 3)
    for ro in rollouts:
        assert np.any(np.all(np.abs(rgb - recording.latent_color(ro.latent)) < 3, axis=1))


def test_launchers_record_writes_the_overlay_png_beside_the_rrd(tmp_path, monkeypatch):
    import types

    from launchers import record as record_launcher
    from launchers import runs

    config = types.SimpleNamespace(task="nav2d", method="smerl", seed=0)
    monkeypatch.setattr(runs, "load_run_config", lambda wd: config)
    monkeypatch.setattr(runs.Run, "policy", lambda run: ScriptedPolicy(2))
    monkeypatch.setattr(runs, "make_env", lambda cfg, **kw: tasks.load("nav2d", **kw))
    out = record_launcher.record(str(tmp_path), "barrier", 0.1)
    assert out == str(tmp_path / "recordings" / "barrier_0.1.rrd")
    for suffix in (".rrd", ".paths.npz", ".overlay.png"):
        assert (tmp_path / "recordings" / f"barrier_0.1{suffix}").exists(), suffix
