"""nav2d test worlds of one's own: ``tasks.load("nav2d", boxes=[...], start=(x, y))``.

Boxes block the point with the barrier's physics (the same prop), bad boxes and starts are
ValueErrors naming the problem, the barrier and the walls stay on the default start-goal line
whatever the start, and the default world is unchanged bit for bit (a world with a box steps at
the contact timestep, tests/test_nav2d_contact.py)."""

import hashlib
import math

import numpy as np
import pytest
from timesteps import hash_step

import tasks
from tasks import navigation, perturbations

START, GOAL = navigation.START, navigation.GOAL
RADIUS = navigation.POINT_RADIUS
GEOMETRY = tasks.spec("nav2d").barrier
DIAGONAL = math.pi / 4
#: across the straight start-goal path at its midpoint: 0.2 m thick along the path, 3 m wide
ACROSS = {"center": (1.75, 1.75), "half_size": (0.1, 1.5), "angle": DIAGONAL}


def greedy(env, steps=None, start=None):
    """A straight-line rollout to the goal: positions, returns, the last timestep."""
    ts = env.reset()
    positions, total = [ts.observation["point/position"].copy()], 0.0
    while not ts.last() and (steps is None or len(positions) <= steps):
        ts = env.step(np.clip(np.asarray(GOAL) - ts.observation["point/position"], -1, 1))
        positions.append(ts.observation["point/position"].copy())
        total += ts.reward
    return np.array(positions), total, ts


def test_a_box_on_the_path_blocks_a_straight_rollout():
    free, free_return, ts = greedy(tasks.load("nav2d", seed=0))
    assert ts.discount == 0.0 and len(free) == 5  # four diagonal steps into the goal
    env = tasks.load("nav2d", seed=0, boxes=[ACROSS])
    path, total, ts = greedy(env)
    assert ts.last() and ts.discount == 1.0 and len(path) == 101  # the time limit, never the goal
    assert total < free_return - 100
    box = env.task.boxes[0]
    # The full-speed impact lets the sphere's skin in by under 1 cm (docs/tasks.md "solid
    # contact"), then it settles at the face: its centre 0.35 (radius + half-thickness) before
    # the box's centre.
    assert min(float(box.distance(p)) for p in path) > RADIUS - 0.01
    along = (path - np.asarray(box.center)) @ np.array([1.0, 1.0]) / math.sqrt(2)
    assert np.all(along < -0.1 - 0.1)  # never in it, never past it
    assert along[-1] == pytest.approx(-(0.1 + RADIUS), abs=0.005)
    # A box beside the path leaves the rollout the default world's, to round-off: the world
    # with a box steps at the contact timestep (200 substeps, not 5), and the dead-beat servo
    # moves the point by its action at either.
    aside = {"center": (3.0, 0.5), "half_size": (0.3, 0.2), "angle": 0.3}
    beside, beside_return, _ = greedy(tasks.load("nav2d", seed=0, boxes=[aside]))
    assert beside.shape == free.shape
    np.testing.assert_allclose(beside, free, rtol=0, atol=1e-12)
    assert beside_return == pytest.approx(free_return, abs=1e-12)


def test_boxes_have_the_barriers_physics():
    """A box given as the barrier's box is the barrier: the same geom (size, pose, contact) and
    bit-identical timesteps, on both backends."""
    level, side = 0.1, "+"
    box = perturbations.barrier_box(level, side, START, GOAL, GEOMETRY)
    spec = {"center": box.center, "half_size": box.half_size, "angle": box.yaw}
    rng = np.random.RandomState(1)
    actions = [rng.uniform(-1, 1, 2) if i % 3 == 0 else np.array([1.0, 1.0]) for i in range(60)]
    for backend in tasks.BACKENDS:
        mine = tasks.load("nav2d", boxes=[spec], seed=0, backend=backend)
        barrier = tasks.load("nav2d", perturbation="barrier", level=level, side=side, seed=0,
                             backend=backend)
        ma, mb = mine.physics.model, barrier.physics.model
        ga, gb = ma.name2id("boxes/box0", "geom"), mb.name2id("barrier/wall0", "geom")
        for field in ("geom_size", "geom_pos", "geom_quat", "geom_contype", "geom_conaffinity",
                      "geom_condim", "geom_solimp", "geom_solref", "geom_friction",
                      "geom_margin", "geom_gap", "geom_priority", "geom_solmix"):
            np.testing.assert_array_equal(getattr(ma, field)[ga], getattr(mb, field)[gb],
                                          err_msg=field)
        ta, tb = mine.reset(), barrier.reset()
        for a in actions:
            ta, tb = mine.step(a), barrier.step(a)
            np.testing.assert_array_equal(ta.observation["point/position"],
                                          tb.observation["point/position"])
            assert (ta.reward, ta.discount, ta.step_type) == (tb.reward, tb.discount,
                                                              tb.step_type)
            if ta.last():
                break


