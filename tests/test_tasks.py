"""Behaviour of the composer task suite (tasks/): physics, perturbations, dm_env semantics."""

from __future__ import annotations

import json
import math
import os

os.environ.setdefault("MUJOCO_GL", "disable")

import dm_env  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from dm_control import suite  # noqa: E402
from timesteps import assert_same_timesteps, random_actions, rollout  # noqa: E402

import tasks  # noqa: E402
from tasks import perturbations  # noqa: E402

LOCOMOTION = ("cheetah_goal", "walker_velocity", "hopper_velocity")


def load(name, **kw):
    """``tasks.load`` on the dm robots, which this file tests against dm_control.suite (the
    default robot of the locomotion tasks is Gym's: tests/test_gym_robots.py)."""
    if name in LOCOMOTION:
        kw.setdefault("robot", "dm")
    return tasks.load(name, **kw)


def levels(name, perturbation, robot="dm"):
    """``tasks.levels`` on the dm robots (see ``load``)."""
    return tasks.levels(name, perturbation, robot if name in LOCOMOTION else None)


def rootx(env):
    robot = env.task.robot
    return int(env.physics.bind(robot.joint(robot.spec.root_x)).dofadr)


# ------------------------------------------------------------------------------------------
# Registry and errors
# ------------------------------------------------------------------------------------------


def test_registry_names_and_level_grids():
    assert tasks.TASKS == ("nav2d", "cheetah_goal", "walker_velocity", "hopper_velocity")
    assert tasks.PERTURBATIONS["nav2d"] == ("barrier", "wall")
    for name in LOCOMOTION:
        assert tasks.PERTURBATIONS[name] == ("obstacle", "force", "motor")
    g = levels("cheetah_goal", "obstacle")
    assert len(g) == 12 and g[0] == 0.0 and g[-1] == 0.55
    g = levels("walker_velocity", "obstacle")
    assert len(g) == 24 and g[0] == 0.0 and g[-1] == 0.575
    # the hopper's: the paper's grid times the dm/Gym size ratio (test_hopper_obstacle_grid_...)
    np.testing.assert_allclose(levels("hopper_velocity", "obstacle"),
                               0.697 * np.arange(24) * 0.025, atol=1e-6)
    # without a robot: the task's default robot, the preset's (Gym's: the paper's heights)
    np.testing.assert_allclose(tasks.levels("hopper_velocity", "obstacle"),
                               np.arange(24) * 0.025, atol=1e-9)
    for name in ("walker_velocity", "hopper_velocity"):
        np.testing.assert_array_equal(levels(name, "force"), np.arange(10, 191, 10))
    np.testing.assert_array_equal(levels("cheetah_goal", "force"),
                                  np.arange(100, 1901, 100))
    for name in LOCOMOTION:
        np.testing.assert_array_equal(levels(name, "motor"), np.arange(10, 101, 10))
    g = levels("nav2d", "wall")
    assert g[0] == 0.0 and g[-1] == 3.0
    g[0] = 99  # a copy: the registry's grid is not modified
    assert levels("nav2d", "wall")[0] == 0.0


@pytest.mark.parametrize("kwargs, match", [
    (dict(name="ant"), "valid tasks: nav2d, cheetah_goal"),
    (dict(name="nav2d", perturbation="force"), "valid perturbations: barrier, wall"),
    (dict(name="cheetah_goal", perturbation="wall"), "obstacle, force, motor"),
    (dict(name="cheetah_goal", perturbation="force", level=2000.0), r"\[100, 1900\]"),
    (dict(name="cheetah_goal", perturbation="force", level=0.0), r"\[100, 1900\]"),
    (dict(name="walker_velocity", perturbation="obstacle", level=-0.1), r"\[0, 0.575\]"),
    (dict(name="nav2d", perturbation="wall", level=float("nan")), r"\[0, 3\]"),
    (dict(name="nav2d", level=1.0), "without a perturbation; choose one of barrier, wall"),
    (dict(name="nav2d", colour="red"), "valid options: backend"),
    (dict(name="cheetah_goal", perturbation="motor", level=10, mode="pulse"),
     "valid options: backend"),
    (dict(name="cheetah_goal", perturbation="force", level=100, mode="x"), "pulse"),
    (dict(name="nav2d", perturbation="wall", level=1, layout="zigzag"), "center"),
    (dict(name="nav2d", backend="gpu"), "valid backends: fast, composer"),
    (dict(name="hopper_velocity", perturbation="force", level=10, scale="big"), "finite"),
    (dict(name="cheetah_goal", perturbation="force", level=100, scale=-1.0), "positive"),
    (dict(name="cheetah_goal", perturbation="force", level=100, scale=0.0), "positive"),
])
def test_load_errors_name_valid_choices(kwargs, match):
    name = kwargs.pop("name")
    with pytest.raises(ValueError, match=match):
        load(name, **kwargs)


