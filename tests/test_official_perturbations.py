"""The official perturbation semantics on the paper's (Gym) robots: the obstacle's contact is the
one the official obstacle XMLs' wall inherits from the model's default geom class, and the
force's ``'constant'`` mode is the official code's effective test (a torque on dof 4 from the
first step of every episode to its end). The dm robots keep MuJoCo's default box."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "disable")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from timesteps import random_actions  # noqa: E402

import tasks  # noqa: E402
from tasks import perturbations, robots  # noqa: E402

pytest.importorskip("gymnasium")

LOCOMOTION = ("cheetah_goal", "walker_velocity", "hopper_velocity")
#: the compiled geom fields that decide a contact (contype/conaffinity: the wall sets both to 1)
CONTACT = ("friction", "solref", "solimp", "margin", "gap", "solmix", "priority", "condim")
MUJOCO_SOLIMP = (0.9, 0.95, 0.001, 0.5, 2.0)
#: what the wall of the official obstacle XMLs inherits (szk9876/SMERL,
#: multiworld/multiworld/envs/assets/classic_mujoco/{half_cheetah_obstacles,walker_obstacles,
#: hopper_obstacles}/*.xml: the wall geom sets only conaffinity, contype, density, size, type)
OFFICIAL_WALL = {
    "cheetah_goal": dict(friction=(0.4, 0.1, 0.1), solimp=(0.0, 0.8, 0.01, 0.5, 2.0),
                         solref=(0.02, 1.0), condim=3, margin=0.0),
    "walker_velocity": dict(friction=(0.7, 0.1, 0.1), solimp=MUJOCO_SOLIMP,
                            solref=(0.02, 1.0), condim=3, margin=0.0),
    "hopper_velocity": dict(friction=(1.0, 0.005, 0.0001), solimp=(0.8, 0.8, 0.01, 0.5, 2.0),
                            solref=(0.02, 1.0), condim=1, margin=0.001),
}
GYM_XML = {"cheetah_goal": "half_cheetah.xml", "walker_velocity": "walker2d.xml",
           "hopper_velocity": "hopper.xml"}


def box_contact(env) -> dict:
    """The compiled contact fields of the environment's obstacle box."""
    model = env.physics.model
    g = int(env.physics.bind(env.perturbation.prop.geom).element_id)
    out = {f: np.array(getattr(model, "geom_" + f)[g]) for f in CONTACT}
    out.update(contype=int(model.geom_contype[g]), conaffinity=int(model.geom_conaffinity[g]))
    return out


def bare_geom_contact(xml_text: str, where: str) -> dict:
    """The contact fields MuJoCo compiles for a geom with only a type and size, inserted after
    ``where`` in ``xml_text`` (read with plain mujoco, not through this package's loader)."""
    probe = '<geom name="probe" type="box" size="0.01 0.4 0.3" pos="0 0 -5"/>'
    assert where in xml_text
    model = mujoco.MjModel.from_xml_string(xml_text.replace(where, where + probe, 1))
    g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "probe")
    return {f: np.array(getattr(model, "geom_" + f)[g]) for f in CONTACT}


def assert_contact_equal(actual: dict, expected: dict):
    for field, value in expected.items():
        np.testing.assert_allclose(actual[field], value, rtol=0, atol=1e-12, err_msg=field)


# ------------------------------------------------------------------------------------------
# Obstacle contact
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", LOCOMOTION)
def test_gym_obstacle_box_inherits_the_models_default_geom_class(name):
    env = tasks.load(name, perturbation="obstacle", level=0.3, robot="gym", seed=0)
    got = box_contact(env)
    assert got["contype"] == 1 and got["conaffinity"] == 1  # the wall sets both
    # what gymnasium's own XML gives a geom that sets none of the contact fields
    with open(os.path.join(robots.gym_assets_dir(), GYM_XML[name])) as f:
        text = f.read()
    assert_contact_equal(got, bare_geom_contact(text, "<worldbody>"))
    # ... which are the values the official obstacle XMLs' wall inherits
    assert_contact_equal(got, OFFICIAL_WALL[name])
    d = env.perturbation.describe()
    assert d["prop_contact_from"] == "the Gym model's default geom class"
    assert_contact_equal({k: np.array(v) for k, v in d["prop_contact"].items()},
                         OFFICIAL_WALL[name])
    # moving the box to another level keeps its contact
    env.set_level(0.55)
    env.reset()
    assert_contact_equal(box_contact(env), OFFICIAL_WALL[name])


