"""The Gym robots (``robot="gym"``): parity with gymnasium's own environments, and the same
dm_env, perturbation-window and determinism behaviour as the dm robots."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "disable")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from timesteps import assert_same_timesteps, random_actions, rollout  # noqa: E402

import tasks  # noqa: E402
from tasks import robots  # noqa: E402

gymnasium = pytest.importorskip("gymnasium")

LOCOMOTION = ("cheetah_goal", "walker_velocity", "hopper_velocity")
#: task -> (gymnasium id, model file, physics dt, integrator, obs sizes qpos/qvel, actuators)
GYM = {
    "cheetah_goal": ("HalfCheetah-v5", "half_cheetah.xml", 0.01, "Euler", (8, 9), 6),
    "walker_velocity": ("Walker2d-v5", "walker2d.xml", 0.002, "RK4", (8, 9), 6),
    "hopper_velocity": ("Hopper-v5", "hopper.xml", 0.002, "RK4", (5, 6), 3),
}


def load(name, **kw):
    return tasks.load(name, robot="gym", **kw)


def robot_adr(env):
    physics, robot = env.physics, env.task.robot
    return ([int(physics.bind(j).qposadr) for j in robot.joints],
            [int(physics.bind(j).dofadr) for j in robot.joints])


# ------------------------------------------------------------------------------------------
# Parity with gymnasium
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", tasks.BACKENDS)
@pytest.mark.parametrize("name", LOCOMOTION)
def test_states_match_gymnasium_over_100_control_steps(name, backend):
    """Same model file, timestep and frame skip 5, same initial state, identical actions: the
    task's states (and observations) equal gymnasium's environment's (measured: exactly)."""
    gym_id, xml, *_ = GYM[name]
    env = load(name, seed=0, backend=backend)
    env.task.healthy = lambda: True  # so that 100 steps of random actions run in one episode
    ts = env.reset()
    qa, va = robot_adr(env)
    data = env.physics.data
    peer = gymnasium.make(gym_id, xml_file=os.path.join(robots.gym_assets_dir(), xml),
                          frame_skip=5).unwrapped
    peer.reset(seed=0)
    peer.set_state(data.qpos[qa].copy(), data.qvel[va].copy())
    assert peer.dt == env.control_timestep and peer.model.opt.timestep == data.model.opt.timestep
    worst = 0.0
    for a in random_actions(env, 100, seed=1):
        ts = env.step(a)
        obs, *_ = peer.step(a)
        assert not ts.last()
        worst = max(worst, np.max(np.abs(data.qpos[qa] - peer.data.qpos)),
                    np.max(np.abs(data.qvel[va] - peer.data.qvel)))
        # gymnasium's observation is ours: qpos without x, qvel (clipped at 10: walker, hopper)
        ours = np.concatenate(list(ts.observation.values()))
        assert np.max(np.abs(ours - obs)) <= worst
    assert worst < 1e-9


@pytest.mark.parametrize("name", LOCOMOTION)
def test_model_matches_gymnasiums(name):
    gym_id, xml, dt, integrator, (nq_obs, nv_obs), nu = GYM[name]
    env = load(name, seed=0)
    m = env.physics.model
    g = mujoco.MjModel.from_xml_path(os.path.join(robots.gym_assets_dir(), xml))
    assert m.opt.timestep == dt and env._n_sub_steps == 5
    assert env.control_timestep == pytest.approx(5 * dt, abs=1e-15)
    assert m.opt.integrator == getattr(mujoco.mjtIntegrator, f"mjINT_{integrator.upper()}")
    assert m.nq == g.nq and m.nv == g.nv and m.nu == g.nu == nu
    np.testing.assert_array_equal(m.actuator_gear, g.actuator_gear)
    prefix = env.task.robot.spec.name + "/"
    for b in range(1, g.nbody):  # masses and inertias exactly (settotalmass included)
        ours = mujoco.mj_name2id(m.ptr, mujoco.mjtObj.mjOBJ_BODY,
                                 prefix + mujoco.mj_id2name(g, mujoco.mjtObj.mjOBJ_BODY, b))
        assert m.body_mass[ours] == g.body_mass[b]
        np.testing.assert_array_equal(m.body_inertia[ours], g.body_inertia[b])
    spec = env.observation_spec()
    assert {k: v.shape for k, v in spec.items()} == {prefix + "qpos": (nq_obs,),
                                                     prefix + "qvel": (nv_obs,)}
    assert env.max_episode_steps == (500 if name == "cheetah_goal" else 200)