def test_options_and_force_scale_override():
    assert tasks.options("nav2d") == {"backend": "fast"}
    assert tasks.options("cheetah_goal", "force") == {"backend": "fast", "robot": "gym",
                                                       "mode": "pulse", "scale": None}
    assert tasks.options("nav2d", "wall") == {"backend": "fast", "layout": "center"}
    env = load("walker_velocity", perturbation="force", level=100, scale=1.0, seed=0)
    assert env.perturbation.force == -100.0 and env.perturbation.describe()["scale"] == 1.0


def test_levels_errors():
    with pytest.raises(ValueError, match="valid tasks"):
        levels("ant", "force")
    with pytest.raises(ValueError, match="valid perturbations: obstacle, force, motor"):
        levels("hopper_velocity", "wall")


def test_specs_own_the_task_facts():
    with pytest.raises(ValueError, match="valid tasks: nav2d, cheetah_goal"):
        tasks.spec("ant")
    assert tuple(tasks.SPECS) == tasks.TASKS
    for name in tasks.TASKS:
        spec = tasks.spec(name)
        assert spec.name == name and spec.perturbations == tasks.PERTURBATIONS[name]
        assert load(name).max_episode_steps == spec.episode_steps
        for kind in spec.robot_kinds:
            env = load(name, **({"robot": kind} if spec.robot_option else {}))
            assert env.task.robot.spec is spec.robot(kind) and env.task.spec is spec
    nav2d = tasks.spec("nav2d")
    assert nav2d.planar and nav2d.extent == (-1.0, 4.5, -1.0, 4.5)
    assert not nav2d.robot_option and nav2d.robot().adversary.axes == ("x", "y")
    for name in LOCOMOTION:
        spec = tasks.spec(name)
        assert not spec.planar and spec.extent is None and spec.robot_kinds == ("dm", "gym")
    # one robot spec serves every task on that robot (facts are not keyed by task)
    assert tasks.spec("hopper_velocity").robot("gym") is tasks.GYM_ROBOTS["hopper"]
    assert tasks.spec("walker_velocity").robot("dm").force.joint == "right_knee"


def test_a_missing_fact_is_refused_when_the_spec_is_built():
    from tasks import specs

    walker = tasks.spec("walker_velocity")
    kw = dict(name="walker_velocity", task_class=tasks.WalkerVelocity, episode_steps=200,
              robots=dict(walker.robots), levels=dict(walker.levels), obstacle=walker.obstacle)
    specs.TaskSpec(**kw)
    no_force = {"dm": tasks.RobotFacts(name="walker", adversary=tasks.POINT.adversary)}
    with pytest.raises(ValueError, match="force perturbation needs the 'dm' robot's 'force'"):
        specs.TaskSpec(**{**kw, "robots": no_force})
    with pytest.raises(ValueError, match="obstacle perturbation needs the task's 'obstacle'"):
        specs.TaskSpec(**{**kw, "obstacle": None})
    with pytest.raises(ValueError, match="obstacle.size_scale lacks robot kind"):
        specs.TaskSpec(**{**kw, "obstacle": specs.ObstacleAnchor(2.5, {"dm": 1.0})})
    with pytest.raises(ValueError, match="unknown perturbation 'wind'"):
        specs.TaskSpec(**{**kw, "levels": {"wind": (1.0,)}})
    with pytest.raises(ValueError, match="episode_steps"):
        specs.TaskSpec(**{**kw, "episode_steps": 0})
    with pytest.raises(ValueError, match="named 'walker_velocity'"):
        specs.TaskSpec(**{**kw, "name": "walker_run"})
    with pytest.raises(ValueError, match="planar task needs extent"):
        specs.TaskSpec(**{**kw, "planar": True})
    with pytest.raises(ValueError, match="adversary must be an AdversarySpec"):
        tasks.RobotFacts(name="walker", adversary=None)
    with pytest.raises(ValueError, match="sign"):
        tasks.ForceCalibration("knee", 2.0, 1.0, "leg_joint (dof 4)")


@pytest.mark.parametrize("backend", tasks.BACKENDS)
def test_bad_actions_raise_before_physics_steps(backend):
    env = load("walker_velocity", seed=0, backend=backend)
    env.reset()
    env.step(np.zeros(6))
    before = env.get_state()
    bad = [np.zeros(5), np.zeros((1, 6)), np.array([0, 0, np.nan, 0, 0, 0]),
           np.array([0, np.inf, 0, 0, 0, 0])]
    for action in bad:
        with pytest.raises(ValueError, match=r"shape \(6,\)|finite"):
            env.step(action)
    after = env.get_state()
    np.testing.assert_array_equal(before["physics/state"], after["physics/state"])
    assert env.measurements()["step"] == 1
    env.step([0.0] * 6)  # lists are accepted
    assert env.measurements()["step"] == 2


