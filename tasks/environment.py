"""The two environment backends ``tasks.load`` returns, with the extras of docs/interfaces.md.

- ``ComposerEnvironment``: ``composer.Environment`` itself (its ``step``, observation updater and
  ``Physics.step`` wrapper), plus the extra attributes. ``tasks.load(..., backend='composer')``.
- ``FastEnvironment`` (the default): the same object and the same compiled model, props, task and
  hooks, but ``reset`` and ``step`` are thin loops that call composer's hook
  aggregator directly, steps MuJoCo with the same call sequence as ``Physics.step`` in legacy mode
  (``mj_step2``; ``mj_step`` x (n-1); ``mj_step1``) once per control step instead of once per
  substep, and reads the observations through the same functions the observables wrap, skipping
  the observation ``Updater``; ``reset`` makes ``Physics.reset_context``'s calls directly
  (``mj_resetData``, ``mj_forward`` without actuation, the ``initialize_episode`` hooks, again
  ``mj_forward`` without actuation). Timesteps are bit-identical to the composer backend (tested).

  Where the fast path does not apply it falls back to composer's per-substep loop: when a task,
  entity or extra hook defines ``before_substep``/``after_substep``. Observables other than the
  task's own plain readers (a corruptor, delay, buffer or aggregator) are refused at
  construction: use ``backend='composer'`` for those.

Both backends compile the model once, at construction (``recompile_mjcf_every_episode=False``
and the first ``reset`` does not recompile), so ``env.physics`` stays valid for the life of the
environment.
"""

from __future__ import annotations

import collections
import zlib

import dm_env
import mujoco
import numpy as np
from dm_control import composer
from dm_control.composer import environment as composer_environment
from dm_control.rl import control

from tasks import perturbations as _perturbations

_FIRST = dm_env.StepType.FIRST
_MID = dm_env.StepType.MID
_LAST = dm_env.StepType.LAST
_DISABLE_ACTUATION = int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)


class _CallableFloat(float):
    """A float that can also be called, so ``env.control_timestep`` is the documented float and
    ``env.control_timestep()`` (composer's own method, used by dm_control tools) still works."""

    def __call__(self) -> float:
        return float(self)


