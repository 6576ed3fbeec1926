"""The exact cost of passing a nav2d barrier: trajectory optimisation of the kinematic point.

nav2d's point moves by its action each control step, ``p_k = p_{k-1} + a_k`` with
``a_k ∈ [-1, 1]^2``, along the straight segment between the two positions (the servo is
dead-beat, tasks/robots.py). Its reward is ``-|p_k - goal|`` after each step and the episode ends
at the first step inside the goal radius. So the best return of *any* policy that passes a set
of static boxes without touching them is the optimum of

    max over N and p_1..p_N   -sum_k |p_k - goal|
    subject to   |p_k - p_{k-1}|_inf <= 1,   |p_N - goal| <= goal_radius,
                 every segment p_{k-1} p_k keeps its centre at least ``radius`` from every box.

(An earlier entry into the goal only shortens the sum, so the optimum over N needs no constraint
that p_1..p_{N-1} stay outside.)

This is the best training-world return of a behaviour the boxes do not touch, so one that earns
exactly that return in the test world too. Contact can do a little better in the test world:
the frictionless walls deflect a step that clips a corner round it, bending that step's path,
and a straight-line controller slides round a barrier tip that reaches less than 2.5 cm across
the line (measured in docs/tasks.md). The stored cost is the cost of passing untouched.

``best_return`` solves it with SLSQP from several starts per N (the segment constraints are
imposed on points sampled along each segment), then *verifies* the result with exact
segment-rectangle distances. Returns of this kind are what the paper's Figure 8 puts on its x
axis, R_M(π*_M) − R_M(π*_M′): the return lost in the training world by the best policy of the
test world. ``passing_cost`` computes it, and the barrier level grid stores it
(tasks/perturbations.py: ``barrier_detour_table``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import optimize


@dataclasses.dataclass(frozen=True)
class Box:
    """A rectangle: centre (x, y), half-sizes along its own axes, and its yaw (radians)."""

    center: tuple[float, float]
    half_size: tuple[float, float]
    yaw: float

    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([c, s]), np.array([-s, c])

    def corners(self) -> np.ndarray:
        ex, ey = self.axes()
        hx, hy = self.half_size
        c = np.asarray(self.center)
        return np.array([c + sx * hx * ex + sy * hy * ey
                         for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))])

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance of points ``[..., 2]`` to the rectangle (0 inside)."""
        ex, ey = self.axes()
        d = np.asarray(points, float) - np.asarray(self.center)
        qx = np.abs(d @ ex) - self.half_size[0]
        qy = np.abs(d @ ey) - self.half_size[1]
        return np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))


def _point_segment_distance(p, a, b) -> float:
    ab = b - a
    denom = float(ab @ ab)
    t = 0.0 if denom == 0 else min(1.0, max(0.0, float((p - a) @ ab) / denom))
    return float(np.linalg.norm(p - (a + t * ab)))