# ------------------------------------------------------------------------------------------
# Physics: parity with dm_control.suite, timesteps, observations
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name, domain, suite_task, tol", [
    ("cheetah_goal", "cheetah", "run", 1e-9),
    ("walker_velocity", "walker", "walk", 1e-9),
    ("hopper_velocity", "hopper", "hop", 1e-9),
])
def test_physics_parity_with_suite(name, domain, suite_task, tol):
    env = load(name, seed=0)
    env.reset()
    physics = env.physics
    robot = env.task.robot
    sp = suite.load(domain, suite_task).physics
    assert env.action_spec().name.split("\t") == [
        f"{robot.spec.name}/{sp.model.id2name(i, 'actuator')}" for i in range(sp.model.nu)]
    assert sp.model.opt.timestep == physics.model.opt.timestep
    ours_q = [int(physics.bind(j).qposadr) for j in robot.joints]
    ours_v = [int(physics.bind(j).dofadr) for j in robot.joints]
    sid = [sp.model.name2id(j.name, "joint") for j in robot.joints]
    suite_q = [int(sp.model.jnt_qposadr[i]) for i in sid]
    suite_v = [int(sp.model.jnt_dofadr[i]) for i in sid]
    with sp.reset_context():
        sp.data.qpos[suite_q] = physics.data.qpos[ours_q]
        sp.data.qvel[suite_v] = physics.data.qvel[ours_v]
    n = robot.spec.substeps
    worst = 0.0
    for a in random_actions(env, 60, seed=1):
        ts = env.step(a)
        sp.set_control(a)
        for _ in range(n):
            sp.step()
        worst = max(worst,
                    np.max(np.abs(physics.data.qpos[ours_q] - sp.data.qpos[suite_q])),
                    np.max(np.abs(physics.data.qvel[ours_v] - sp.data.qvel[suite_v])))
        if ts.last():
            break
    assert worst < tol


@pytest.mark.parametrize("name, control_dt, physics_dt, substeps, steps", [
    ("nav2d", 0.1, 0.02, 5, 100),
    ("cheetah_goal", 0.05, 0.01, 5, 500),
    ("walker_velocity", 0.01, 0.0025, 4, 200),
    ("hopper_velocity", 0.01, 0.005, 2, 200),
])
@pytest.mark.parametrize("backend", tasks.BACKENDS)
def test_timesteps_and_extra_attributes(name, control_dt, physics_dt, substeps, steps, backend):
    env = load(name, seed=0, backend=backend)
    assert env.task_name == name
    assert isinstance(env.control_timestep, float) and env.control_timestep == control_dt
    assert env.control_timestep() == control_dt  # composer's method form still works
    assert env.physics.model.opt.timestep == pytest.approx(physics_dt, abs=1e-15)
    assert env._n_sub_steps == substeps
    assert env.max_episode_steps == steps
    assert env.perturbation is None
    assert isinstance(env.physics.model.ptr, mujoco.MjModel)
    assert isinstance(env.physics.data.ptr, mujoco.MjData)


@pytest.mark.parametrize("name, shapes", [
    ("nav2d", {"point/position": (2,)}),
    ("cheetah_goal", {"cheetah/qpos": (8,), "cheetah/qvel": (9,)}),
    ("walker_velocity", {"walker/qpos": (8,), "walker/qvel": (9,)}),
    ("hopper_velocity", {"hopper/qpos": (6,), "hopper/qvel": (7,)}),
])
def test_observations_are_1d_float64_without_root_x(name, shapes):
    env = load(name, seed=0)
    spec = env.observation_spec()
    assert {k: v.shape for k, v in spec.items()} == shapes
    ts = env.reset()
    assert type(ts.observation).__name__ == "OrderedDict" and list(ts.observation) == list(shapes)
    for k, v in ts.observation.items():
        assert v.dtype == np.float64 and v.shape == shapes[k]
    physics = env.physics
    if name == "nav2d":
        np.testing.assert_array_equal(ts.observation["point/position"], [0.0, 0.0])
        return
    robot = env.task.robot
    # qpos = every joint but the root x slide; moving x does not change the observation
    prefix = robot.spec.name
    x_adr = int(physics.bind(robot.joint("rootx")).qposadr)
    others = [int(physics.bind(j).qposadr) for j in robot.joints if j.name != "rootx"]
    np.testing.assert_array_equal(ts.observation[f"{prefix}/qpos"], physics.data.qpos[others])
    physics.data.qpos[x_adr] += 5.0
    np.testing.assert_array_equal(env.task.observation_functions()[f"{prefix}/qpos"](physics),
                                  ts.observation[f"{prefix}/qpos"])


def test_walker_and_hopper_velocities_are_clipped_at_10():
    env = load("walker_velocity", seed=0)
    env.reset()
    env.physics.data.qvel[3] = 25.0
    env.physics.data.qvel[4] = -30.0
    v = env.task.observation_functions()["walker/qvel"](env.physics)
    assert v.max() == 10.0 and v.min() == -10.0


