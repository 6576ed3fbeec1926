"""nav2d's solid contact: a world with a box steps at the contact timestep
(tasks/navigation.py ``CONTACT_SUBSTEPS``), so the point overlaps a box by under 1 cm at full
speed, head-on or grazing, and cannot squeeze through a slit narrower than its diameter at any
speed or phase; the default world (the training task, no box) keeps its physics bit for bit.

(Before: 5 substeps of 0.02 s. Contact starts only once the sphere overlaps a box, so one
substep's travel, 0.2 m head-on at full speed, 0.28 m diagonally, went in before the contact
acted: the sphere ended a full-speed control step 0.2 m (axis-aligned face) to 0.25 m (diagonal
face: its centre on the face) inside a box, and the 0.45 m slit below was passed in 56 of 160
approaches, 92 of 160 diagonally.)
"""

import hashlib
import math

import numpy as np
import pytest
from timesteps import hash_step

import tasks
from tasks import navigation

RADIUS = navigation.POINT_RADIUS
HALF = navigation.MIN_BOX_HALF_SIZE  # the thinnest box, as thick as the barrier and the walls
#: the overlap bound asserted here; one substep's travel at full speed is the physical bound
BOUND = 0.01
MAX_SUBSTEP_TRAVEL = math.sqrt(2) / navigation.CONTACT_SUBSTEPS  # 7.1 mm


def _phases(n: int) -> np.ndarray:
    """``n`` approach phases in [0, 1) of one control step's travel (k / n), each shifted by a
    different fraction ``(7 k mod n) / n`` of one substep, so the first touch falls all over
    the control step and all over a substep."""
    k = np.arange(n)
    return k / n + (7 * k % n) / n / navigation.CONTACT_SUBSTEPS


def _overlap(boxes, p) -> float:
    """How far the sphere at ``p`` overlaps the nearest box (negative: clear of all)."""
    return RADIUS - min(float(b.distance(p)) for b in boxes)


# ------------------------------------------------------------------------------------------
# The default world: unchanged
# ------------------------------------------------------------------------------------------

#: Recorded with the code before solid contact: 400 steps of uniform actions in [-1.3, 1.3]^2
#: (clipped by the actuators; they reach the goal, reset and hit the arena's bound) from
#: RandomState(7), the sha256 of every timestep and of qpos, qvel after it.
DEFAULT_WORLD_DIGEST = "74d57bf191fafc3a894b4ed5acd72329ba1ba3739309c4c34079efb5d1ac855d"


def _random_digest(env, n=400, seed=7):
    rng = np.random.RandomState(seed)
    h = hashlib.sha256()
    env.reset()
    for _ in range(n):
        ts = env.step(rng.uniform(-1.3, 1.3, 2))
        hash_step(h, env, ts)
    return h.hexdigest()


@pytest.mark.parametrize("backend", tasks.BACKENDS)
def test_the_default_world_keeps_its_physics_bit_for_bit(backend):
    """Free motion in the training task is what the committed nav2d runs were trained on: 5
    substeps of 0.02 s and timesteps identical to the code before solid contact."""
    for env in (tasks.load("nav2d", seed=0, backend=backend),
                tasks.load("nav2d", perturbation="wall", level=0.0, seed=0, backend=backend),
                tasks.load("nav2d", boxes=[], seed=0, backend=backend)):
        assert not env.task.solid_contact
        assert env.physics.model.opt.timestep == 0.02 and env._n_sub_steps == 5
        assert _random_digest(env) == DEFAULT_WORLD_DIGEST


def test_a_box_switches_the_whole_world_to_the_contact_timestep():
    h = navigation.CONTROL_TIMESTEP / navigation.CONTACT_SUBSTEPS
    for kw in (dict(perturbation="barrier", level=0.3), dict(perturbation="wall", level=1.0),
               dict(boxes=[(-3.0, 3.0, 0.2, 0.2, 0.0)]),
               dict(perturbation="barrier", level=-0.1, boxes=[(-3.0, 3.0, 0.2, 0.2, 0.0)])):
        env = tasks.load("nav2d", seed=0, **kw)
        m = env.physics.model
        assert env.task.solid_contact and env._n_sub_steps == navigation.CONTACT_SUBSTEPS
        assert m.opt.timestep == pytest.approx(h, rel=1e-12)
        assert env.control_timestep == pytest.approx(navigation.CONTROL_TIMESTEP, rel=1e-12)
        # every contact of the point (its geom, its joint limits, every box) at (2 h, 1), and
        # the dead-beat servo kv = m / h
        boxes = [g for g in range(m.ngeom) if m.geom_contype[g] == 2]
        assert len(boxes) >= 2
        np.testing.assert_allclose(m.geom_solref[boxes], [[2 * h, 1.0]] * len(boxes))
        np.testing.assert_allclose(m.jnt_solref, [[2 * h, 1.0]] * m.njnt)
        np.testing.assert_allclose(m.actuator_biasprm[:, 2], -1.0 / h)
        np.testing.assert_allclose(m.actuator_gainprm[:, 0], 1.0 / h / navigation.CONTROL_TIMESTEP)
    # (the switch is made before the model is compiled, never after)
    env = tasks.load("nav2d", seed=0)
    with pytest.raises(RuntimeError, match="before the environment is built"):
        env.task.add_boxes([navigation.detour.Box((-3.0, 3.0), (0.2, 0.2), 0.0)], name="late")
    assert not env.task.solid_contact