class _Extras:
    """The attributes of docs/interfaces.md shared by both backends."""

    backend = ""

    def _init_extras(self, task_name: str, perturbation):
        self.task_name = task_name
        self.perturbation = perturbation
        self.max_episode_steps = int(self._task.max_episode_steps)
        # The constructor has compiled the model and run after_compile; nothing in this package
        # edits MJCF per episode, so the first reset need not compile again (this keeps
        # env.physics valid for the environment's lifetime; the RNG is not involved).
        self._mjcf_never_compiled = False
        if perturbation is not None:
            perturbation.install(self)

    @property
    def control_timestep(self) -> _CallableFloat:
        return _CallableFloat(self._task.control_timestep)

    def measurements(self) -> dict:
        """``step``, ``x``, ``x_velocity``, ``body_xyz`` after the latest reset/step."""
        return self._task.measurements()

    def get_state(self) -> dict[str, np.ndarray]:
        """Everything needed to continue bit-identically (physics, counters, RNG)."""
        physics = self._physics
        m, d = physics.model.ptr, physics.data.ptr
        sig = mujoco.mjtState.mjSTATE_INTEGRATION
        phys = np.empty(mujoco.mj_stateSize(m, sig), np.float64)
        mujoco.mj_getState(m, d, phys, sig)
        kind, keys, pos, has_gauss, cached = self._random_state.get_state()
        assert kind == "MT19937"
        state = {
            "env/fingerprint": self._fingerprint(),
            "physics/state": phys,
            "physics/signature": np.array(int(sig), np.int64),
            "env/reset_next_step": np.array(self._reset_next_step, np.bool_),
            "env/hook_step_count": np.array(self._hooks._episode_step_count, np.int64),
            "rng/keys": np.asarray(keys, np.uint32).copy(),
            "rng/pos": np.array(pos, np.int64),
            "rng/has_gauss": np.array(has_gauss, np.int64),
            "rng/cached_gaussian": np.array(cached, np.float64),
        }
        state.update(self._task.get_state())
        return state

    def reseed(self, seed: int) -> None:
        """Makes the next episode exactly the one a fresh ``tasks.load(..., seed=seed)`` env
        would run first (the RNG is re-initialised and a reset is forced). Evaluation reuses
        built environments this way instead of compiling a model per episode."""
        self._random_state.seed(int(seed))
        self._reset_next_step = True

    @property
    def seed_free_episodes(self) -> bool:
        """Whether this environment's episodes draw nothing from its RNG (the task's
        ``seed_free_episodes``, and the perturbation's ``seed_free``, e.g. nav2d with or without
        its boxes): a deterministic policy then runs the same episode whatever the seed."""
        return bool(self._task.seed_free_episodes) and (
            self.perturbation is None or bool(self.perturbation.seed_free))

    @property
    def level_settable(self) -> bool:
        """Whether ``set_level`` works here (a force, motor or obstacle perturbation)."""
        return self.perturbation is not None and self.perturbation.level_settable

    def set_level(self, level: float) -> None:
        """Moves the environment to another level of its perturbation without rebuilding it:
        after ``set_level(L)`` and ``reseed(s)`` the next episode is exactly the first episode
        of a fresh ``tasks.load(task, perturbation=..., level=L, seed=s, <same options>)``
        (a reset is forced). ValueError for a level outside the grid's range, an environment
        without a perturbation, or a perturbation whose level shapes the model (wall)."""
        if self.perturbation is None:
            raise ValueError(f"this {self.task_name} environment has no perturbation, so it has "
                             "no level to set")
        level = _perturbations.check_level(self._task.spec, self.perturbation.name, level,
                                           _perturbations.robot_kind(self._task))
        self.perturbation.set_level(self._physics, level)
        self._reset_next_step = True

    def _fingerprint(self) -> np.ndarray:
        """Which environment a state belongs to: task/perturbation name and model sizes."""
        m = self._physics.model.ptr
        pert = self.perturbation.name if self.perturbation is not None else ""
        robot = _perturbations.robot_kind(self._task)
        # (the dm robots' fingerprint predates the robot option: it stays as it was)
        suffix = "" if robot == "dm" else f"/{robot}"
        code = zlib.crc32(f"{self.task_name}/{pert}{suffix}".encode())
        return np.array([code, m.nq, m.nv, m.nu, m.na, m.nbody, m.ngeom], np.int64)

    def set_state(self, state: dict) -> None:
        """Restores ``get_state()`` output (into this or a freshly loaded identical env)."""
        mine = self._fingerprint()
        theirs = np.asarray(state.get("env/fingerprint", ()), np.int64)
        if theirs.shape != mine.shape or not np.array_equal(theirs, mine):
            pert = self.perturbation.name if self.perturbation is not None else None
            raise ValueError(
                "this state does not fit this environment (it was saved from another task, "
                f"perturbation or model); this is {self.task_name!r} with perturbation {pert!r}")
        physics = self._physics
        m, d = physics.model.ptr, physics.data.ptr
        sig = int(state["physics/signature"])
        phys = np.asarray(state["physics/state"], np.float64)
        if phys.shape != (mujoco.mj_stateSize(m, sig),):
            raise ValueError(
                f"physics state of shape {phys.shape} does not fit this environment "
                f"({self.task_name}, expects {(mujoco.mj_stateSize(m, sig),)})")
        mujoco.mj_setState(m, d, phys, sig)
        # Recompute the derived quantities (positions, contacts, ...) that the legacy step keeps
        # in sync with qpos/qvel; none of them is an input of the next step.
        mujoco.mj_forward(m, d)
        self._random_state.set_state((
            "MT19937", np.asarray(state["rng/keys"], np.uint32), int(state["rng/pos"]),
            int(state["rng/has_gauss"]), float(state["rng/cached_gaussian"])))
        self._reset_next_step = bool(state["env/reset_next_step"])
        self._hooks._episode_step_count = int(state["env/hook_step_count"])
        self._task.set_state(state)


class ComposerEnvironment(_Extras, composer.Environment):
    """composer.Environment with the interface extras (``tasks.load(backend='composer')``)."""

    backend = "composer"

    def __init__(self, task, *, task_name: str, perturbation=None, random_state=None):
        super().__init__(
            task,
            time_limit=float("inf"),  # the task counts steps (exactly max_episode_steps)
            random_state=random_state,
            raise_exception_on_physics_error=True,
            strip_singleton_obs_buffer_dim=True,
            recompile_mjcf_every_episode=False,
        )
        self._init_extras(task_name, perturbation)