def test_nav2d_displacement_per_step_is_the_action():
    env = load("nav2d", seed=0)
    ts = env.reset()
    rng = np.random.RandomState(0)
    worst = 0.0
    for _ in range(60):
        p = ts.observation["point/position"]
        a = rng.uniform(-1, 1, 2)
        if np.any(np.abs(p + a) > 3.7):  # stay clear of the +-4 bounds
            a = -np.sign(p) * np.abs(a)
        ts = env.step(a)
        assert not ts.last()  # random walk never gets within 0.5 of the goal here
        worst = max(worst, np.max(np.abs(ts.observation["point/position"] - p - a)
                                  / np.maximum(np.abs(a), 1e-3)))
    assert worst < 0.05  # the dead-beat servo gives ~1e-12 in practice
    # the arena bounds: pushing outwards stops at 4 (joint limit, within a few mm)
    for _ in range(10):
        ts = env.step(np.array([1.0, -1.0]))
    np.testing.assert_allclose(ts.observation["point/position"], [4.0, -4.0], atol=0.01)


# ------------------------------------------------------------------------------------------
# dm_env semantics, seeds, measurements
# ------------------------------------------------------------------------------------------


def check_against_specs(env, ts):
    spec = env.observation_spec()
    assert list(ts.observation) == list(spec)
    for k, v in ts.observation.items():
        spec[k].validate(v)
    if ts.first():
        assert ts.reward is None and ts.discount is None
    else:
        env.reward_spec().validate(np.asarray(ts.reward))
        env.discount_spec().validate(np.asarray(ts.discount))
        assert isinstance(ts.reward, float) and ts.discount in (0.0, 1.0)


@pytest.mark.parametrize("name", tasks.TASKS)
@pytest.mark.parametrize("backend", tasks.BACKENDS)
def test_dm_env_semantics_random_actions(name, backend):
    env = load(name, seed=0, backend=backend)
    ts = env.reset()
    check_against_specs(env, ts)
    prev = ts
    steps_in_episode = 0
    for a in random_actions(env, 250):
        ts = env.step(a)
        check_against_specs(env, ts)
        if prev.last():
            assert ts.first()
            steps_in_episode = 0
        else:
            assert not ts.first()
            steps_in_episode += 1
            assert env.measurements()["step"] == steps_in_episode
            if ts.mid():
                assert ts.discount == 1.0
            elif steps_in_episode < env.max_episode_steps:
                assert ts.discount == 0.0 and env.task.terminated  # true termination
            else:
                assert steps_in_episode == env.max_episode_steps
        assert steps_in_episode <= env.max_episode_steps
        prev = ts


@pytest.mark.parametrize("name, steps", [("cheetah_goal", 500), ("nav2d", 100)])
def test_time_limit_is_exactly_n_steps_with_discount_1(name, steps):
    env = load(name, seed=0)
    env.reset()
    zero = np.zeros(env.action_spec().shape)
    for i in range(1, steps + 1):
        ts = env.step(zero)
        assert ts.last() == (i == steps), i
    assert ts.discount == 1.0 and not env.task.terminated
    ts = env.step(zero)
    assert ts.first() and env.measurements()["step"] == 0


def test_true_terminations_have_discount_0():
    # walker: falls under zero control (torso below 0.8 m)
    env = load("walker_velocity", seed=0)
    ts = env.reset()
    while not ts.last():
        ts = env.step(np.zeros(6))
    assert env.measurements()["step"] < 200 and ts.discount == 0.0
    assert env.physics.named.data.xpos["walker/torso", "z"] < 0.8
    # cheetah: pushed into the goal region |x - 3| < 0.5
    env = load("cheetah_goal", seed=0)
    ts = env.reset()
    while not ts.last():
        env.physics.data.qfrc_applied[rootx(env)] = 150.0
        ts = env.step(np.zeros(6))
    m = env.measurements()
    assert m["step"] < 500 and ts.discount == 0.0 and abs(m["x"] - 3.0) < 0.5
    assert ts.reward == pytest.approx(-abs(m["x"] - 3.0), abs=0)
    # nav2d: a straight-line controller reaches the goal in 4 steps
    env = load("nav2d", seed=0)
    ts = env.reset()
    while not ts.last():
        ts = env.step(np.clip(env.task.goal - ts.observation["point/position"], -1, 1))
    assert env.measurements()["step"] == 4 and ts.discount == 0.0
    assert ts.reward == pytest.approx(0.0, abs=1e-9)


def test_healthy_thresholds_on_dm_models():
    for name in ("walker_velocity", "hopper_velocity"):
        env = load(name, seed=0)
        env.reset()
        assert env.task.healthy()  # standing at reset
        env.physics.data.ctrl[:] = 0.0
        env.physics.step(int(round(3.0 / env.physics.timestep())))  # 3 s: lying on the floor
        assert not env.task.healthy()
    # hopper: the official state bound (finite, |qpos[2:]|, |qvel| < 100)
    env = load("hopper_velocity", seed=0)
    env.reset()
    qvel = env.physics.data.qvel
    for value, healthy in ((99.0, True), (101.0, False), (np.nan, False), (-np.inf, False)):
        qvel[4] = value
        assert env.task.healthy() == healthy, value