def test_velocities_clipped_like_the_official_code():
    for name, clipped in (("walker_velocity", True), ("hopper_velocity", True),
                          ("cheetah_goal", False)):
        env = load(name, seed=0)
        env.reset()
        prefix = env.task.robot.spec.name
        env.physics.data.qvel[3] = 25.0
        v = env.task.observation_functions()[f"{prefix}/qvel"](env.physics)
        assert v.max() == (10.0 if clipped else 25.0)


def test_official_health_rules_unscaled():
    env = load("hopper_velocity", seed=0)
    env.reset()
    task, physics = env.task, env.physics
    z = int(physics.bind(task.robot.joint("rootz")).qposadr)
    assert task.healthy() and physics.data.qpos[z] == pytest.approx(1.25, abs=0.01)
    for value, healthy in ((0.71, True), (0.69, False)):  # z > 0.7 (dm hopper: 0.56)
        physics.data.qpos[z] = value
        assert task.healthy() == healthy
    physics.data.qpos[z] = 1.25
    qvel = physics.data.qvel
    for value, healthy in ((99.0, True), (101.0, False), (np.nan, False)):
        qvel[4] = value
        assert task.healthy() == healthy
    env = load("walker_velocity", seed=0)
    env.reset()
    task, physics = env.task, env.physics
    z = int(physics.bind(task.robot.joint("rootz")).qposadr)
    pitch = int(physics.bind(task.robot.joint("rooty")).qposadr)
    for zv, pv, healthy in ((0.81, 0.0, True), (0.79, 0.0, False), (1.99, 0.0, True),
                            (2.01, 0.0, False), (1.25, 0.99, True), (1.25, -1.01, False)):
        physics.data.qpos[z], physics.data.qpos[pitch] = zv, pv
        assert task.healthy() == healthy, (zv, pv)


def test_reset_noise_is_not_clipped():
    """The official resets add U(+-0.005) to every joint of the hopper without clipping: the
    thigh (range -150..0 deg) starts above 0 about half the time."""
    env = load("hopper_velocity", seed=0)
    positive = 0
    for _ in range(20):
        env.reset()
        positive += env.physics.named.data.qpos["hopper/thigh_joint"][0] > 0
    assert 0 < positive < 20


# ------------------------------------------------------------------------------------------
# Registry and options
# ------------------------------------------------------------------------------------------


def test_robot_option_registry_and_levels():
    assert tasks.options("hopper_velocity")["robot"] == "gym"  # the preset's, by default
    assert "robot" not in tasks.options("nav2d")
    np.testing.assert_allclose(tasks.levels("hopper_velocity", "obstacle", "gym"),
                               np.arange(24) * 0.025, atol=1e-9)
    for name in LOCOMOTION:
        for pert in ("force", "motor"):
            np.testing.assert_array_equal(tasks.levels(name, pert, "gym"),
                                          tasks.levels(name, pert))
    np.testing.assert_array_equal(tasks.levels("cheetah_goal", "obstacle", "gym"),
                                  tasks.levels("cheetah_goal", "obstacle"))
    with pytest.raises(ValueError, match="valid robots: dm, gym"):
        tasks.load("hopper_velocity", robot="mujoco")
    with pytest.raises(ValueError, match="no robot option"):
        tasks.levels("nav2d", "wall", "gym")
    with pytest.raises(ValueError, match="valid options: backend"):
        tasks.load("nav2d", robot="gym")
    # the Gym hopper accepts the paper's top hurdle; the dm hopper's grid stops at 0.401
    assert load("hopper_velocity", perturbation="obstacle", level=0.575).perturbation
    with pytest.raises(ValueError, match="outside the range"):
        tasks.load("hopper_velocity", perturbation="obstacle", level=0.575, robot="dm")


def test_states_of_the_two_robots_do_not_mix():
    state = load("walker_velocity", seed=0).get_state()
    with pytest.raises(ValueError, match="does not fit"):
        tasks.load("walker_velocity", seed=0, robot="dm").set_state(state)