@pytest.mark.parametrize("angle", [0.0, 0.4, DIAGONAL, 2.0])
def test_a_thinnest_box_is_solid_at_full_speed(angle):
    """The thinnest box accepted (half size 0.1 = the barrier's half-thickness), turned, hit
    head-on at full speed from every approach phase within one control step: its centre
    never gets in and never passes it."""
    hx = navigation.MIN_BOX_HALF_SIZE
    env = tasks.load("nav2d", boxes=[{"center": (1.0, 1.0), "half_size": (hx, 1.0),
                                      "angle": angle}], seed=0)
    box = env.task.boxes[0]
    ex, _ = box.axes()
    action = -ex / np.max(np.abs(ex))  # full speed, straight at the face
    step = float(np.linalg.norm(action))
    for phase in np.linspace(0.0, 1.0, 7, endpoint=False):
        p0 = np.asarray(box.center) + (hx + RADIUS + 1e-3 + phase * step) * ex
        env.reset()
        env.task.robot.set_position(env.physics, p0)
        for _ in range(5):
            p = env.step(action).observation["point/position"]
            local = float((p - np.asarray(box.center)) @ ex)
            assert local > hx, (phase, p)  # on the side it came from, outside the box


@pytest.mark.parametrize("options, match", [
    (dict(start=(4.5, 0.0)), r"start \(4.5, 0\) is outside the arena \[-4, 4\]\^2"),
    (dict(start=(0.0, float("nan"))), r"start \(x, y\) must be 2 finite numbers"),
    (dict(start=(1.0,)), r"start \(x, y\) must be 2 finite numbers"),
    (dict(start="origin"), r"start \(x, y\) must be 2 finite numbers"),
    (dict(boxes=[{"center": (1, 2), "half_size": (0.0, 1.0)}]),
     r"box 0: half sizes must be positive; got \(0, 1\)"),
    (dict(boxes=[ACROSS, (2.0, 0.5, 0.5, -0.2, 0.0)]),
     r"box 1: half sizes must be positive; got \(0.5, -0.2\)"),
    (dict(boxes=[{"center": (1, 2), "half_size": (0.05, 1.0)}]),
     r"box 0: half sizes must be at least 0.1 .*tunnel"),
    (dict(boxes=[{"center": (1, float("inf")), "half_size": (1, 1)}]),
     r"box 0: center \(x, y\) must be 2 finite numbers"),
    (dict(boxes=[{"center": (1, 2), "half_size": (1, 1), "angle": float("nan")}]),
     r"box 0: angle \(radians\) must be 1 finite numbers"),
    (dict(boxes=[{"centre": (1, 2), "half_size": (1, 1)}]), r"box 0: .*unknown key\(s\) centre"),
    (dict(boxes=[{"half_size": (1, 1)}]), r"box 0: .*missing center"),
    (dict(boxes=[(1.0, 2.0, 1.0)]), r"box 0: \(x, y, hx, hy, angle\) must be 5 finite"),
    (dict(boxes=ACROSS), "boxes must be a list of boxes"),
    (dict(boxes=[{"center": (0.2, -0.3), "half_size": (0.5, 0.5)}]),
     r"box 0 \(center \(0.2, -0.3\).*\) contains the start \(0, 0\)"),
    (dict(boxes=[{"center": (0.0, 0.3), "half_size": (1.0, 0.1)}]),
     r"box 0 .* touches the point at the start \(0, 0\) \(distance 0.2 < the point's radius"),
    (dict(boxes=[{"center": (3.4, 3.6), "half_size": (0.2, 0.2), "angle": 1.0}]),
     r"box 0 .* contains the goal \(3.5, 3.5\)"),
    (dict(start=(2.0, -2.0), boxes=[{"center": (2.0, -2.1), "half_size": (0.3, 0.3)}]),
     r"contains the start \(2, -2\)"),
    (dict(start=(1.75, 1.75), perturbation="barrier", level=0.0),
     r"the barrier at level 0 \(side \+\) contains the start \(1.75, 1.75\)"),
    (dict(start=(1.5, 2.0), perturbation="wall", level=1.0),
     r"the center wall at level 1 \(box 0\) contains the start"),
    (dict(start=(0.0, 0.0), colour="red"), "valid options: backend, boxes, start"),
    (dict(name="cheetah_goal", start=(0.0, 0.0)), "valid options: backend, robot"),
])
def test_invalid_boxes_and_starts_raise_naming_the_problem(options, match):
    name = options.pop("name", "nav2d")
    with pytest.raises(ValueError, match=match):
        tasks.load(name, **options)