def test_velocity_reward_and_measurements():
    env = load("walker_velocity", perturbation="motor", level=10, seed=0)
    env.reset()
    m = env.measurements()
    assert m["step"] == 0 and m["x_velocity"] == 0.0 and m["body_xyz"].shape == (3,)
    for a in random_actions(env, 14, seed=3):
        x0 = env.measurements()["x"]
        ts = env.step(a)
        if ts.last():
            break
        m = env.measurements()
        v = (m["x"] - x0) / 0.01
        assert m["x_velocity"] == pytest.approx(v, rel=1e-12)
        ctrl = env.physics.data.ctrl  # the applied control: motor-zeroed entries included
        expected = min(v, 5.0) + 1.0 - 1e-3 * float(ctrl @ ctrl)
        assert ts.reward == pytest.approx(expected, rel=1e-12)
        np.testing.assert_array_equal(m["body_xyz"],
                                      env.physics.named.data.xpos["walker/torso"])


@pytest.mark.parametrize("name", tasks.TASKS)
def test_same_seed_same_episode(name):
    actions = None
    runs = []
    for seed in (7, 7, 8):
        env = load(name, seed=seed)
        if actions is None:
            actions = random_actions(env, 120)
        runs.append(rollout(env, actions))
    assert_same_timesteps(runs[0], runs[1])
    if name != "nav2d":  # nav2d starts at (0, 0) deterministically, like the official task
        key = next(iter(runs[0][0].observation))
        assert not np.array_equal(runs[0][0].observation[key], runs[2][0].observation[key])


# ------------------------------------------------------------------------------------------
# Fast backend == composer backend; state save/restore
# ------------------------------------------------------------------------------------------

BACKEND_CASES = [
    ("nav2d", None, 0.0, {}),
    ("nav2d", "wall", 1.5, {"layout": "center"}),
    ("nav2d", "wall", 2.0, {"layout": "offset"}),
    ("nav2d", "wall", 1.0, {"layout": "u"}),
    ("cheetah_goal", None, 0.0, {}),
    ("cheetah_goal", "obstacle", 0.3, {}),
    ("cheetah_goal", "force", 1000.0, {}),
    ("cheetah_goal", "force", 500.0, {"mode": "sustained"}),
    ("cheetah_goal", "motor", 30.0, {}),
    ("walker_velocity", None, 0.0, {}),
    ("walker_velocity", "obstacle", 0.2, {}),
    ("walker_velocity", "force", 100.0, {}),
    ("walker_velocity", "motor", 40.0, {}),
    ("hopper_velocity", None, 0.0, {}),
    ("hopper_velocity", "obstacle", 0.1, {}),
    ("hopper_velocity", "force", 150.0, {"mode": "sustained"}),
    ("hopper_velocity", "motor", 20.0, {}),
]


@pytest.mark.parametrize("name, perturbation, level, opts", BACKEND_CASES)
def test_fast_backend_equals_composer_backend(name, perturbation, level, opts):
    runs = []
    for backend in ("fast", "composer"):
        env = load(name, perturbation=perturbation, level=level, seed=5, backend=backend,
                         **opts)
        assert env.backend == backend
        if backend == "fast":
            assert isinstance(env, tasks.FastEnvironment) and not env._substep_hooks
        actions = random_actions(env, 260, seed=2)
        runs.append((rollout(env, actions), env.measurements(), env.get_state()))
    assert_same_timesteps(runs[0][0], runs[1][0])
    assert sum(ts.first() for ts in runs[0][0]) >= 2 or name == "cheetah_goal"  # resets seen
    (m0, m1), (s0, s1) = (runs[0][1], runs[1][1]), (runs[0][2], runs[1][2])
    assert m0.keys() == m1.keys()
    for k in m0:
        np.testing.assert_array_equal(m0[k], m1[k])
    for k in s0:
        np.testing.assert_array_equal(s0[k], s1[k])


def test_fast_backend_runs_substep_hooks_like_composer():
    runs = []
    for backend in ("fast", "composer"):
        env = load("cheetah_goal", seed=1, backend=backend)
        calls = []

        def kick(physics, action, random_state, calls=calls):
            calls.append(physics.data.time)
            physics.data.qfrc_applied[0] = 20.0 * math.sin(len(calls))

        env.add_extra_hook("before_substep", kick)
        if backend == "fast":
            assert env._substep_hooks
        runs.append((rollout(env, random_actions(env, 30)), calls))
    assert_same_timesteps(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1] and len(runs[0][1]) == 30 * 5


