"""nav2d walls and the barrier: solid at every approach phase and speed (overlapped by at most
1 cm), and the exact cost of passing the barrier (tasks/detour.py) as stored with its level
grid."""

import math

import numpy as np
import pytest

import tasks
from tasks import detour, navigation, perturbations

START, GOAL = navigation.START, navigation.GOAL
RADIUS = navigation.POINT_RADIUS
GEOMETRY = tasks.spec("nav2d").barrier


def _conditions():
    """(perturbation, level, options) for every nav2d level with a box in it."""
    out = []
    for layout in tasks.WALL_LAYOUTS:
        out += [("wall", float(lv), {"layout": layout})
                for lv in tasks.levels("nav2d", "wall") if lv > 0]
    for side in tasks.BARRIER_SIDES:
        out += [("barrier", float(lv), {"side": side}) for lv in tasks.levels("nav2d", "barrier")]
    return out


def _local(box, p):
    ex, ey = box.axes()
    d = np.asarray(p) - np.asarray(box.center)
    return float(d @ ex), float(d @ ey)


def test_one_substep_of_a_box_world_moves_the_point_by_under_1cm():
    """A world with a box steps at the contact timestep (tasks/navigation.py): one substep
    carries the point at most sqrt(2) / CONTACT_SUBSTEPS (|a|_inf <= 1 per control step), the
    most its sphere can overlap a box before the contact acts; far less than the thinnest
    box's half-thickness plus the radius, so nothing can be tunnelled through."""
    max_substep = math.sqrt(2) / navigation.CONTACT_SUBSTEPS
    assert max_substep < 0.01
    assert RADIUS + navigation.MIN_BOX_HALF_SIZE >= 20 * max_substep
    for perturbation, level in (("barrier", -0.25), ("wall", 0.25)):
        env = tasks.load("nav2d", perturbation=perturbation, level=level, seed=0)
        assert env.task.solid_contact and env.physics.model.opt.timestep == pytest.approx(
            navigation.CONTROL_TIMESTEP / navigation.CONTACT_SUBSTEPS, rel=1e-12)


def _approaches(box, boxes):
    """Start positions and actions aimed at both long faces of ``box``: lateral positions
    along its length, approach phases (distance to the face at the start, within one control
    step), speeds and angles of incidence. Starts inside the arena and clear of every box."""
    ex, ey = box.axes()
    c = np.asarray(box.center)
    half_len, t = box.half_size
    for face in (1.0, -1.0):
        for frac in (-0.7, 0.0, 0.7):
            x_local = frac * max(half_len - RADIUS, 0.0)
            for phase in np.linspace(0.0, 1.0, 6, endpoint=False):
                for speed in (0.7, 1.0):
                    for angle in (-30.0, 0.0, 30.0):
                        a = math.radians(angle)
                        direction = -face * (math.cos(a) * ey + math.sin(a) * ex)
                        action = speed * direction / np.max(np.abs(direction))
                        step = float(np.linalg.norm(action) * math.cos(a))  # toward the face
                        d0 = RADIUS + t + 1e-3 + phase * step
                        p0 = c + x_local * ex + face * d0 * ey
                        if np.max(np.abs(p0)) > navigation.BOUND - 0.01:
                            continue
                        if min(b.distance(p0) for b in boxes) < RADIUS + 1e-4:
                            continue
                        yield p0, action


@pytest.mark.parametrize("perturbation,level,options", _conditions(),
                         ids=lambda v: f"{v}" if not isinstance(v, dict) else
                         ",".join(f"{k}={x}" for k, x in v.items()))
def test_walls_are_solid_at_every_approach(perturbation, level, options):
    env = tasks.load("nav2d", perturbation=perturbation, level=level, seed=0, **options)
    boxes = env.perturbation.boxes
    robot = env.task.robot
    tried = 0
    for box in boxes:
        half_len = box.half_size[0]
        for p0, action in _approaches(box, boxes):
            env.reset()
            robot.set_position(env.physics, p0)
            prev = p0
            for _ in range(6):
                ts = env.step(action)
                p = ts.observation["point/position"].copy()
                # the sphere overlaps no box by more than 1 cm (contact lets its skin in by up
                # to one substep's travel, 7.1 mm, then pushes it back out on its own side)
                assert min(b.distance(p) for b in boxes) > RADIUS - 0.01, (box, p0, action, p)
                x0, y0 = _local(box, prev)
                x1, y1 = _local(box, p)
                if y0 * y1 < 0:
                    # it changed sides: only round an end (the crossing point is off the box)
                    x_cross = x0 + (x1 - x0) * y0 / (y0 - y1)
                    assert abs(x_cross) > half_len, ("through the wall", box, p0, action, p)
                prev = p
                if ts.last():
                    break
            tried += 1
    assert tried >= 12 * len(boxes)


# The replays that once went through the 4 cm walls (actions, then greedy moves to the goal).
TUNNELS = [[(1.0, 0.918), (1.0, 1.0), (0.68, 0.68)]] + [
    [(s, s), (1.0, 1.0), (1.0, 1.0)] for s in np.linspace(0.75, 0.96, 8)]


def _greedy_return(env, actions):
    ts = env.reset()
    total, steps = 0.0, 0
    while not ts.last():
        if steps < len(actions):
            a = np.asarray(actions[steps])
        else:
            a = np.clip(np.asarray(GOAL) - ts.observation["point/position"], -1, 1)
        ts = env.step(a)
        total += ts.reward
        steps += 1
    return total, ts