@pytest.mark.parametrize("name", LOCOMOTION)
def test_dm_obstacle_box_keeps_mujoco_default_contact(name):
    env = tasks.load(name, perturbation="obstacle", level=0.3, robot="dm", seed=0)
    got = box_contact(env)
    assert got["contype"] == 1 and got["conaffinity"] == 1
    default = bare_geom_contact("<mujoco><worldbody></worldbody></mujoco>", "<worldbody>")
    assert_contact_equal(got, {**default, "condim": 3})
    assert_contact_equal(got, dict(friction=(1.0, 0.005, 0.0001), solimp=MUJOCO_SOLIMP,
                                   solref=(0.02, 1.0), condim=3, margin=0.0))
    d = env.perturbation.describe()
    assert d["prop_contact"] == {} and d["prop_contact_from"] == "MuJoCo's defaults"


def _pushed_across(env, force: float, steps: int = 500):
    """Zero controls, ``force`` (N) along +x on the torso (``xfrc_applied``) every control step:
    the first step at which every geom of the cheetah lies beyond the wall's far face (its
    bounding sphere included), or None if that does not happen within ``steps``."""
    env.reset()
    physics = env.physics
    model = physics.model
    torso = int(physics.bind(env.task.robot.torso).element_id)
    box = int(physics.bind(env.perturbation.prop.geom).element_id)
    far_face = model.geom_pos[box, 0] + model.geom_size[box, 0]
    geoms = [int(physics.bind(g).element_id)
             for g in env.task.robot.mjcf_model.find_all("geom")]
    zero = np.zeros(env.action_spec().shape)
    for step in range(1, steps + 1):
        physics.data.xfrc_applied[torso, 0] = force
        ts = env.step(zero)
        if np.min(physics.data.geom_xpos[geoms, 0] - model.geom_rbound[geoms]) > far_face:
            return step
        if ts.last():
            return None
    return None


@pytest.mark.parametrize("force", [325.0, 350.0, 375.0])
def test_gym_cheetah_pushed_over_the_top_obstacle_only_with_the_official_contact(force):
    """The Gym cheetah's 0.55 m box sits between its legs at x = 0.001. Pushed passively at the
    torso, the back legs slide up the box's face and over it with the official (inherited)
    contact, friction .4, but stick to MuJoCo's default box, friction 1. Measured (seed 0,
    500 control steps): official contact crosses from 300 N (250 N: not), at step 23 / 12 /
    10 / 9 for 300 / 325 / 350 / 375 N; the default box holds it up to 375 N (it crosses at
    400 N, step 169). 325..375 N keeps 25 N of margin to either threshold."""
    official = tasks.load("cheetah_goal", perturbation="obstacle", level=0.55, robot="gym",
                          seed=0)
    assert official.task.spec.obstacle.x == pytest.approx(0.001)
    crossed = _pushed_across(official, force)
    assert crossed is not None and crossed < 50, crossed

    default = tasks.load("cheetah_goal", perturbation="obstacle", level=0.55, robot="gym",
                         seed=0)
    dm_box = box_contact(tasks.load("cheetah_goal", perturbation="obstacle", level=0.55,
                                    robot="dm", seed=0))
    g = int(default.physics.bind(default.perturbation.prop.geom).element_id)
    for field in CONTACT:  # the box as today's dm robots have it (contact is read per step)
        getattr(default.physics.model, "geom_" + field)[g] = dm_box[field]
    assert_contact_equal(box_contact(default), {f: dm_box[f] for f in CONTACT})
    assert _pushed_across(default, force) is None