def _box_geoms(env, prefix):
    model = env.physics.model
    ids = [g for g in range(model.ngeom) if model.id2name(g, "geom").startswith(prefix)]
    return model.geom_pos[ids].copy(), model.geom_quat[ids].copy(), model.geom_size[ids].copy()


@pytest.mark.parametrize("start", [(-2.0, 1.0), (3.0, -1.0), (1.0, 0.0)])
def test_the_barrier_and_walls_do_not_move_with_the_start(start):
    """Defined on the default start-goal line, fixed in the world: a displaced start moves the
    point only (documented in docs/tasks.md)."""
    for perturbation, level, opts, prefix in (("barrier", 0.1, {"side": "+"}, "barrier/"),
                                              ("barrier", -0.2, {"side": "-"}, "barrier/"),
                                              ("wall", 1.0, {"layout": "u"}, "walls/"),
                                              ("wall", 1.5, {"layout": "offset"}, "walls/")):
        default = tasks.load("nav2d", perturbation=perturbation, level=level, seed=0, **opts)
        moved = tasks.load("nav2d", perturbation=perturbation, level=level, seed=0,
                           start=start, **opts)
        for a, b in zip(_box_geoms(default, prefix), _box_geoms(moved, prefix), strict=True):
            assert len(a) and np.array_equal(a, b)
        assert moved.perturbation.describe() == default.perturbation.describe()
        ts = moved.reset()
        np.testing.assert_array_equal(ts.observation["point/position"], start)
        np.testing.assert_array_equal(moved.task.start, start)
    # set_level keeps it on the default line too, and refuses a level that would put the
    # barrier on the displaced start (checked before anything moves)
    env = tasks.load("nav2d", perturbation="barrier", level=0.3, seed=0, start=start)
    env.set_level(-0.1)
    fresh = tasks.load("nav2d", perturbation="barrier", level=-0.1, seed=0)
    np.testing.assert_array_equal(_box_geoms(env, "barrier/")[0], _box_geoms(fresh, "barrier/")[0])
    near = tasks.load("nav2d", perturbation="barrier", level=-0.25, seed=0, start=(1.9, 1.4))
    before = _box_geoms(near, "barrier/")[0]
    with pytest.raises(ValueError, match=r"barrier at level 0.3 .* the start \(1.9, 1.4\)"):
        near.set_level(0.3)
    np.testing.assert_array_equal(_box_geoms(near, "barrier/")[0], before)
    assert near.perturbation.level == -0.25


def test_boxes_and_start_together():
    """A box of one's own beside a displaced start, with the barrier: every piece where it was
    put, the point starting where it was told."""
    boxes = [{"center": (-1.0, 2.0), "half_size": (0.5, 0.2), "angle": 0.5},
             (2.5, 0.5, 0.3, 0.3, 0.0)]
    env = tasks.load("nav2d", perturbation="barrier", level=0.0, seed=0, start=(-2.0, 2.0),
                     boxes=boxes)
    np.testing.assert_array_equal(env.reset().observation["point/position"], (-2.0, 2.0))
    pos, quat, size = _box_geoms(env, "boxes/")
    np.testing.assert_allclose(pos[:, :2], [(-1.0, 2.0), (2.5, 0.5)])
    np.testing.assert_allclose(size, [(0.5, 0.2, GEOMETRY.half_height),
                                      (0.3, 0.3, GEOMETRY.half_height)])
    np.testing.assert_allclose(quat[0], [math.cos(0.25), 0, 0, math.sin(0.25)])
    assert [b.yaw for b in env.task.boxes] == [0.5, 0.0]
    default = tasks.load("nav2d", perturbation="barrier", level=0.0, seed=0)
    np.testing.assert_array_equal(_box_geoms(env, "barrier/")[0],
                                  _box_geoms(default, "barrier/")[0])