@pytest.mark.parametrize("level", [0.25, 1.0, 2.0, 3.0])
def test_the_known_tunnelling_replays_are_stopped(level):
    env = tasks.load("nav2d", perturbation="wall", level=level, layout="center", seed=0)
    for actions in TUNNELS:
        total, ts = _greedy_return(env, actions)
        assert ts.discount == 1.0 and total < -100, (level, actions, total)


def test_barrier_geometry_and_sides():
    m = np.add(START, GOAL) / 2
    n = np.array([-1.0, 1.0]) / math.sqrt(2)  # left of the start-goal line
    for side, sign in (("+", 1.0), ("-", -1.0)):
        for reach in (-0.25, 0.0, 0.3):
            box = perturbations.barrier_box(reach, side, START, GOAL, GEOMETRY)
            tip = np.asarray(box.center) - sign * box.half_size[0] * n
            np.testing.assert_allclose((tip - m) @ n, -sign * reach, atol=1e-12)
            far = np.asarray(box.center) + sign * box.half_size[0] * n
            assert np.max(np.abs(far)) > navigation.BOUND  # its far end is off the arena
    with pytest.raises(ValueError, match="side"):
        tasks.load("nav2d", perturbation="barrier", level=0.0, side="left")
    with pytest.raises(ValueError, match=r"\[-0.25, 0.3\]"):
        tasks.load("nav2d", perturbation="barrier", level=0.5)


def test_stored_passing_returns_are_the_optimum_of_every_level():
    levels = tasks.levels("nav2d", "barrier")
    assert sorted(perturbations.BARRIER_PASSING_RETURN) == [round(float(x), 6) for x in levels]
    ref = tasks.reference_returns("nav2d", "barrier", levels)
    assert ref["train_optimum"] == pytest.approx(-4.5 * math.sqrt(2))
    cost = ref["train_optimum"] - np.asarray(ref["passing_optimum"])
    assert np.all(np.diff(cost) > 0)  # a longer reach costs more
    assert 0 <= cost[0] < 0.01  # the tip just touches the straight path's disc
    # The grid spans the ε-ball of the nav2d preset (ε = 0.05 |R| with R near the optimum):
    eps = 0.05 * abs(ref["train_optimum"])
    assert cost[0] < eps < cost[-1] and cost[-1] > 4 * eps
    assert tasks.reference_returns("nav2d", "wall", [1.0]) is None


@pytest.mark.parametrize("level", [-0.2, 0.1])
def test_passing_return_recomputed_and_replayed_in_mujoco(level):
    kw = dict(start=START, goal=GOAL, goal_radius=navigation.GOAL_RADIUS, radius=RADIUS,
              bound=navigation.BOUND)
    stored = perturbations.BARRIER_PASSING_RETURN[level]
    for side in tasks.BARRIER_SIDES:  # mirror images: the same optimum
        box = perturbations.barrier_box(level, side, START, GOAL, GEOMETRY)
        sol = detour.best_return([box], **kw)
        assert sol.best_return == pytest.approx(stored, abs=1e-6)
        assert sol.clearance >= RADIUS
        # Replayed in the test world the optimal actions pass the barrier untouched and earn
        # exactly the computed return; in the training world too.
        for perturbation in ("barrier", None):
            opts = {"side": side} if perturbation else {}
            env = tasks.load("nav2d", perturbation=perturbation,
                             level=level if perturbation else 0.0, seed=0, **opts)
            ts = env.reset()
            total = 0.0
            for a in sol.actions:
                ts = env.step(a)
                total += ts.reward
            assert ts.last() and ts.discount == 0.0
            assert total == pytest.approx(sol.best_return, abs=1e-6)
    # A straight-line controller: deflected round the tip by the frictionless contact while its
    # tip is short of the line (then it may beat the untouched optimum: contact bends a
    # step's path round the corner); stopped by the barrier once the tip reaches the line.
    env = tasks.load("nav2d", perturbation="barrier", level=level, seed=0)
    total, ts = _greedy_return(env, [])
    if level < 0:
        assert ts.discount == 0.0 and total > stored - 0.2
    else:
        assert ts.discount == 1.0 and total < -100


def test_segment_box_distance_is_exact():
    box = detour.Box(center=(0.0, 0.0), half_size=(1.0, 0.1), yaw=0.0)
    assert detour.segment_box_distance((-2, 1), (2, 1), box) == pytest.approx(0.9)
    assert detour.segment_box_distance((-2, -1), (2, 1), box) == 0.0  # crosses it
    assert detour.segment_box_distance((1.5, -1), (1.5, 1), box) == pytest.approx(0.5)
    # closest to the corner (1, 0.1), at an interior point of the segment
    assert detour.segment_box_distance((0.5, 1.1), (1.5, 0.1), box) == pytest.approx(
        0.5 / math.sqrt(2))
    assert detour.segment_box_distance((1.3, 0.5), (1.3, 0.5), box) == pytest.approx(0.5)


def test_barrier_level_can_be_set_in_place():
    moved = tasks.load("nav2d", perturbation="barrier", level=-0.1, side="-", seed=3)
    assert moved.level_settable
    moved.set_level(0.2)
    fresh = tasks.load("nav2d", perturbation="barrier", level=0.2, side="-", seed=3)
    for env in (moved, fresh):
        env.reset()
    for name in ("geom_pos", "geom_size", "body_ipos", "body_pos"):
        np.testing.assert_array_equal(getattr(moved.physics.model, name),
                                      getattr(fresh.physics.model, name), err_msg=name)
    assert _greedy_return(moved, [(1.0, 0.5)])[0] == _greedy_return(fresh, [(1.0, 0.5)])[0]
