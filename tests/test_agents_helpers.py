"""Test helpers for the agent tests: a tiny kinematic point environment (no tasks/ import).

``PointEnv`` has the nav2d spec (observation {"point/position": (2,)}, action in [-1, 1]^2 =
displacement per step, reward -||p - goal||, termination within 0.5 of the goal (discount 0),
truncation after 100 steps (discount 1)) and the checkpoint API ``get_state/set_state``.
``make_nav2d()`` returns ``tasks.load("nav2d")`` when the task suite provides it, else PointEnv.
"""

from __future__ import annotations

import collections

import dm_env
import numpy as np
from dm_env import specs

GOAL = np.array([3.5, 3.5])


class PointEnv(dm_env.Environment):
    task_name = "point"
    control_timestep = 1.0

    def __init__(self, goal=GOAL, max_episode_steps: int = 100, radius: float = 0.5,
                 start_noise: float = 0.0, seed: int = 0):
        self.goal = np.asarray(goal, dtype=np.float64)
        self.max_episode_steps = int(max_episode_steps)
        self.radius = float(radius)
        self.start_noise = float(start_noise)
        self.perturbation = None
        self._rng = np.random.default_rng(seed)
        self._pos = np.zeros(2)
        self._step = 0
        self._needs_reset = True

    def _obs(self):
        return collections.OrderedDict([("point/position", self._pos.copy())])

    def reset(self):
        self._pos = self.start_noise * self._rng.uniform(-1, 1, size=2)
        self._step = 0
        self._needs_reset = False
        return dm_env.restart(self._obs())

    def step(self, action):
        if self._needs_reset:
            return self.reset()
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._pos = np.clip(self._pos + a, -4.0, 4.0)
        self._step += 1
        dist = float(np.linalg.norm(self._pos - self.goal))
        reward = -dist
        if dist <= self.radius:
            self._needs_reset = True
            return dm_env.termination(reward, self._obs())
        if self._step >= self.max_episode_steps:
            self._needs_reset = True
            return dm_env.truncation(reward, self._obs())
        return dm_env.transition(reward, self._obs())

    def observation_spec(self):
        return collections.OrderedDict(
            [("point/position", specs.Array((2,), np.float64, name="point/position"))])

    def action_spec(self):
        return specs.BoundedArray((2,), np.float64, -1.0, 1.0, name="action")

    def measurements(self):
        return {"step": self._step, "x": float(self._pos[0]), "x_velocity": 0.0,
                "body_xyz": np.array([self._pos[0], self._pos[1], 0.0])}

    def get_state(self):
        bits = self._rng.bit_generator.state["state"]
        return {"pos": self._pos.copy(), "step": np.array(self._step),
                "needs_reset": np.array(self._needs_reset),
                "rng": np.array([bits["state"], bits["inc"]], dtype=object).astype(str)}

    def set_state(self, state):
        self._pos = np.array(state["pos"], dtype=np.float64)
        self._step = int(state["step"])
        self._needs_reset = bool(state["needs_reset"])
        st = self._rng.bit_generator.state
        st["state"] = {"state": int(state["rng"][0]), "inc": int(state["rng"][1])}
        self._rng.bit_generator.state = st


def make_nav2d(seed: int = 0) -> dm_env.Environment:
    """``tasks.load("nav2d", seed=seed)`` if available, else the PointEnv stand-in."""
    try:
        import tasks

        return tasks.load("nav2d", seed=seed)
    except Exception:  # task suite not there yet, or nav2d not registered
        return PointEnv(seed=seed)


def test_point_env_reaches_goal_and_truncates():
    env = PointEnv()
    ts = env.reset()
    assert ts.first()
    for _ in range(3):
        ts = env.step(np.ones(2))
        assert ts.mid() and ts.discount == 1.0
    ts = env.step(np.full(2, 0.5))  # (3.5, 3.5): the goal
    assert ts.last() and ts.discount == 0.0 and ts.reward == 0.0
    env.reset()
    for _ in range(99):
        assert not env.step(np.zeros(2)).last()
    ts = env.step(np.zeros(2))
    assert ts.last() and ts.discount == 1.0


def test_point_env_state_round_trip():
    env = PointEnv(start_noise=0.3, seed=3)
    env.reset()
    env.step(np.array([0.5, 0.2]))
    state = env.get_state()
    a = [env.step(np.array([0.1, 0.3])).observation["point/position"] for _ in range(3)]
    env.reset()
    env2 = PointEnv(start_noise=0.3, seed=99)
    env2.set_state(state)
    b = [env2.step(np.array([0.1, 0.3])).observation["point/position"] for _ in range(3)]
    np.testing.assert_array_equal(np.array(a), np.array(b))