# ------------------------------------------------------------------------------------------
# The 1 cm bound at full speed
# ------------------------------------------------------------------------------------------

STEPS = 2  # the first touch falls in the first; the second pushes on (and slides)


def _impacts(env, box, incidence_deg, phases):
    """Full-speed approaches (the largest action component 1) at ``incidence_deg`` from the
    face normal, starting a phase of one control step's normal travel before the face (and
    far enough along it that a grazing one slides on the face, not off its end): the overlaps
    after every control step, and how far from the box's mid-plane each ended."""
    ex, ey = box.axes()
    a = math.radians(incidence_deg)
    direction = -(math.cos(a) * ex + math.sin(a) * ey)  # into the +x face of the box
    action = direction / np.max(np.abs(direction))
    normal_step = float(np.linalg.norm(action)) * math.cos(a)
    along = 0.7 * box.half_size[1]  # it slides towards -ey: at most 2.83 m in two steps
    overlaps, ends = [], []
    for phase in phases:
        p0 = (np.asarray(box.center) + (HALF + RADIUS + 1e-4 + phase * normal_step) * ex
              + along * ey)
        env.reset()
        env.task.robot.set_position(env.physics, p0)
        for _ in range(STEPS):
            p = env.step(action).observation["point/position"].copy()
            overlaps.append(_overlap([box], p))
        ends.append(float((p - np.asarray(box.center)) @ ex))
    return np.array(overlaps), np.array(ends)


#: 0: the box faces along the axes (a full-speed action (1, 0) hits at 10 m/s); 45: as the
#: barrier and the walls, where the full-speed (1, 1) hits head-on at 14.1 m/s
@pytest.mark.parametrize("yaw", [0.0, 45.0, 20.0])
@pytest.mark.parametrize("backend", tasks.BACKENDS)
def test_full_speed_overlap_is_under_1cm_head_on_and_grazing(backend, yaw):
    env = tasks.load("nav2d", boxes=[{"center": (1.0, 1.0), "half_size": (HALF, 2.0),
                                      "angle": math.radians(yaw)}], seed=0, backend=backend)
    assert env.task.solid_contact
    box = env.task.boxes[0]
    n = 24 if backend == "fast" else 6
    worst = {}
    for incidence in (0.0, 30.0, 60.0, 80.0):
        overlaps, ends = _impacts(env, box, incidence, _phases(n))
        worst[incidence] = overlaps.max()
        assert overlaps.max() <= BOUND, (incidence, overlaps.max())
        # it hit the face and stays on its own side, its centre at radius + half-thickness
        assert np.all(ends > HALF + RADIUS - BOUND) and np.all(ends < HALF + RADIUS + 1e-3)
    assert worst[0.0] >= worst[80.0]  # (grazing goes in less)


def test_full_speed_overlap_within_every_substep_is_under_one_substeps_travel():
    """The bound is physical, not an artefact of looking after each control step: the
    overlap after every physics substep (an after_substep hook) never exceeds one substep's
    travel at full speed, sqrt(2) / CONTACT_SUBSTEPS = 7.1 mm."""
    worst = 0.0
    for yaw in (0.0, 45.0):
        env = tasks.load("nav2d", boxes=[{"center": (1.0, 1.0), "half_size": (HALF, 2.0),
                                          "angle": math.radians(yaw)}], seed=0)
        box = env.task.boxes[0]
        seen = []
        env.add_extra_hook("after_substep",
                           lambda physics, rs, seen=seen, box=box: seen.append(
                               _overlap([box], np.array(physics.data.qpos[:2]))))
        for incidence in (0.0, 45.0):
            _impacts(env, box, incidence, _phases(8))
        assert len(seen) == 2 * 8 * STEPS * navigation.CONTACT_SUBSTEPS
        worst = max(worst, max(seen))
    assert 0.5 * MAX_SUBSTEP_TRAVEL < worst <= MAX_SUBSTEP_TRAVEL + 1e-4 <= BOUND


