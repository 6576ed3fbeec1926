"""The RARL adversary: bounded 2D forces on the robot's torso and feet, through a task hook.

RARL (Pinto et al. 2017) trains the protagonist jointly with an adversary that pushes the robot.
As in the authors' environments (gym-adv), the adversary's action is a 2D force in the plane of
motion on each of a few bodies, written into MuJoCo's external body forces
(``data.xfrc_applied``, a world-frame force at the body's centre of mass):

| task | bodies | axes | adversary action |
|---|---|---|---|
| cheetah_goal | torso, bfoot, ffoot | x, z | (6,) |
| walker_velocity | torso, right_foot, left_foot | x, z | (6,) |
| hopper_velocity | torso, foot | x, z | (4,) |
| nav2d | point | x, y (the point's plane) | (2,) |

The bodies, axes and bound are the robot's (``task.robot.spec.adversary``, tasks/robots.py), so
they travel with the robot: the Gym robots (``robot="gym"``) have the same bodies under Gym's
names (the walker's feet are ``foot`` and ``foot_left``).

The adversary's action reaches physics **only** through this hook::

    env = tasks.load("walker_velocity", seed=0, adversary=6.0)   # or attach(env, bound=6.0)
    env.adversary.set_action(a)      # a in [-1, 1]^(2 * bodies); force = bound * clip(a, -1, 1)
    env.step(protagonist_action)     # before_step writes the forces for this step only

- ``set_action`` applies to the **next** control step only: ``before_step`` writes the pending
  forces (held over the step's physics substeps) and clears them, so a force never leaks into a
  step whose driver did not set one. ``initialize_episode`` clears the pending action and the
  forces (``mj_resetData`` clears ``xfrc_applied`` too).
- ``bound`` (N, per body and axis, ``>= 0``) is the hook's option; an action outside [-1, 1] is
  clipped (like MuJoCo's ctrlrange clamp of the protagonist's action).
- A zero action (or a hook never driven) leaves every trajectory bit-identical to an environment
  without the hook (tested).
- The hook is not ``env.perturbation`` (which stays the test-time perturbation, usually None for
  training): it is ``env.adversary``. Evaluation environments are built without it.
"""

from __future__ import annotations

import math

import numpy as np
from dm_env import specs

from tasks.perturbations import Perturbation

_AXIS_COLUMN = {"x": 0, "y": 1, "z": 2}  # columns of an xfrc_applied row (force, then torque)


class AdversaryHook(Perturbation):
    """Bounded 2D forces on the torso and feet, set per step by whoever drives the adversary.

    The bodies and axes are the robot's ``spec.adversary``; ``bound`` is the hook's option (the
    RARL presets pass the robot's ``spec.adversary.bound``, launchers/configs.py)."""

    name = "adversary"

    def __init__(self, task, bound: float):
        try:
            bound = float(bound)
        except (TypeError, ValueError):
            bound = math.nan
        if not (math.isfinite(bound) and bound >= 0.0):
            raise ValueError(f"adversary bound must be a finite force >= 0 (N); got {bound!r}")
        super().__init__(task, bound)
        name = task.task_name
        facts = getattr(getattr(task.robot, "spec", None), "adversary", None)
        if facts is None:
            raise ValueError(f"task {name!r}: its robot has no adversary bodies "
                             "(RobotFacts.adversary, tasks/robots.py)")
        self._body_names = facts.bodies
        self._axes = facts.axes
        root = task.robot.mjcf_model
        self._bodies = []
        for body_name in self._body_names:
            body = root.find("body", body_name)
            if body is None:
                raise ValueError(f"{name}: the robot has no body {body_name!r}")
            self._bodies.append(body)
        n = len(self._bodies)
        self._columns = np.array([_AXIS_COLUMN[a] for a in self._axes], np.intp)
        self._pending = np.zeros((n, 2))   # forces for the next step (N)
        self._applied = np.zeros((n, 2))   # forces of the latest step (N)
        self._rows = None
        self._xfrc = None

    # -- what the driver sees ---------------------------------------------------------------
    @property
    def bound(self) -> float:
        """The largest force per body and axis (N)."""
        return self._level

    @property
    def body_names(self) -> tuple[str, ...]:
        return self._body_names

    @property
    def axes(self) -> tuple[str, str]:
        return self._axes

    @property
    def action_size(self) -> int:
        return 2 * len(self._bodies)

    def action_spec(self) -> specs.BoundedArray:
        """The adversary's action: one entry per (body, axis), body-major, in [-1, 1]."""
        return specs.BoundedArray((self.action_size,), np.float64, -1.0, 1.0, name="adversary")

    def set_action(self, action) -> None:
        """Sets the forces of the next control step: ``bound * clip(action, -1, 1)``."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.action_size,):
            raise ValueError(f"{self._task.task_name}: the adversary action must have shape "
                             f"({self.action_size},) (bodies {list(self._body_names)} x axes "
                             f"{list(self._axes)}); got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"the adversary action must be finite; got {a.tolist()}")
        np.multiply(np.clip(a, -1.0, 1.0).reshape(-1, 2), self._level, out=self._pending)

    @property
    def applied_force(self) -> np.ndarray:
        """The forces ``[bodies, 2]`` (N) written for the latest control step."""
        return self._applied.copy()

    # -- hooks --------------------------------------------------------------------------------
    def install(self, env) -> None:
        env.add_extra_hook("after_compile", self.after_compile)
        env.add_extra_hook("initialize_episode", self.initialize_episode)
        env.add_extra_hook("before_step", self.before_step)
        self.after_compile(env.physics, env.random_state)

    def after_compile(self, physics, random_state):
        del random_state
        self._rows = np.array([int(physics.bind(b).element_id) for b in self._bodies], np.intp)
        self._xfrc = physics.data.ptr.xfrc_applied

    def _write(self, forces: np.ndarray) -> None:
        self._xfrc[self._rows[:, None], self._columns[None, :]] = forces

    def initialize_episode(self, physics, random_state):
        del physics, random_state
        self._pending[:] = 0.0
        self._applied[:] = 0.0
        self._write(self._applied)

    def before_step(self, physics, action, random_state):
        del physics, action, random_state
        self._write(self._pending)
        self._applied[:] = self._pending
        self._pending[:] = 0.0

    def is_active(self, step: int) -> bool:
        del step
        return self._level > 0.0

    def describe(self) -> dict:
        d = super().describe()
        d.update(bound=self._level, bodies=list(self._body_names), axes=list(self._axes),
                 body_ids=None if self._rows is None else self._rows.tolist(),
                 action_size=self.action_size, units="N")
        return d


def attach(env, bound: float) -> AdversaryHook:
    """Installs an ``AdversaryHook`` on a built ``tasks.load`` environment as ``env.adversary``.

    Only extra hooks are added (the model is not recompiled), so this is the same as building
    the environment with ``tasks.load(..., adversary=bound)``.
    """
    if getattr(env, "adversary", None) is not None:
        raise ValueError("this environment already has an adversary")
    hook = AdversaryHook(env.task, bound)
    hook.install(env)
    env.adversary = hook
    return hook