def _segments_cross(a, b, c, d) -> bool:
    def orient(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
    return (o1 * o2 < 0) and (o3 * o4 < 0)


def segment_box_distance(a, b, box: Box) -> float:
    """Exact distance between the segment ``a b`` and a rectangle (0 if they meet)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if box.distance(a) == 0.0 or box.distance(b) == 0.0:
        return 0.0
    corners = box.corners()
    edges = [(corners[i], corners[(i + 1) % 4]) for i in range(4)]
    if any(_segments_cross(a, b, c, d) for c, d in edges):
        return 0.0
    return float(min([box.distance(a), box.distance(b)]
                     + [_point_segment_distance(c, a, b) for c in corners]))


def path_return(points: np.ndarray, goal) -> float:
    """Return of the positions p_1..p_N (reward -|p_k - goal| after each step)."""
    return -float(np.linalg.norm(np.asarray(points) - np.asarray(goal), axis=1).sum())


def path_clearance(start, points: np.ndarray, boxes) -> float:
    """Exact smallest distance between the path's segments and the boxes (inf: no boxes)."""
    pts = np.vstack([np.asarray(start, float)[None], np.asarray(points, float)])
    return min((segment_box_distance(pts[k], pts[k + 1], box)
                for k in range(len(pts) - 1) for box in boxes), default=math.inf)


@dataclasses.dataclass
class DetourSolution:
    best_return: float
    points: np.ndarray        # [N, 2] positions after each step (p_1..p_N)
    actions: np.ndarray       # [N, 2] p_k - p_{k-1}
    clearance: float          # exact smallest distance of the path's segments to the boxes


def best_return(boxes, *, start, goal, goal_radius: float, radius: float, bound: float,
                margin: float = 1e-3, samples: int = 24, max_extra_steps: int = 2,
                waypoint_offsets=(0.0, 0.2)) -> DetourSolution:
    """The best return of a path from ``start`` into the goal that keeps the point's centre at
    least ``radius + margin`` from every box (exactly verified), see the module docstring.

    ``margin`` (1 mm by default) keeps the verified path strictly clear of contact, so replaying
    its actions in MuJoCo touches nothing; the optimum without it is higher by at most a few
    times the margin. Raises RuntimeError if no start converged to a verified path."""
    start = np.asarray(start, float)
    goal = np.asarray(goal, float)
    boxes = list(boxes)
    clear = radius + margin
    lam = np.linspace(0.0, 1.0, samples)
    # Fewest steps that can reach the goal disc at all.
    n_min = max(1, math.ceil((np.max(np.abs(goal - start)) - goal_radius / math.sqrt(2)) - 1e-9))

    def unpack(x, n):
        return x.reshape(n, 2)

    def objective(x, n):
        d = unpack(x, n) - goal
        return float(np.sqrt((d * d).sum(axis=1) + 1e-12).sum())

    def step_box(x, n):  # 1 - |Δ|_inf >= 0 componentwise, both signs
        pts = np.vstack([start[None], unpack(x, n)])
        delta = np.diff(pts, axis=0).ravel()
        return np.concatenate([1.0 - delta, 1.0 + delta])

    def in_goal(x, n):
        d = unpack(x, n)[-1] - goal
        return np.array([goal_radius ** 2 - float(d @ d)])

    def in_arena(x, n):
        return np.concatenate([bound - x, bound + x])

    corners = [box.corners() for box in boxes]

    def clearances(x, n):
        # The distance between a segment and a rectangle they do not cross is attained at a
        # segment end or at a rectangle corner: the points sampled along each segment (ends
        # included; they also catch a segment crossing a box) plus, per corner, the segment's
        # point nearest to it make the sampled constraint exact.
        pts = np.vstack([start[None], unpack(x, n)])
        a, ab = pts[:-1], np.diff(pts, axis=0)
        seg = a[:, None, :] + lam[None, :, None] * ab[:, None, :]
        out = [box.distance(seg).ravel() - clear for box in boxes]
        denom = np.maximum((ab * ab).sum(axis=1), 1e-18)
        for cs in corners:
            for c in cs:
                t = np.clip(((c - a) * ab).sum(axis=1) / denom, 0.0, 1.0)
                out.append(np.linalg.norm(a + t[:, None] * ab - c, axis=1) - clear)
        return np.concatenate(out)

    def initial_guesses(n):
        guesses = [np.linspace(start, goal, n + 1)[1:]]
        for box in boxes:  # round each end of each box, a little past its corner
            ex, ey = box.axes()
            c = np.asarray(box.center)
            for end in (+1.0, -1.0):
                for off in waypoint_offsets:
                    w = c + end * (box.half_size[0] + clear + off) * ex
                    if np.max(np.abs(w)) > bound:
                        continue  # no way round that end inside the arena
                    for k in range(1, n):
                        first = np.linspace(start, w, k + 1)[1:]
                        second = np.linspace(w, goal, n - k + 1)[1:]
                        guesses.append(np.vstack([first, second]))
        return guesses

    best = None
    for n in range(n_min, n_min + max_extra_steps + 1):
        cons = [{"type": "ineq", "fun": step_box, "args": (n,)},
                {"type": "ineq", "fun": in_goal, "args": (n,)},
                {"type": "ineq", "fun": in_arena, "args": (n,)}]
        if boxes:
            cons.append({"type": "ineq", "fun": clearances, "args": (n,)})
        for guess in initial_guesses(n):
            res = optimize.minimize(objective, guess.ravel(), args=(n,), method="SLSQP",
                                    constraints=cons, options={"maxiter": 500, "ftol": 1e-12})
            pts = unpack(res.x, n)
            # Verify exactly (the optimiser's constraints are sampled and may be violated by
            # its tolerance): action box, goal, arena and the exact segment clearance.
            acts = np.diff(np.vstack([start[None], pts]), axis=0)
            if np.max(np.abs(acts)) > 1 + 1e-9 or np.max(np.abs(pts)) > bound + 1e-9:
                continue
            if np.linalg.norm(pts[-1] - goal) > goal_radius + 1e-9:
                continue
            clearance = path_clearance(start, pts, boxes)
            if clearance < radius + 0.5 * margin:
                continue
            ret = path_return(pts, goal)
            if best is None or ret > best.best_return:
                best = DetourSolution(ret, pts, acts, clearance)
    if best is None:
        raise RuntimeError("no verified path found")
    return best


def passing_cost(boxes, **kw) -> tuple[float, float, DetourSolution]:
    """(best return without the boxes, best return passing them, the passing solution)."""
    free = best_return([], **kw)
    solution = best_return(boxes, **kw)
    return free.best_return, solution.best_return, solution


def barrier_table(levels=None, side: str = "+") -> dict:
    """The exact passing costs of the nav2d barrier at ``levels`` (default: its whole grid),
    as stored in tasks/perturbations.py (``BARRIER_PASSING_RETURN``)."""
    from tasks import navigation, perturbations

    geometry = navigation.NAV2D.barrier
    if levels is None:
        levels = navigation.NAV2D.grid("barrier")
    kw = dict(start=navigation.START, goal=navigation.GOAL, goal_radius=navigation.GOAL_RADIUS,
              radius=navigation.POINT_RADIUS, bound=navigation.BOUND)
    free = best_return([], **kw)
    rows = {}
    for level in levels:
        box = perturbations.barrier_box(float(level), side, navigation.START, navigation.GOAL,
                                        geometry)
        rows[round(float(level), 6)] = best_return([box], **kw)
    return {"train_optimum": free.best_return, "passing": rows}


def main() -> None:
    """``python -m tasks.detour``: recomputes the barrier table and prints it as stored."""
    import time

    t0 = time.perf_counter()
    table = barrier_table()
    print(f"# nav2d optimum without the barrier: {table['train_optimum']!r}")
    print("BARRIER_PASSING_RETURN = {  # level D: best return passing the barrier")
    for level, sol in table["passing"].items():
        gap = table["train_optimum"] - sol.best_return
        print(f"    {level!r}: {sol.best_return!r},  # cost {gap:.4f}, {len(sol.points)} steps, "
              f"clearance {sol.clearance:.4f}")
    print("}")
    print(f"# {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