# ------------------------------------------------------------------------------------------
# A slit narrower than the point
# ------------------------------------------------------------------------------------------

def _slit(gap: float, yaw_deg: float, backend: str):
    """Two boxes 0.1 m half-thick leaving a gap ``gap`` wide; the slit's axis ``u`` (the way
    through) is at ``yaw_deg``. Returns the env, the boxes, the slit's centre and ``u``."""
    yaw = math.radians(yaw_deg)
    u = np.array([math.cos(yaw), math.sin(yaw)])
    n = np.array([-u[1], u[0]])
    c = np.array([-2.0, 2.0])  # (its axis clear of the goal, its boxes of the start)
    length = 0.6
    boxes = [{"center": tuple(c + s * (gap / 2 + length) * n), "half_size": (HALF, length),
              "angle": yaw} for s in (1.0, -1.0)]
    env = tasks.load("nav2d", boxes=boxes, seed=0, backend=backend)
    return env, env.task.boxes, c, u, n


def _through_slit(env, boxes, c, u, n, gap, speeds, offsets, phases, steps=8):
    """Drives the point along ``u`` at each speed (the largest action component), from each
    lateral offset, starting a phase of one control step before it first touches the slit's
    corners. Returns (the furthest its centre got along u past the slit's centre, the largest
    overlap, how many approaches touched)."""
    furthest, worst, touched = -math.inf, -math.inf, 0
    for speed in speeds:
        action = speed * u / np.max(np.abs(u))
        step = float(np.linalg.norm(action))
        for offset in offsets:
            # where the centre first touches a corner, before the near face
            lateral = gap / 2 - abs(offset)
            touch = math.sqrt(max(RADIUS ** 2 - lateral ** 2, 0.0)) if lateral > 0 else RADIUS
            for phase in phases:
                p0 = c - (HALF + touch + 1e-4 + phase * step) * u + offset * n
                env.reset()
                env.task.robot.set_position(env.physics, p0)
                closest = math.inf
                for _ in range(steps):
                    p = env.step(action).observation["point/position"].copy()
                    furthest = max(furthest, float((p - c) @ u))
                    worst = max(worst, _overlap(boxes, p))
                    closest = min(closest, min(float(b.distance(p)) for b in boxes))
                touched += closest < RADIUS + 1e-3
    return furthest, worst, touched


@pytest.mark.parametrize("yaw", [0.0, 45.0])
@pytest.mark.parametrize("backend", tasks.BACKENDS)
def test_a_slit_narrower_than_the_point_cannot_be_passed(backend, yaw):
    """A 0.45 m gap (the point's diameter is 0.5): approached along the slit at speeds 0.1 to
    the maximum (the largest action component 1: 10 m/s along an axis, 14.1 m/s diagonally),
    centred or off-centre, at every phase of the control step, then pushed at that speed for
    8 steps. Its centre never gets past the slit's far face, nor even to the near one; before
    solid contact it got through in 56 of 160 of these approaches (92 of 160 diagonally)."""
    gap = 0.45
    env, boxes, c, u, n = _slit(gap, yaw, backend)
    if backend == "fast":
        speeds, offsets, phases = np.linspace(0.1, 1.0, 10), (0.0, 0.1), _phases(8)
    else:
        speeds, offsets, phases = (0.1, 0.55, 1.0), (0.0, 0.1), _phases(2)
    furthest, worst, touched = _through_slit(env, boxes, c, u, n, gap, speeds, offsets, phases)
    assert furthest < HALF  # never past the far face
    assert furthest < -HALF  # (nor into the slit)
    assert worst <= BOUND
    assert touched == len(speeds) * len(offsets) * len(phases)  # every approach reached it


def test_a_slit_wider_than_the_point_is_passed():
    """The same slit 0.55 m wide lets the point through at every speed: the test above
    measures the contact, not a geometry that blocks everything."""
    gap = 0.55
    env, boxes, c, u, n = _slit(gap, 45.0, "fast")
    for speed in (0.1, 0.5, 1.0):
        furthest, worst, _ = _through_slit(env, boxes, c, u, n, gap, [speed], (0.0,),
                                           _phases(2), steps=int(math.ceil(1.0 / speed)) + 3)
        assert furthest > HALF + RADIUS and worst < 0.0  # through, untouched
