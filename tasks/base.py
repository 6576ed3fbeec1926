"""The composer Task shared by every SMERL task: step counting, action checks, measurements.

A task knows its robot, reward and termination rule, and nothing about perturbations: those are
hook objects (tasks/perturbations.py) that add props to the arena and extra hooks to the
environment.

Step semantics (both environment backends; see docs/tasks.md):

- ``step_count`` is the 1-based index of the control step in progress while the step's hooks run
  (it is incremented first thing in ``before_step``), and the number of steps taken afterwards.
  Perturbation windows are expressed in these indices ("steps 10 to 15" = the 10th..15th call
  of ``env.step`` after a reset, inclusive).
- The episode ends after exactly ``max_episode_steps`` steps (counted here; the environment's
  ``time_limit`` stays infinite, so float time never rounds a step count), or earlier on a true
  termination. ``get_discount`` is 0.0 only for a true termination, 1.0 for the time limit.
"""

from __future__ import annotations

import numpy as np
from dm_control import composer

_FLOAT64 = np.dtype(np.float64)


class SmerlTask(composer.Task):
    """Base class: an arena with one robot, a reward and a termination rule."""

    task_name: str = ""
    #: whether an episode draws nothing from the environment's RNG (fixed start, no noise): a
    #: deterministic policy then runs the same episode whatever the seed, and evaluation runs
    #: it once for all its seeds (smerl_dmc/evaluation.py ``run_episodes``)
    seed_free_episodes: bool = False

    def __init__(self, arena, robot, *, physics_timestep: float, substeps: int,
                 max_episode_steps: int):
        self._arena = arena
        self._robot = robot
        arena.attach(robot)
        self.set_timesteps(control_timestep=physics_timestep * substeps,
                           physics_timestep=physics_timestep)
        self._dt = float(physics_timestep * substeps)
        self._max_episode_steps = int(max_episode_steps)
        for obs in robot.observables.as_dict().values():
            obs.enabled = True
        self._step = 0
        self._x_before = 0.0
        # Results of the latest step, evaluated lazily once all after_step hooks have run.
        self._evaluated_step = 0
        self._reward = 0.0
        self._terminated = False
        self._x_velocity = 0.0
        self._ctrl = None
        self._qpos = None
        self._x_adr = 0
        self._action_shape = None

    # -- structure ------------------------------------------------------------------------------
    @property
    def root_entity(self):
        return self._arena

    @property
    def arena(self):
        return self._arena

    @property
    def robot(self):
        return self._robot

    @property
    def spec(self):
        """The task's ``TaskSpec`` (tasks/specs.py): its episode length, robots, level grids and
        the anchors the perturbations read. Each task class returns its module's spec."""
        raise NotImplementedError(f"{type(self).__name__} has no TaskSpec")

    @property
    def max_episode_steps(self) -> int:
        return self._max_episode_steps

    @property
    def step_count(self) -> int:
        return self._step

    def observation_functions(self):
        """{observation key: fn(physics) -> np.ndarray}, the raw readers behind the observables.

        The fast backend calls these directly; the composer backend calls them through the
        ``observable.Generic`` observables of the robot. Same functions, same values.
        """
        prefix = self._robot.mjcf_model.model
        return {f"{prefix}/{name}": fn for name, fn in self._robot.observation_functions().items()}

    # -- hooks ------------------------------------------------------------------------------------
    def after_compile(self, physics, random_state):
        del random_state
        data = physics.data.ptr
        self._ctrl = data.ctrl
        self._qpos = data.qpos
        self._x_adr = int(physics.bind(self._robot.x_joint).qposadr)
        self._action_shape = (physics.model.nu,)
        if not physics.model.actuator_ctrllimited.all():
            raise ValueError(f"{self.task_name}: every actuator must be ctrllimited")

    def initialize_episode(self, physics, random_state):
        self._step = 0
        self._evaluated_step = 0
        self._reward = 0.0
        self._terminated = False
        self._x_velocity = 0.0
        self.initialize_robot(physics, random_state)
        self._x_before = self._qpos.item(self._x_adr)

    def initialize_robot(self, physics, random_state):
        raise NotImplementedError

    def before_step(self, physics, action, random_state):
        del physics, random_state
        a = self.check_action(action)
        self._step += 1
        self._x_before = self._qpos.item(self._x_adr)
        # As in the official (Gym) envs the action is written as given: MuJoCo clamps it to the
        # actuators' ctrlrange ([-1, 1], ctrllimited) when it computes the forces, and the
        # control cost of the velocity tasks is computed on data.ctrl (the action, after a motor
        # perturbation zeroed entries).
        self._ctrl[:] = a

    def check_action(self, action) -> np.ndarray:
        """ValueError for a wrong shape or a non-finite entry (before any physics step)."""
        a = action
        if a.__class__ is not np.ndarray or a.dtype is not _FLOAT64:
            a = np.asarray(action, dtype=np.float64)
        if a.shape != self._action_shape:
            raise ValueError(
                f"{self.task_name}: action must have shape {self._action_shape} (one entry per "
                f"actuator, in [-1, 1]); got shape {a.shape}")
        total = sum(a.tolist())  # (the cheapest finiteness test for a few entries)
        if total - total != 0.0:  # NaN or inf somewhere (or an overflowing sum)
            if not np.isfinite(a).all():
                raise ValueError(f"{self.task_name}: action must be finite; got {a.tolist()}")
        return a

    def _evaluate(self):
        if self._evaluated_step != self._step:
            self._x_velocity = (self._qpos.item(self._x_adr) - self._x_before) / self._dt
            self._reward, self._terminated = self.reward_and_termination()
            self._evaluated_step = self._step

    def reward_and_termination(self) -> tuple[float, bool]:
        raise NotImplementedError

    def get_reward(self, physics):
        if self._evaluated_step != self._step:
            self._evaluate()
        return self._reward

    def get_discount(self, physics):
        if self._evaluated_step != self._step:
            self._evaluate()
        return 0.0 if self._terminated else 1.0

    def should_terminate_episode(self, physics):
        if self._evaluated_step != self._step:
            self._evaluate()
        return self._terminated or self._step >= self._max_episode_steps

    # -- extras used by the environments ---------------------------------------------------------
    @property
    def terminated(self) -> bool:
        """True if the latest step ended the episode for a task reason (not the time limit)."""
        self._evaluate()
        return self._terminated

    def measurements(self) -> dict:
        self._evaluate()
        return {
            "step": self._step,
            "x": self._robot.x(),
            "x_velocity": self._x_velocity,
            "body_xyz": self.body_xyz(),
        }

    def body_xyz(self) -> np.ndarray:
        raise NotImplementedError

    def get_state(self) -> dict:
        return {
            "task/step": np.array(self._step, np.int64),
            "task/x_before": np.array(self._x_before, np.float64),
            "task/evaluated_step": np.array(self._evaluated_step, np.int64),
            "task/reward": np.array(self._reward, np.float64),
            "task/terminated": np.array(self._terminated, np.bool_),
            "task/x_velocity": np.array(self._x_velocity, np.float64),
        }

    def set_state(self, state) -> None:
        self._step = int(state["task/step"])
        self._x_before = float(state["task/x_before"])
        self._evaluated_step = int(state["task/evaluated_step"])
        self._reward = float(state["task/reward"])
        self._terminated = bool(state["task/terminated"])
        self._x_velocity = float(state["task/x_velocity"])