@pytest.mark.parametrize("name, perturbation, level, opts", [
    ("cheetah_goal", "force", 500.0, {"mode": "sustained"}),
    ("walker_velocity", "motor", 30.0, {}),
    ("hopper_velocity", None, 0.0, {}),
    ("nav2d", "wall", 2.0, {"layout": "u"}),
])
@pytest.mark.parametrize("backend", tasks.BACKENDS)
def test_get_state_set_state_continues_bit_identically(name, perturbation, level, opts, backend):
    def make(seed):
        return load(name, perturbation=perturbation, level=level, seed=seed,
                          backend=backend, **opts)

    env = make(3)
    actions = random_actions(env, env.max_episode_steps + 60, seed=4)
    env.reset()
    for a in actions[:23]:  # mid-episode
        env.step(a)
    state = env.get_state()
    assert all(isinstance(v, np.ndarray) for v in state.values())
    reference = [env.step(a) for a in actions[23:]]
    assert sum(ts.first() for ts in reference) >= 1  # the comparison spans a reset (RNG state)
    fresh = make(99)  # a different seed: everything must come from the state
    fresh.set_state(state)
    assert_same_timesteps(reference, [fresh.step(a) for a in actions[23:]])
    # and restoring into the same env rewinds it
    env.set_state(state)
    assert_same_timesteps(reference[:50], [env.step(a) for a in actions[23:73]])


def test_set_state_rejects_a_foreign_state():
    state = load("cheetah_goal", seed=0).get_state()
    with pytest.raises(ValueError, match="does not fit"):
        load("walker_velocity", seed=0).set_state(state)


def test_physics_is_compiled_once():
    env = load("cheetah_goal", perturbation="obstacle", level=0.2, seed=0)
    physics = env.physics
    ptr = physics.data.ptr
    zero = np.zeros(6)
    for _ in range(3):
        env.reset()
        env.step(zero)
    assert env.physics.data.ptr is ptr and physics.data.ptr is ptr  # handle stays valid


# ------------------------------------------------------------------------------------------
# Perturbations
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name, level", [("cheetah_goal", 1000.0), ("walker_velocity", 100.0),
                                         ("hopper_velocity", 50.0)])
def test_force_window_pulse_and_sustained(name, level):
    base = load(name, seed=0)
    actions = random_actions(base, 40, seed=1) * 0.1
    ref = rollout(base, actions)
    key = list(ref[0].observation)[0]
    cal = tasks.spec(name).robot("dm").force
    runs = {}
    for mode in ("pulse", "sustained"):
        env = load(name, perturbation="force", level=level, mode=mode, seed=0)
        hook = env.perturbation
        assert hook.force == cal.sign * cal.scale * level
        assert hook.joint_name == f"{env.task.robot.spec.name}/{cal.joint}"
        dof = int(env.physics.bind(env.task.robot.joint(cal.joint)).dofadr)
        out = [env.reset()]
        for step, a in enumerate(actions, start=1):
            out.append(env.step(a))
            active = 10 <= step <= (15 if mode == "pulse" else math.inf)
            assert hook.is_active(step) == active
            expected = np.zeros(env.physics.model.nv)
            expected[dof] = hook.force if active else 0.0
            np.testing.assert_array_equal(env.physics.data.qfrc_applied, expected)
            same = np.array_equal(out[step].observation[key], ref[step].observation[key])
            assert same == (step < 10), (mode, step)
            if out[-1].last() or ref[step].last():  # (a pushed hopper may fall)
                break
        assert len(out) > 18
        runs[mode] = out
    for step in range(1, min(map(len, runs.values()))):  # pulse and sustained part after 15
        same = np.array_equal(runs["pulse"][step].observation[key],
                              runs["sustained"][step].observation[key])
        assert same == (step <= 15), step
    if name == "hopper_velocity":  # dm knee axis is flipped: the push must bend it (+)
        assert cal.joint == "knee" and hook.force > 0


def test_force_joints_are_named_not_indexed():
    env = load("hopper_velocity", perturbation="force", level=10, seed=0)
    d = env.perturbation.describe()
    assert d["joint"] == "hopper/knee" and d["dof"] == 5  # dm hopper dof 4 is the hip
    json.dumps(d)


@pytest.mark.parametrize("name, level", [("cheetah_goal", 20.0), ("walker_velocity", 10.0),
                                         ("hopper_velocity", 30.0)])
def test_motor_failure_zeroes_exactly_those_ctrl_entries_in_window(name, level):
    env = load(name, perturbation="motor", level=level, seed=0)
    idx = tasks.spec(name).robot("dm").motor_failure
    names = env.action_spec().name.split("\t")
    index = env.perturbation.actuator_indices
    assert [names[i].split("/")[1] for i in index] == list(idx)
    if name == "cheetah_goal":
        assert index.tolist() == [0, 1, 4, 5]
    if name == "hopper_velocity":
        # the official hopper keeps only its foot motor: waist, hip, knee zeroed, ankle kept
        assert list(idx) == ["waist", "hip", "knee"] and index.tolist() == [0, 1, 2]
        assert names[3].endswith("/ankle")
    env.reset()
    last = 10 + int(level)
    for step, a in enumerate(random_actions(env, last + 5, seed=1) + 0.01, start=1):
        ts = env.step(a)
        ctrl = env.physics.data.ctrl
        if 10 <= step <= last:
            assert np.all(ctrl[index] == 0.0)
            others = np.setdiff1d(np.arange(len(a)), index)
            np.testing.assert_array_equal(ctrl[others], a[others])
        else:
            np.testing.assert_array_equal(ctrl, a)
        assert env.perturbation.is_active(step) == (10 <= step <= last)
        if ts.last():
            break