def test_tasks_gym_make_passes_the_robot():
    pytest.importorskip("shimmy")
    import tasks.gym

    env = tasks.gym.make("hopper_velocity", robot="gym", seed=0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (11,) and env.action_space.shape == (3,)
    assert env.unwrapped._env.task.robot_kind == "gym"


# ------------------------------------------------------------------------------------------
# dm_env semantics, backends, determinism
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", LOCOMOTION)
@pytest.mark.parametrize("backend", tasks.BACKENDS)
def test_dm_env_semantics_random_actions(name, backend):
    env = load(name, seed=0, backend=backend)
    ts = env.reset()
    spec = env.observation_spec()
    prev, steps, ends = ts, 0, 0
    for a in random_actions(env, 250):
        ts = env.step(a)
        assert list(ts.observation) == list(spec)
        for k, v in ts.observation.items():
            spec[k].validate(v)
            assert v.dtype == np.float64
        if prev.last():
            assert ts.first() and ts.reward is None and ts.discount is None
            steps = 0
        else:
            steps += 1
            assert isinstance(ts.reward, float) and env.measurements()["step"] == steps
            if ts.mid():
                assert ts.discount == 1.0
            elif steps < env.max_episode_steps:
                assert ts.discount == 0.0 and env.task.terminated
                ends += 1
        prev = ts
    if name != "cheetah_goal":
        assert ends >= 1  # random actions make walker and hopper fall


CASES = [
    ("cheetah_goal", None, 0.0, {}),
    ("cheetah_goal", "obstacle", 0.3, {}),
    ("cheetah_goal", "force", 1000.0, {}),
    ("cheetah_goal", "motor", 30.0, {}),
    ("walker_velocity", None, 0.0, {}),
    ("walker_velocity", "obstacle", 0.2, {}),
    ("walker_velocity", "force", 100.0, {"mode": "sustained"}),
    ("walker_velocity", "motor", 40.0, {}),
    ("hopper_velocity", None, 0.0, {}),
    ("hopper_velocity", "obstacle", 0.5, {}),
    ("hopper_velocity", "force", 150.0, {}),
    ("hopper_velocity", "motor", 20.0, {}),
]


@pytest.mark.parametrize("name, perturbation, level, opts", CASES)
def test_fast_backend_equals_composer_backend(name, perturbation, level, opts):
    runs = []
    for backend in tasks.BACKENDS:
        env = load(name, perturbation=perturbation, level=level, seed=5, backend=backend,
                   **opts)
        if backend == "fast":
            assert not env._substep_hooks
        runs.append((rollout(env, random_actions(env, 260, seed=2)), env.get_state()))
    assert_same_timesteps(runs[0][0], runs[1][0])
    for k in runs[0][1]:
        np.testing.assert_array_equal(runs[0][1][k], runs[1][1][k])


@pytest.mark.parametrize("name", LOCOMOTION)
def test_same_seed_same_episode(name):
    runs = []
    for seed in (7, 7, 8):
        env = load(name, seed=seed)
        runs.append(rollout(env, random_actions(env, 120)))
    assert_same_timesteps(runs[0], runs[1])
    key = next(iter(runs[0][0].observation))
    assert not np.array_equal(runs[0][0].observation[key], runs[2][0].observation[key])


@pytest.mark.parametrize("backend", tasks.BACKENDS)
def test_get_state_set_state_and_reseed(backend):
    env = load("hopper_velocity", perturbation="motor", level=30.0, seed=3, backend=backend)
    actions = random_actions(env, 260, seed=4)
    env.reset()
    for a in actions[:23]:
        env.step(a)
    state = env.get_state()
    reference = [env.step(a) for a in actions[23:]]
    assert sum(ts.first() for ts in reference) >= 1
    fresh = load("hopper_velocity", perturbation="motor", level=30.0, seed=99, backend=backend)
    fresh.set_state(state)
    assert_same_timesteps(reference, [fresh.step(a) for a in actions[23:]])
    # set_level + reseed on a used env == a fresh env at that level (Gym grid: 0.575 exists)
    used = load("walker_velocity", perturbation="obstacle", level=0.1, seed=2, backend=backend)
    rollout(used, actions[:30, :1].repeat(6, 1))
    used.set_level(0.575)
    used.reseed(5)
    new = load("walker_velocity", perturbation="obstacle", level=0.575, seed=5, backend=backend)
    acts = random_actions(new, 120, seed=1)
    assert_same_timesteps(rollout(used, acts), rollout(new, acts))


# ------------------------------------------------------------------------------------------
# Perturbations: the official semantics, unscaled
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name, level", [("cheetah_goal", 1000.0), ("walker_velocity", 100.0),
                                         ("hopper_velocity", 50.0)])