# ------------------------------------------------------------------------------------------
# Force: the official effective test
# ------------------------------------------------------------------------------------------


def _episode(env, actions, check):
    """Runs one episode of ``actions`` from a reset (stopping at its last step); ``check(step,
    timestep)`` after each step. Returns the timesteps, the reset's first."""
    out = [env.reset()]
    for step, a in enumerate(actions, start=1):
        out.append(env.step(a))
        check(step, out[-1])
        if out[-1].last():
            break
    return out


@pytest.mark.parametrize("name, level", [("cheetah_goal", 1000.0), ("walker_velocity", 100.0),
                                         ("hopper_velocity", 50.0)])
def test_force_constant_on_official_dof_4_from_step_1_of_every_episode(name, level):
    spec = tasks.spec(name).robot("gym")
    assert spec.force.scale == 1.0 and spec.force.sign == -1.0  # the paper's magnitude, unscaled
    env = tasks.load(name, perturbation="force", level=level, mode="constant", robot="gym",
                     seed=0)
    base = tasks.load(name, robot="gym", seed=0)
    hook = env.perturbation
    assert hook.mode == "constant" and hook.force == -level
    assert hook.window() == (1, math.inf)
    assert hook.is_active(1) and hook.is_active(10_000) and not hook.is_active(0)
    d = hook.describe()
    assert d["mode"] == "constant" and d["window"] == [1, None] and d["dof"] == 4
    expected = np.zeros(env.physics.model.nv)
    expected[4] = -level
    actions = random_actions(env, env.max_episode_steps, seed=1) * 0.1

    def applied(step, ts):
        np.testing.assert_array_equal(env.physics.data.qfrc_applied, expected, err_msg=step)

    for episode in range(2):  # the second after a reset of the same instance
        out = _episode(env, actions, applied)
        ref = _episode(base, actions, lambda step, ts: None)
        assert out[-1].last() and len(out) > 2  # ... on the last step too
        for key in out[0].observation:
            np.testing.assert_array_equal(out[0].observation[key], ref[0].observation[key])
        assert not all(np.array_equal(out[1].observation[k], ref[1].observation[k])
                       for k in out[1].observation), episode  # differs from step 1


def test_force_constant_on_the_dm_robots_uses_their_calibration():
    env = tasks.load("walker_velocity", perturbation="force", level=100.0, mode="constant",
                     robot="dm", seed=0)
    cal = tasks.spec("walker_velocity").robot("dm").force
    hook = env.perturbation
    assert hook.force == cal.sign * cal.scale * 100.0 and hook.window() == (1, math.inf)
    env.reset()
    env.step(np.zeros(env.action_spec().shape))
    assert env.physics.data.qfrc_applied[hook.describe()["dof"]] == hook.force


@pytest.mark.parametrize("robot", ["dm", "gym"])
def test_force_pulse_and_sustained_windows_unchanged(robot):
    for mode, window in (("pulse", (10, 15)), ("sustained", (10, math.inf))):
        hook = tasks.load("hopper_velocity", perturbation="force", level=50.0, mode=mode,
                          robot=robot, seed=0).perturbation
        assert hook.window() == window and hook.mode == mode
        assert [s for s in range(0, 40) if hook.is_active(s)] == \
            [s for s in range(0, 40) if window[0] <= s <= window[1]]
        assert hook.describe()["window"] == [window[0], None if math.isinf(window[1])
                                              else window[1]]


def test_force_modes_options_and_bad_mode_message():
    assert perturbations.FORCE_MODES == ("pulse", "sustained", "constant")
    assert tasks.FORCE_MODES == perturbations.FORCE_MODES
    opts = tasks.options("cheetah_goal", "force")
    assert opts["mode"] == "pulse" and "scale" in opts
    with pytest.raises(ValueError, match="constant"):
        tasks.load("cheetah_goal", perturbation="force", level=100.0, mode="always", seed=0)