# For each condition, the sha256 of every timestep (step type, observation, reward, discount,
# qpos, qvel) of 150 steps of a fixed action sequence, and of the compiled model's MJCF. The
# default world's (None) were recorded with the code before the world options existed and are
# unchanged by solid contact (its physics is the training task's, bit for bit); the barrier's
# and the walls' were re-recorded when a world with a box moved to the contact timestep
# (tasks/navigation.py CONTACT_SUBSTEPS; before: b04beb.., a19950.., 2a1fea.., a8a1c2..,
# ca3710..; MJCF 43febb.., cb686e..).
GOLDEN_STEPS = {
    (None, 0.0, ()): "8c681ddbfbb0c2bc1291d2364792b7d7efdfe91e5aa07489cd274cfad07c9449",
    ("barrier", 0.0, (("side", "+"),)):
        "4abb4e59848f84f4eb3c7fe36323cdb63c98999a275c0e7f152689dcf57e8d6a",
    ("barrier", -0.2, (("side", "-"),)):
        "c0f05d6688292820cc94766aee6d3d74db3aec5532e5284b0117552dcf6f0e7e",
    ("wall", 1.0, (("layout", "center"),)):
        "9bd51d2ddc930a8f7e0969dda03b5abf75691d494b215a5058626f7fedba2981",
    ("wall", 2.0, (("layout", "u"),)):
        "0b0ceee47c1e4ebcccbdb397d81b04c31f3e98ff1c9d5a241853647fb195ae6a",
    ("wall", 0.5, (("layout", "offset"),)):
        "252c1c37c4809ec0cc009af16ff1cd8f588934bc5a617c1b56b5ff68e7bbe747",
}
GOLDEN_MJCF = {
    (None, 0.0, ()): "2408a6099c2e56d2d7aeaeb942a0d3826f9b759234b560e0cc8b93ce5473b3a8",
    ("barrier", 0.0, ()): "ecb47cbbd907f7247f7fecb09798800d127cd2d0e271f5c9991cab5ba85a37cd",
    ("wall", 2.0, (("layout", "u"),)):
        "ccaf6cca4e587b50b67dc696375f4157782277b52d084337160b40bb5ba2fef9",
}


def _step_digest(env, n=150):
    rng = np.random.RandomState(0)
    h = hashlib.sha256()
    ts = env.reset()
    for i in range(n):
        if i % 3 == 0:
            a = rng.uniform(-1, 1, 2)
        else:
            a = np.clip(np.array([3.5, 3.5]) - ts.observation["point/position"], -1, 1)
        ts = env.step(a)
        hash_step(h, env, ts)
    return h.hexdigest()


def _mjcf_digest(env):
    xml = env.task.root_entity.mjcf_model.to_xml_string()
    return hashlib.sha256(xml.encode()).hexdigest()


@pytest.mark.parametrize("condition", list(GOLDEN_STEPS), ids=str)
def test_the_default_world_is_unchanged_bit_for_bit(condition):
    perturbation, level, opts = condition
    envs = [tasks.load("nav2d", perturbation=perturbation, level=level, seed=0, backend=b,
                       **dict(opts)) for b in tasks.BACKENDS]
    # the world options at their defaults are the default world
    envs.append(tasks.load("nav2d", perturbation=perturbation, level=level, seed=0,
                           start=START, boxes=[], **dict(opts)))
    envs.append(tasks.load("nav2d", perturbation=perturbation, level=level, seed=0,
                           start=None, boxes=None, **dict(opts)))
    for env in envs:
        assert _step_digest(env) == GOLDEN_STEPS[condition]
        assert env.task.boxes_prop is None
    mjcf_key = (perturbation, level, () if perturbation == "barrier" else opts)
    if mjcf_key in GOLDEN_MJCF:
        for env in envs:
            assert _mjcf_digest(env) == GOLDEN_MJCF[mjcf_key]
    # the options a run records with its evaluations do not grow
    assert tasks.options("nav2d") == {"backend": "fast"}
    assert tasks.registry.world_options("nav2d") == {"start": None, "boxes": None}
    assert tasks.registry.world_options("cheetah_goal") == {}