@pytest.mark.parametrize("name", LOCOMOTION)
def test_obstacle_h0_is_identical_to_no_obstacle(name):
    runs = []
    for perturbation in (None, "obstacle"):
        env = load(name, perturbation=perturbation, level=0.0, seed=2)
        runs.append(rollout(env, random_actions(env, 150, seed=2)))
    assert_same_timesteps(*runs)
    d = env.perturbation.describe()
    assert d["prop_top_z"] < 0 and d["prop_position"][0] == tasks.spec(name).obstacle.x
    json.dumps(d)


def _pushed_max_x(env, force, seconds):
    env.reset()
    physics = env.physics
    robot = env.task.robot
    dof = rootx(env)
    x_adr = int(physics.bind(robot.joint("rootx")).qposadr)
    if env.task_name != "cheetah_goal":  # start 1 m before the wall at x = 2.5
        physics.data.qpos[x_adr] = 1.5
        mujoco.mj_forward(physics.model.ptr, physics.data.ptr)
    physics.data.ctrl[:] = 0.0
    best = -np.inf
    for _ in range(int(round(seconds / physics.timestep()))):
        physics.data.qfrc_applied[dof] = force
        physics.step()
        best = max(best, robot.x())
    return best


@pytest.mark.parametrize("name, force", [("cheetah_goal", 150.0), ("walker_velocity", 300.0),
                                         ("hopper_velocity", 150.0)])
def test_tall_obstacle_blocks_a_scripted_push(name, force):
    top = float(levels(name, "obstacle")[-1])
    free = _pushed_max_x(load(name, seed=0), force, 2.0)
    blocked = _pushed_max_x(load(name, perturbation="obstacle", level=top, seed=0),
                            force, 2.0)
    wall_x = tasks.spec(name).obstacle.x
    assert free > wall_x + 3.0
    assert blocked < wall_x + 0.5


def test_obstacle_grid_top_relative_to_hip_height_matches_the_papers():
    """The dm hopper is smaller than Gym's, so its grid is scaled by the measured size ratio
    (hip above foot sole at the standing pose): its top level then sits at the same fraction of
    hip height as the paper's 0.575 m on the Gym hopper. Walker and cheetah are the same size
    (ratio within 1%), so their grids are the paper's."""
    pytest.importorskip("gymnasium")
    from tasks import calibration

    paper_top = {"cheetah_goal": 0.55, "walker_velocity": 0.575, "hopper_velocity": 0.575}
    for name in LOCOMOTION:
        sizes = calibration.robot_sizes(name)
        dm_hip, gym_hip = sizes["dm"]["hip_height"], sizes["gym"]["hip_height"]
        scale = tasks.spec(name).obstacle.size_scale["dm"]
        top = float(levels(name, "obstacle")[-1])
        assert top == pytest.approx(scale * paper_top[name], abs=1e-6)
        tolerance = 0.002 if name == "hopper_velocity" else 0.015  # walker: 1.000 vs 1.010 m
        assert top / dm_hip == pytest.approx(paper_top[name] / gym_hip, rel=tolerance)
        if name == "hopper_velocity":
            assert dm_hip == pytest.approx(0.704, abs=1e-3)
            assert gym_hip == pytest.approx(1.010, abs=1e-3)
            assert scale == pytest.approx(sizes["ratio"], abs=5e-4)
            assert paper_top[name] / dm_hip > 0.8  # unscaled, the top would be 82% of the hip
        else:
            assert scale == 1.0 and abs(sizes["ratio"] - 1.0) < 0.01


def test_obstacle_height_is_moved_without_recompiling():
    envs = {h: load("cheetah_goal", perturbation="obstacle", level=h, seed=0)
            for h in (0.0, 0.25, 0.55)}
    models = {h: e.physics.model for h, e in envs.items()}
    gid = {h: int(e.physics.bind(e.perturbation.prop.geom).element_id) for h, e in envs.items()}
    # one compiled model for every height: same geoms and sizes, only the box position differs
    for h in envs:
        assert models[h].ngeom == models[0.0].ngeom and gid[h] == gid[0.0]
        np.testing.assert_array_equal(models[h].geom_size, models[0.0].geom_size)
        top = models[h].geom_pos[gid[h], 2] + models[h].geom_size[gid[h], 2]
        assert top == pytest.approx(h if h > 0 else -0.01)
    # moving the box of a running env == building it at that height
    env = envs[0.0]
    env.perturbation.prop.set_height(env.physics, 0.55)
    a = _pushed_max_x(env, 150.0, 1.0)
    b = _pushed_max_x(envs[0.55], 150.0, 1.0)
    assert a == b