class FastEnvironment(ComposerEnvironment):
    """The default backend: composer's model, hooks and reset; a thin step (see module doc)."""

    backend = "fast"

    def __init__(self, task, *, task_name: str, perturbation=None, random_state=None):
        super().__init__(task, task_name=task_name, perturbation=perturbation,
                         random_state=random_state)
        self._setup_fast_path()

    def _setup_fast_path(self):
        spec = self.observation_spec()
        fns = self._task.observation_functions()
        if list(spec) != list(fns):
            raise ValueError(
                f"FastEnvironment reads the observations {sorted(fns)} but the enabled "
                f"observables are {sorted(spec)}; use backend='composer'")
        for name, obs in self._task.observables.items():
            if obs.enabled and (obs.corruptor is not None or obs.aggregator is not None
                                or obs.delay or (obs.buffer_size or 1) != 1
                                or (obs.update_interval or 1) != 1):
                raise ValueError(
                    f"observable {name} has a corruptor/aggregator/delay/buffer: "
                    "use backend='composer'")
        self._obs_items = tuple(fns.items())
        self._refresh_physics_handles()

    def _refresh_physics_handles(self):
        physics = self._physics
        self._m = physics.model.ptr
        self._d = physics.data.ptr
        self._opt = self._m.opt
        self._warning_counts = physics.data.warning.number  # a live view, like Physics uses
        self._rk4 = self._m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
        self._substep_hooks = self._has_substep_hooks()

    def _recompile_physics_and_update_observables(self):
        super()._recompile_physics_and_update_observables()
        if hasattr(self, "_obs_items"):
            self._refresh_physics_handles()

    def add_extra_hook(self, hook_name, hook_callable):
        super().add_extra_hook(hook_name, hook_callable)
        if hasattr(self, "_obs_items"):
            self._substep_hooks = self._has_substep_hooks()

    def _has_substep_hooks(self) -> bool:
        hooks = self._hooks
        task = self._task
        for name in ("before_substep", "after_substep"):
            if not composer_environment._callable_is_trivial(getattr(task, name)):
                return True
            h = getattr(hooks, "_" + name)
            if h.entity_hooks or h.extra_hooks:
                return True
        return False

    def _reset_attempt(self):
        """composer's reset without the observation Updater (the fast step does not use it)."""
        if self._recompile_mjcf_every_episode or self._mjcf_never_compiled:
            return super()._reset_attempt()  # (not reached: compiled once, see module doc)
        if self._fixed_initial_state:
            self._random_state.set_state(self._fixed_random_state)
        # Physics.reset_context() with direct calls: mj_resetData, forward without actuation
        # (a PhysicsError here is ignored, as there), the hooks, forward without actuation.
        mujoco.mj_resetData(self._m, self._d)
        self._forward_without_actuation(raise_errors=False)
        self._hooks.initialize_episode(self._physics_proxy, self._random_state)
        self._forward_without_actuation(raise_errors=True)
        self._reset_next_step = False
        return dm_env.TimeStep(_FIRST, None, None, self._observation())

    def _forward_without_actuation(self, raise_errors: bool):
        m, d, opt = self._m, self._d, self._opt
        old = opt.disableflags
        opt.disableflags = old | _DISABLE_ACTUATION
        counts = self._warning_counts
        before = counts.tobytes()
        try:
            mujoco.mj_forward(m, d)
        finally:
            opt.disableflags = old
        self._physics._dirty = False  # what mjcf.Physics.forward does
        if raise_errors and counts.tobytes() != before:
            self._raise_physics_error(before)

    def _raise_physics_error(self, before: bytes):
        counts = self._warning_counts
        new = counts > np.frombuffer(before, counts.dtype)
        names = np.compress(new, list(mujoco.mjtWarning.__members__))
        raise control.PhysicsError(
            f"Physics state is invalid. Warning(s) raised: {', '.join(names)}")

    def _observation(self):
        physics = self._physics_proxy
        obs = collections.OrderedDict()
        for key, fn in self._obs_items:
            obs[key] = fn(physics)
        return obs

    def step(self, action):
        if self._reset_next_step:
            self._reset_next_step = False
            return self.reset()
        physics = self._physics_proxy
        random_state = self._random_state
        hooks = self._hooks
        hooks.before_step(physics, action, random_state)
        divergent = False
        if self._substep_hooks:
            try:
                for _ in range(self._n_sub_steps):
                    hooks.before_substep(physics, action, random_state)
                    self._physics.step()
                    hooks.after_substep(physics, random_state)
            except control.PhysicsError:
                if self._raise_exception_on_physics_error:
                    raise
                divergent = True
        else:
            divergent = self._physics_step()
        hooks.after_step(physics, random_state)
        task = self._task
        if not divergent:
            reward = task.get_reward(physics)
            discount = task.get_discount(physics)
            terminating = (task.should_terminate_episode(physics)
                           or self._d.time >= self._time_limit)
        else:
            reward, discount, terminating = 0.0, 0.0, True
        obs = self._observation()
        if terminating:
            self._reset_next_step = True
            return dm_env.TimeStep(_LAST, reward, discount, obs)
        return dm_env.TimeStep(_MID, reward, discount, obs)

    def _physics_step(self) -> bool:
        """n substeps with Physics.step's legacy call sequence and warning check.

        Returns True if the physics diverged and errors are not raised (composer semantics).
        """
        m, d, n = self._m, self._d, self._n_sub_steps
        counts = self._warning_counts
        before = counts.tobytes()  # (cheaper than Physics.check_invalid_state's copyto/any)
        if self._rk4:
            mujoco.mj_step(m, d, n)
        else:
            mujoco.mj_step2(m, d)
            if n > 1:
                mujoco.mj_step(m, d, n - 1)
        mujoco.mj_step1(m, d)
        if counts.tobytes() != before:  # counters only grow: changed == a new warning
            if self._raise_exception_on_physics_error:
                self._raise_physics_error(before)
            return True
        return False