def test_force_on_official_dof_4_unscaled_only_in_window(name, level):
    base = load(name, seed=0)
    actions = random_actions(base, 40, seed=1) * 0.1
    ref = rollout(base, actions)
    key = list(ref[0].observation)[0]
    runs = {}
    for mode in ("pulse", "sustained"):
        env = load(name, perturbation="force", level=level, mode=mode, seed=0)
        hook = env.perturbation
        assert hook.force == -level and hook.describe()["dof"] == 4  # the official dof 4
        joint = {"cheetah_goal": "bshin"}.get(name, "leg_joint")
        assert hook.joint_name == f"{env.task.robot.spec.name}/{joint}"
        out = [env.reset()]
        for step, a in enumerate(actions, start=1):
            out.append(env.step(a))
            active = 10 <= step <= (15 if mode == "pulse" else math.inf)
            expected = np.zeros(env.physics.model.nv)
            expected[4] = -level if active else 0.0
            np.testing.assert_array_equal(env.physics.data.qfrc_applied, expected)
            same = np.array_equal(out[step].observation[key], ref[step].observation[key])
            assert same == (step < 10), (mode, step)
            if out[-1].last() or ref[step].last():
                break
        assert len(out) > 18
        runs[mode] = out
    for step in range(1, min(map(len, runs.values()))):
        same = np.array_equal(runs["pulse"][step].observation[key],
                              runs["sustained"][step].observation[key])
        assert same == (step <= 15), step


@pytest.mark.parametrize("name, index", [("cheetah_goal", [0, 1, 4, 5]),
                                         ("walker_velocity", [0, 1]),
                                         ("hopper_velocity", [0, 1])])
def test_motor_failure_official_indices_in_window(name, index):
    env = load(name, perturbation="motor", level=20.0, seed=0)
    assert env.perturbation.actuator_indices.tolist() == index
    env.reset()
    for step, a in enumerate(random_actions(env, 35, seed=1) + 0.01, start=1):
        ts = env.step(a)
        ctrl = env.physics.data.ctrl
        if 10 <= step <= 30:
            assert np.all(ctrl[index] == 0.0)
            others = np.setdiff1d(np.arange(len(a)), index)
            np.testing.assert_array_equal(ctrl[others], a[others])
        else:
            np.testing.assert_array_equal(ctrl, a)
        if ts.last():
            break


@pytest.mark.parametrize("name", LOCOMOTION)
def test_obstacle_official_x_h0_identical_and_top_blocks(name):
    runs = []
    for perturbation in (None, "obstacle"):
        env = load(name, perturbation=perturbation, level=0.0, seed=2)
        runs.append(rollout(env, random_actions(env, 150, seed=2)))
    assert_same_timesteps(*runs)
    assert env.perturbation.describe()["prop_position"][0] == tasks.spec(name).obstacle.x
    top = float(tasks.levels(name, "obstacle", "gym")[-1])
    assert top == (0.55 if name == "cheetah_goal" else 0.575)

    def pushed_max_x(env, force):
        env.reset()
        physics, robot = env.physics, env.task.robot
        x = int(physics.bind(robot.joint("rootx")).qposadr)
        if name != "cheetah_goal":
            physics.data.qpos[x] = 1.5
            mujoco.mj_forward(physics.model.ptr, physics.data.ptr)
        physics.data.ctrl[:] = 0.0
        best = -np.inf
        for _ in range(int(round(2.0 / physics.timestep()))):
            physics.data.qfrc_applied[x] = force
            physics.step()
            best = max(best, robot.x())
        return best

    force = {"cheetah_goal": 150.0, "walker_velocity": 300.0, "hopper_velocity": 150.0}[name]
    free = pushed_max_x(load(name, seed=0), force)
    blocked = pushed_max_x(load(name, perturbation="obstacle", level=top, seed=0), force)
    wall_x = tasks.spec(name).obstacle.x
    assert free > wall_x + 1.0
    if name == "hopper_velocity":
        # The official hopper wall inherits the hopper's frictionless contact (condim 1, like
        # every hopper geom): pushed into the top box, the hopper tips onto its edge and slides
        # over it (150 N: max x 4.75 against 3.81 free; 2.62 with MuJoCo's default friction).
        assert abs(blocked - free) > 0.3
    else:
        assert blocked < wall_x + 0.5


def test_adversary_pushes_the_gym_walkers_feet():
    env = load("walker_velocity", seed=0, adversary=5.0)
    assert env.adversary.body_names == ("torso", "foot", "foot_left")
    env.reset()
    env.adversary.set_action(np.ones(6))
    env.step(np.zeros(6))
    rows = [int(env.physics.bind(env.task.robot.mjcf_model.find("body", b)).element_id)
            for b in env.adversary.body_names]
    np.testing.assert_array_equal(env.physics.data.xfrc_applied[rows][:, [0, 2]], 5.0)