def _straight_line(env, waypoints=()):
    ts = env.reset()
    targets = [*map(np.asarray, waypoints), env.task.goal]
    for i in range(1, env.max_episode_steps + 1):
        p = ts.observation["point/position"]
        if len(targets) > 1 and np.linalg.norm(targets[0] - p) < 0.1:
            targets.pop(0)
        ts = env.step(np.clip(targets[0] - p, -1, 1))
        if ts.last():
            return i, ts
    raise AssertionError("episode did not end")


@pytest.mark.parametrize("layout", tasks.WALL_LAYOUTS)
def test_walls_block_a_straight_line_controller(layout):
    steps, ts = _straight_line(load("nav2d", seed=0))
    assert steps == 4 and ts.discount == 0.0  # no wall: straight to the goal
    steps, ts = _straight_line(load("nav2d", perturbation="wall", level=0.0,
                                          layout=layout, seed=0))
    assert steps == 4  # level 0 = no wall
    env = load("nav2d", perturbation="wall", level=2.0, layout=layout, seed=0)
    steps, ts = _straight_line(env)
    assert steps == 100 and ts.discount == 1.0  # blocked until the time limit
    p = ts.observation["point/position"]
    assert np.linalg.norm(p - env.task.goal) > 2.0
    # stopped at the wall (point radius 0.25 + half-thickness 0.1), not inside it
    m = (env.task.start + env.task.goal) / 2
    u = (env.task.goal - env.task.start) / np.linalg.norm(env.task.goal - env.task.start)
    gap = float((m - p) @ u)
    assert 0.34 < gap < 0.38
    json.dumps(env.perturbation.describe())


def test_a_detour_gets_round_a_short_wall():
    env = load("nav2d", perturbation="wall", level=1.0, layout="offset", seed=0)
    # the offset wall spans w in [-0.5, 1.5] around the midpoint: go round its -w end
    m = (env.task.start + env.task.goal) / 2
    w = np.array([1.0, -1.0]) / np.sqrt(2)
    steps, ts = _straight_line(env, waypoints=[m - 0.6 * m / np.linalg.norm(m) - 1.0 * w])
    assert ts.discount == 0.0 and steps < 20


def test_wall_layout_geometry():
    s, g = (0.0, 0.0), (3.5, 3.5)
    assert perturbations.wall_segments("center", 0.0, s, g) == []
    (c,) = perturbations.wall_segments("center", 1.0, s, g)
    np.testing.assert_allclose(np.add(c[:2], c[2:]) / 2, (1.75, 1.75))
    np.testing.assert_allclose(np.hypot(c[2] - c[0], c[3] - c[1]), 2.0)
    (o,) = perturbations.wall_segments("offset", 1.0, s, g)
    np.testing.assert_allclose(np.add(o[:2], o[2:]) / 2,
                               np.add((1.75, 1.75), 0.5 * np.array([1, -1]) / np.sqrt(2)))
    u = perturbations.wall_segments("u", 2.0, s, g)
    assert len(u) == 3
    for arm in u[1:]:  # arms run from the base ends back towards the start, length L/2
        np.testing.assert_allclose(np.hypot(arm[2] - arm[0], arm[3] - arm[1]), 1.0)
        assert np.hypot(*arm[2:]) < np.hypot(*arm[:2])


def test_perturbation_hooks_describe_and_window():
    env = load("cheetah_goal", perturbation="motor", level=50, seed=0)
    d = env.perturbation.describe()
    assert d["window"] == [10, 60] and d["actuators"] == ["bthigh", "bshin", "fshin", "ffoot"]
    json.dumps(d)
    env = load("walker_velocity", perturbation="force", level=50, mode="sustained", seed=0)
    d = env.perturbation.describe()
    assert d["window"] == [10, None] and d["force"] == pytest.approx(-30.0)
    assert d["mode"] == "sustained" and env.perturbation.level == 50.0
    json.dumps(d)
    assert isinstance(env.perturbation, tasks.Perturbation) and env.perturbation.name == "force"


def test_dm_env_step_after_last_starts_new_episode_on_both_backends():
    for backend in tasks.BACKENDS:
        env = load("nav2d", seed=0, backend=backend)
        ts = env.reset()
        while not ts.last():
            ts = env.step(np.clip(env.task.goal - ts.observation["point/position"], -1, 1))
        ts = env.step(np.zeros(2))
        assert ts.step_type == dm_env.StepType.FIRST
        np.testing.assert_array_equal(ts.observation["point/position"], [0.0, 0.0])


def test_the_default_robot_is_the_one_the_paper_preset_trains_on():
    """A library user gets the robot the committed results are on: the preset's."""
    from launchers import configs

    for name in tasks.TASKS:
        spec = tasks.spec(name)
        preset = configs.PROTOCOLS[name].robot
        assert spec.default_robot == preset, name
        if spec.robot_option:
            assert tasks.options(name)["robot"] == preset
            envs = [tasks.load(name, seed=0), tasks.load(name, seed=0, robot=preset),
                    load(name, seed=0)]  # the default, the preset's, dm's
            mass, want, other = (float(e.physics.model.body_mass.sum()) for e in envs)
            assert mass == want != other, name
