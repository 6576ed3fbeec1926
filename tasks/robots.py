"""Robots: planar cheetah, walker and hopper as composer Entities, and a point.

Two families of the three locomotion robots (``RobotSpec.kind``):

- ``"dm"``: dm_control.suite's ``cheetah.xml``, ``walker.xml``, ``hopper.xml``, loaded from the
  installed dm_control. With the fixes of ``_fix_suite_model`` the compiled physics equals
  ``dm_control.suite.load`` (tests/test_tasks.py::test_physics_parity_with_suite).
- ``"gym"``: the Gym MuJoCo models the paper's code used, gymnasium's ``half_cheetah.xml``,
  ``walker2d.xml``, ``hopper.xml``, loaded from the installed gymnasium package data, with the
  paper's frame skip 5 on the models' own physics timesteps and integrators. With the same
  fixes plus the Gym floor's contact parameters on the arena floor (``gym_floor_contact``) the
  states equal gymnasium's own environments stepped with the same model and frame skip
  (tests/test_gym_robots.py). The obstacle box on a Gym robot takes the contact parameters of
  the model's default geom class (``gym_default_geom_contact``), as the official obstacle
  XMLs' wall inherits them.

The XMLs are never copied: only the parts that conflict with (or silently change physics after)
``arena.attach`` are edited in memory; see docs/tasks.md.

Each spec also carries the robot's facts that the perturbations and the RARL adversary read
(``RobotFacts``: force joint, sign and calibrated scale, motor-failure actuators, adversary
bodies, axes and bound), so a task on a robot gets them with the robot. ``POINT`` holds the
nav2d point's.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os

import numpy as np
from dm_control import composer, mjcf, suite
from dm_control.composer.observation import observable

_SUITE_DIR = os.path.dirname(suite.__file__)
ROBOT_KINDS = ("dm", "gym")


def gym_assets_dir() -> str:
    """gymnasium's MuJoCo model directory (``gymnasium/envs/mujoco/assets``), located without
    importing gymnasium's MuJoCo environments (the XMLs are package data)."""
    import importlib.util

    spec = importlib.util.find_spec("gymnasium")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("the Gym robots need gymnasium (a core dependency of this package: "
                          "pip install -e .)")
    return os.path.join(list(spec.submodule_search_locations)[0], "envs", "mujoco", "assets")


@dataclasses.dataclass(frozen=True)
class ForceCalibration:
    """The force perturbation on one robot: level (the paper's force magnitude) -> generalised
    force ``sign * scale * level`` on ``joint`` (measured with ``python -m tasks.calibration``;
    table and method: docs/tasks.md)."""

    joint: str  # the joint that matches the official code's dof 4
    sign: float
    scale: float
    official_joint: str

    def __post_init__(self):
        if self.sign not in (-1.0, 1.0):
            raise ValueError(f"force calibration of {self.joint!r}: sign must be +1 or -1; "
                             f"got {self.sign!r}")
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"force calibration of {self.joint!r}: scale must be a positive "
                             f"finite number; got {self.scale!r}")


@dataclasses.dataclass(frozen=True)
class AdversarySpec:
    """What the RARL adversary (tasks/adversary.py) pushes on one robot: a 2D force along
    ``axes`` (world axes, the plane of motion) on each of ``bodies`` (the first is the torso),
    at most ``bound`` N per body and axis in the presets (launchers/configs.py)."""

    bodies: tuple[str, ...]
    axes: tuple[str, str]
    bound: float

    def __post_init__(self):
        if not self.bodies or not all(isinstance(b, str) and b for b in self.bodies):
            raise ValueError(f"adversary bodies must be body names; got {self.bodies!r}")
        if len(self.axes) != 2 or len(set(self.axes)) != 2 or not set(self.axes) <= set("xyz"):
            raise ValueError(f"adversary axes must be two of x, y, z; got {self.axes!r}")
        if not (math.isfinite(self.bound) and self.bound >= 0):
            raise ValueError(f"adversary bound must be a finite force >= 0 (N); "
                             f"got {self.bound!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class RobotFacts:
    """What the perturbations and the RARL adversary know of a robot, whatever task it runs:
    the force perturbation's joint, sign and calibrated scale (``force``; None: the robot takes
    no force perturbation), the actuators a motor failure zeroes (``motor_failure``; empty: no
    motor perturbation) and the adversary's bodies, axes and bound (``adversary``)."""

    name: str  # model name after attach; observation keys are "<name>/qpos", "<name>/qvel"
    kind: str = "dm"  # "dm": dm_control.suite's model (and the nav2d point); "gym": Gym's
    adversary: AdversarySpec
    force: ForceCalibration | None = None
    motor_failure: tuple[str, ...] = ()

    def __post_init__(self):
        if self.kind not in ROBOT_KINDS:
            raise ValueError(f"robot {self.name!r}: unknown kind {self.kind!r}; valid kinds: "
                             f"{', '.join(ROBOT_KINDS)}")
        if not isinstance(self.adversary, AdversarySpec):
            raise ValueError(f"robot {self.name!r}: adversary must be an AdversarySpec; "
                             f"got {self.adversary!r}")
        if self.force is not None and not isinstance(self.force, ForceCalibration):
            raise ValueError(f"robot {self.name!r}: force must be a ForceCalibration or None; "
                             f"got {self.force!r}")
        if isinstance(self.motor_failure, str) or not all(
                isinstance(a, str) and a for a in self.motor_failure):
            raise ValueError(f"robot {self.name!r}: motor_failure must be actuator names; "
                             f"got {self.motor_failure!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class RobotSpec(RobotFacts):
    """One planar robot model (cheetah, walker or hopper; dm_control.suite's or Gym's) and its
    facts (``RobotFacts``), plus what the calibration measures it by: the hip joint and foot
    body of its standing leg (``standing_leg``, its size: hip height above the sole) and the
    model its force scale and size ratio are measured against (``calibration_model``: the Gym
    model of the official code; None for the Gym models themselves). tasks/calibration.py."""

    xml: str  # file in dm_control/suite ("dm") or gymnasium/envs/mujoco/assets ("gym")
    physics_timestep: float  # the suite model's own timestep (kept, for parity)
    substeps: int  # physics steps per control step (SMERL's control dt)
    root_x: str = "rootx"
    root_z: str = "rootz"
    pitch: str = "rooty"
    torso: str = "torso"
    total_mass: float | None = None  # the model's <compiler settotalmass>, replaced by a density
    qvel_clip: float | None = None  # the official code clips walker/hopper velocities at +-10
    init_qpos_noise: float = 0.0  # U(-n, n) added to qpos0 (the official reset noise)
    init_qvel_noise: float = 0.0  # U(-n, n) (walker, hopper) ...
    init_qvel_gaussian: float = 0.0  # ... or n * N(0, 1) (cheetah)
    # limited joints clipped into range after the reset noise (the dm hopper's knee range
    # excludes its qpos0; the official Gym resets do not clip)
    clip_initial_qpos: bool = True
    standing_leg: tuple[str, str]  # (hip joint, foot body): the walker's right leg, the
    #                                cheetah's back one
    calibration_model: RobotSpec | None = None

    @property
    def control_timestep(self) -> float:
        return self.physics_timestep * self.substeps


# The Gym models of the official code: their own physics timesteps and integrators (cheetah
# 0.01 s Euler; walker and hopper 0.002 s RK4), frame skip 5 (control dt 0.05 / 0.01 / 0.01 s),
# the official reset noise, velocities clipped at +-10 for walker and hopper (not the cheetah),
# no clipping of the initial joint angles (the official resets do not clip). Their force
# perturbation is the official one, unscaled (-level on dof 4); their motor failures are the
# official indices (cheetah 0, 1, 4, 5; walker and hopper 0, 1) by Gym actuator name (walker
# and hopper motors are named after their joints, ``_fix_suite_model``). Their adversary bound
# is the authors' (gym-adv: 5 N per body and axis for HalfCheetah, Hopper, Walker2d).
GYM_CHEETAH = RobotSpec(
    name="cheetah", xml="half_cheetah.xml", physics_timestep=0.01, substeps=5, total_mass=14.0,
    init_qpos_noise=0.1, init_qvel_gaussian=0.1, kind="gym", clip_initial_qpos=False,
    force=ForceCalibration("bshin", -1.0, 1.0, "bshin (dof 4)"),
    motor_failure=("bthigh", "bshin", "fshin", "ffoot"),  # [0, 1, 4, 5]
    adversary=AdversarySpec(("torso", "bfoot", "ffoot"), ("x", "z"), 5.0),
    standing_leg=("bthigh", "bfoot"),
)
GYM_WALKER = RobotSpec(
    name="walker", xml="walker2d.xml", physics_timestep=0.002, substeps=5, qvel_clip=10.0,
    init_qpos_noise=0.005, init_qvel_noise=0.005, kind="gym", clip_initial_qpos=False,
    force=ForceCalibration("leg_joint", -1.0, 1.0, "leg_joint (dof 4)"),
    motor_failure=("thigh_joint", "leg_joint"),  # [0, 1]: right thigh and knee
    adversary=AdversarySpec(("torso", "foot", "foot_left"), ("x", "z"), 5.0),
    standing_leg=("thigh_joint", "foot"),
)
GYM_HOPPER = RobotSpec(
    name="hopper", xml="hopper.xml", physics_timestep=0.002, substeps=5, qvel_clip=10.0,
    init_qpos_noise=0.005, init_qvel_noise=0.005, kind="gym", clip_initial_qpos=False,
    force=ForceCalibration("leg_joint", -1.0, 1.0, "leg_joint (dof 4)"),
    motor_failure=("thigh_joint", "leg_joint"),  # [0, 1]: the foot remains
    adversary=AdversarySpec(("torso", "foot"), ("x", "z"), 5.0),
    standing_leg=("thigh_joint", "foot"),
)
GYM_ROBOTS = {spec.name: spec for spec in (GYM_CHEETAH, GYM_WALKER, GYM_HOPPER)}

# The dm robots. Force: the dm joint matching the official dof 4 and the scale that matches the
# Gym model's response (tasks/calibration.py; docs/tasks.md "Force calibration"; the dm
# hopper's knee axis is flipped, hence its sign). Motor failure: the zeroed actuators by dm
# name, leaving each robot what the official code leaves it: cheetah bfoot and fthigh; walker
# the right ankle and the left leg; hopper only its foot (official: thigh and knee zeroed of
# thigh, knee, foot; the dm hopper's extra waist motor is zeroed too, so the ankle is all it
# keeps). Adversary bound: the authors' 5 N scaled by the mass of the dm model over the Gym
# model's, so the push per kilogram is the authors' (docs/rarl.md): cheetah 14.0/14.0 kg,
# walker 28.54/23.68 kg, hopper 12.44/15.82 kg.
CHEETAH = RobotSpec(
    name="cheetah", xml="cheetah.xml", physics_timestep=0.01, substeps=5, total_mass=14.0,
    init_qpos_noise=0.1, init_qvel_gaussian=0.1,
    force=ForceCalibration("bshin", -1.0, 1.0, "bshin (dof 4)"),
    motor_failure=("bthigh", "bshin", "fshin", "ffoot"),  # [0, 1, 4, 5], as official
    adversary=AdversarySpec(("torso", "bfoot", "ffoot"), ("x", "z"), 5.0),
    standing_leg=("bthigh", "bfoot"), calibration_model=GYM_CHEETAH,
)
WALKER = RobotSpec(
    name="walker", xml="walker.xml", physics_timestep=0.0025, substeps=4, qvel_clip=10.0,
    init_qpos_noise=0.005, init_qvel_noise=0.005,
    force=ForceCalibration("right_knee", -1.0, 0.6, "leg_joint (dof 4)"),
    motor_failure=("right_hip", "right_knee"),  # [0, 1], as official
    adversary=AdversarySpec(("torso", "right_foot", "left_foot"), ("x", "z"), 6.0),
    standing_leg=("right_hip", "right_foot"), calibration_model=GYM_WALKER,
)
HOPPER = RobotSpec(
    name="hopper", xml="hopper.xml", physics_timestep=0.005, substeps=2, qvel_clip=10.0,
    init_qpos_noise=0.005, init_qvel_noise=0.005,
    force=ForceCalibration("knee", 1.0, 0.2, "leg_joint (dof 4)"),
    motor_failure=("waist", "hip", "knee"),  # [0, 1, 2]: the ankle (foot) remains
    adversary=AdversarySpec(("torso", "foot"), ("x", "z"), 3.9),
    standing_leg=("hip", "foot"), calibration_model=GYM_HOPPER,
)
ROBOTS = {spec.name: spec for spec in (CHEETAH, WALKER, HOPPER)}
#: the robot specs per kind: ``ROBOTS_BY_KIND[kind][name]``
ROBOTS_BY_KIND = {"dm": ROBOTS, "gym": GYM_ROBOTS}

#: the nav2d point (``PointRobot``): no force or motor perturbation; the adversary pushes it in
#: its plane, 50 N moving the 1 kg point by 0.1 per control step, a tenth of the protagonist's
#: own displacement per step (no authors' value)
POINT = RobotFacts(name="point", adversary=AdversarySpec(("point",), ("x", "y"), 50.0))


def suite_xml_path(spec: RobotSpec) -> str:
    return os.path.join(_SUITE_DIR, spec.xml)


def model_path(spec: RobotSpec) -> str:
    """The robot's XML in the installed package it comes from (never copied)."""
    if spec.kind == "gym":
        return os.path.join(gym_assets_dir(), spec.xml)
    return suite_xml_path(spec)


@functools.cache
def _default_density_total_mass(path: str) -> float:
    """Total mass of a model compiled without its settotalmass (default density 1000)."""
    root = mjcf.from_path(path)
    root.compiler.settotalmass = None
    physics = mjcf.Physics.from_mjcf_model(root)
    return float(np.sum(physics.model.body_mass))


@functools.cache
def _total_mass_inertials(path: str, total_mass: float) -> tuple:
    """(body name, inertial attributes) of every body of the model at ``path`` compiled alone
    with its masses scaled to ``total_mass`` (``mj_setTotalmass``, what settotalmass does)."""
    import mujoco

    root = mjcf.from_path(path)
    root.compiler.settotalmass = None
    model = mjcf.Physics.from_mjcf_model(root).model.ptr
    mujoco.mj_setTotalmass(model, float(total_mass))
    out = []
    for b in range(1, model.nbody):
        out.append((mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b), {
            "pos": model.body_ipos[b].tolist(), "quat": model.body_iquat[b].tolist(),
            "mass": float(model.body_mass[b]), "diaginertia": model.body_inertia[b].tolist()}))
    return tuple(out)


#: the compiled geom fields that decide a contact (MuJoCo mixes them pairwise per contact)
_CONTACT_FIELDS = ("friction", "solref", "solimp", "margin", "gap", "solmix", "priority",
                   "condim", "contype", "conaffinity")
#: the name of the bare geom ``_gym_geom_contact`` adds to read the default geom class
_DEFAULT_CLASS_PROBE = "default_geom_class_probe"


@functools.cache
def _gym_geom_contact(xml: str, geom: str | None) -> tuple:
    """((field, value), ...) of ``_CONTACT_FIELDS`` of the geom named ``geom`` of gymnasium's
    ``xml`` as MuJoCo compiles it; ``geom=None``: of a geom with no attributes but its type and
    size added to the model's worldbody, i.e. what the model's ``<default><geom .../>`` class
    gives a geom that sets none of them."""
    import mujoco

    root = mjcf.from_path(os.path.join(gym_assets_dir(), xml))
    root.compiler.settotalmass = None  # (masses do not matter here; avoids its deprecation)
    if geom is None:
        geom = _DEFAULT_CLASS_PROBE
        root.worldbody.add("geom", name=geom, type="box", size=(0.01, 0.01, 0.01),
                           pos=(0.0, 0.0, -10.0))
    model = mjcf.Physics.from_mjcf_model(root).model.ptr
    g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, geom)
    if g < 0:
        raise ValueError(f"gymnasium's {xml} has no geom named {geom!r}")
    out = []
    for field in _CONTACT_FIELDS:
        value = getattr(model, "geom_" + field)[g]
        value = np.asarray(value).tolist()
        out.append((field, tuple(value) if isinstance(value, list) else value))
    return tuple(out)


def gym_floor_contact(spec: RobotSpec) -> dict:
    """The compiled contact parameters of the Gym model's own floor geom (its friction,
    solref, solimp, margin, ... come from the model's defaults), for the arena's floor."""
    return dict(_gym_geom_contact(spec.xml, "floor"))


def gym_default_geom_contact(spec: RobotSpec) -> dict:
    """The compiled contact parameters (``_CONTACT_FIELDS``) a geom that sets none of them gets
    from the Gym model's default geom class: what the official obstacle XMLs' wall inherits
    (it sets only contype, conaffinity, density, size and type). E.g. half_cheetah.xml:
    friction (.4, .1, .1), solimp (0, .8, .01, ...), solref (.02, 1), condim 3."""
    if spec.kind != "gym":
        raise ValueError(f"the {spec.name} robot of kind {spec.kind!r} is not a Gym model")
    return dict(_gym_geom_contact(spec.xml, None))


def _fix_suite_model(root: mjcf.RootElement, spec: RobotSpec) -> None:
    """Edits a suite (or Gym) model so that attaching it to PlanarArena leaves its physics
    unchanged."""
    root.model = spec.name  # "planar walker" -> "walker" (names are prefixed "<model>/")
    # <visual> children conflict with the arena's on attach.
    for child in list(root.visual.all_children()):
        child.remove()
    # The skybox texture (one per scene: the arena has it) and the suite's own floor.
    for texture in root.asset.find_all("texture"):
        if texture.type == "skybox":
            texture.remove()
    for geom in list(root.worldbody.geom):
        if geom.type == "plane":
            geom.remove()
    for light in root.find_all("light"):
        light.remove()
    # The timestep comes from task.set_timesteps (it writes the arena's <option timestep>).
    root.option.timestep = None
    root.statistic.center = None
    root.statistic.extent = None
    if spec.total_mass is not None and spec.kind == "gym":
        # settotalmass would rescale the whole scene after attach (props included). Each body
        # gets the inertial MuJoCo compiles for this model alone (mj_setTotalmass equals the
        # compiler's settotalmass bit for bit), so masses and inertias are the Gym model's
        # exactly (a density gives them to round-off, which chaos grows: tests/test_gym_robots).
        root.compiler.settotalmass = None
        root.compiler.inertiafromgeom = None  # (true would ignore explicit inertials)
        for body_name, inertial in _total_mass_inertials(model_path(spec), spec.total_mass):
            root.find("body", body_name).add("inertial", **inertial)
    elif spec.total_mass is not None:
        # settotalmass would rescale the whole scene after attach (props included). A density
        # that gives the same masses (and inertias) for this model alone is equivalent.
        root.compiler.settotalmass = None
        unscaled = _default_density_total_mass(model_path(spec))
        root.default.geom.density = 1000.0 * spec.total_mass / unscaled
    if spec.kind == "gym":
        # Gym's half_cheetah.xml sizes memory and a user field (no physics); they would
        # otherwise be merged into the scene's <size>.
        root.size.nstack = None
        root.size.nuser_geom = None
        # Gym's walker and hopper motors are unnamed: name them after their joints (the action
        # spec and the motor-failure hook address actuators by name; names change no physics).
        for actuator in root.find_all("actuator"):
            if not actuator.name:
                actuator.name = actuator.joint.name if hasattr(actuator.joint, "name") \
                    else str(actuator.joint)


class _SuiteRobotObservables(composer.Observables):
    @composer.observable
    def qpos(self):
        return observable.Generic(self._entity.observe_qpos)

    @composer.observable
    def qvel(self):
        return observable.Generic(self._entity.observe_qvel)


class SuiteRobot(composer.Entity):
    """A planar robot (cheetah, walker or hopper; dm_control.suite's or Gym's model, by
    ``spec.kind``) as a composer Entity.

    Observations: ``qpos`` = all joint positions except the root x slide (the policy never sees
    how far it has gone, as in the official code), ``qvel`` = all joint velocities (clipped at
    ``spec.qvel_clip`` for walker and hopper, as the official code does).
    """

    def _build(self, spec: RobotSpec):
        self._spec = spec
        self._mjcf_root = mjcf.from_path(model_path(spec))
        _fix_suite_model(self._mjcf_root, spec)
        self._joints = tuple(self._mjcf_root.find_all("joint"))
        self._actuators = tuple(self._mjcf_root.find_all("actuator"))
        self._torso = self._mjcf_root.find("body", spec.torso)
        self._cache = None

    def _build_observables(self):
        return _SuiteRobotObservables(self)

    def observation_functions(self):
        return {"qpos": self.observe_qpos, "qvel": self.observe_qvel}

    def observation_indices(self):
        """{name: (mjData field, indices)} behind each observation (qvel is also clipped)."""
        c = self._cache
        return {"qpos": ("qpos", c["qpos_obs"].copy()), "qvel": ("qvel", c["qvel_obs"].copy())}

    @property
    def mjcf_model(self):
        return self._mjcf_root

    @property
    def spec(self) -> RobotSpec:
        return self._spec

    @property
    def joints(self):
        return self._joints

    @property
    def actuators(self):
        return self._actuators

    @property
    def torso(self):
        return self._torso

    @property
    def x_joint(self):
        """The joint whose position is the robot's x (the root x slide)."""
        return self._mjcf_root.find("joint", self._spec.root_x)

    def joint(self, name: str):
        joint = self._mjcf_root.find("joint", name)
        if joint is None:
            names = [j.name for j in self._joints]
            raise ValueError(f"{self._spec.name} has no joint {name!r}; joints: {names}")
        return joint

    def actuator_index(self, name: str) -> int:
        names = [a.name for a in self._actuators]
        if name not in names:
            raise ValueError(f"{self._spec.name} has no actuator {name!r}; actuators: {names}")
        return names.index(name)

    # -- hooks ------------------------------------------------------------------------------
    def after_compile(self, physics, random_state):
        del random_state
        data = physics.data.ptr
        qposadr = [int(physics.bind(j).qposadr) for j in self._joints]
        dofadr = [int(physics.bind(j).dofadr) for j in self._joints]
        root_x = self._mjcf_root.find("joint", self._spec.root_x)
        keep = [adr for j, adr in zip(self._joints, qposadr, strict=True) if j is not root_x]
        self._cache = {
            "qpos": data.qpos,
            "qvel": data.qvel,
            "xpos": data.xpos,
            "qpos_obs": np.asarray(keep, dtype=np.intp),
            "qvel_obs": np.asarray(dofadr, dtype=np.intp),
            "x_adr": int(physics.bind(root_x).qposadr),
            "pitch_adr": int(physics.bind(self.joint(self._spec.pitch)).qposadr),
            "z_adr": int(physics.bind(self.joint(self._spec.root_z)).qposadr),
            "torso_id": int(physics.bind(self._torso).element_id),
            "qposadr": np.asarray(qposadr, dtype=np.intp),
            "dofadr": np.asarray(dofadr, dtype=np.intp),
        }
        ids = [int(physics.bind(j).element_id) for j in self._joints]
        limited = np.flatnonzero(physics.model.jnt_limited[ids])
        ranges = physics.model.jnt_range[ids]
        self._cache.update(
            qpos0=physics.model.qpos0[self._cache["qposadr"]].copy(),
            limited=limited, range_lo=ranges[limited, 0].copy(),
            range_hi=ranges[limited, 1].copy())

    # -- state readers (valid after compile; cheap: cached views on mjData) ------------------
    def observe_qpos(self, physics):
        del physics
        c = self._cache
        return c["qpos"][c["qpos_obs"]]

    def observe_qvel(self, physics):
        del physics
        c = self._cache
        v = c["qvel"][c["qvel_obs"]]
        clip = self._spec.qvel_clip
        if clip is not None:
            values = v.tolist()  # (cheaper than two ufunc calls when nothing needs clipping)
            if max(values) > clip or min(values) < -clip:
                np.minimum(v, clip, out=v)
                np.maximum(v, -clip, out=v)
        return v

    def x(self) -> float:
        c = self._cache
        return c["qpos"].item(c["x_adr"])

    def pitch(self) -> float:
        c = self._cache
        return float(c["qpos"][c["pitch_adr"]])

    def torso_xyz(self) -> np.ndarray:
        c = self._cache
        return c["xpos"][c["torso_id"]].copy()

    def torso_height(self) -> float:
        c = self._cache
        return float(c["xpos"][c["torso_id"], 2])

    def root_z(self) -> float:
        """The root z slide's position: the torso's world z in the Gym models (their ``rootz``
        has ``ref`` = the torso's height; the official health rules read ``qpos[1]``)."""
        c = self._cache
        return c["qpos"].item(c["z_adr"])

    def initialize_state(self, physics, random_state):
        """The official reset: qpos0 + U(+-n), qvel noise; limited hinges clipped into range.

        Called by the task inside ``physics.reset_context()``. The clip only matters for the dm
        hopper, whose knee range (5..150 deg) excludes its qpos0 of 0.
        """
        spec = self._spec
        c = self._cache
        nq = len(self._joints)
        qpos = c["qpos0"].copy()
        if spec.init_qpos_noise:
            qpos += random_state.uniform(-spec.init_qpos_noise, spec.init_qpos_noise, size=nq)
        if spec.init_qvel_gaussian:
            qvel = spec.init_qvel_gaussian * random_state.standard_normal(size=nq)
        elif spec.init_qvel_noise:
            qvel = random_state.uniform(-spec.init_qvel_noise, spec.init_qvel_noise, size=nq)
        else:
            qvel = np.zeros(nq)
        limited = c["limited"]
        if limited.size and spec.clip_initial_qpos:
            qpos[limited] = np.minimum(np.maximum(qpos[limited], c["range_lo"]), c["range_hi"])
        c["qpos"][c["qposadr"]] = qpos
        c["qvel"][c["dofadr"]] = qvel


class _PointObservables(composer.Observables):
    @composer.observable
    def position(self):
        return observable.Generic(self._entity.observe_position)


class PointRobot(composer.Entity):
    """A point (a sphere on x/y slide joints) driven by velocity servos, for nav2d.

    Each actuator is a MuJoCo ``general`` actuator with force ``kv * (ctrl / control_dt - v)``,
    i.e. the control is the desired displacement per control step. ``kv = mass / h`` (h: the
    physics timestep) makes the servo dead-beat under MuJoCo's semi-implicit Euler step: the
    velocity reaches ``ctrl / control_dt`` after one substep whatever it was, so an unobstructed
    control step moves the point by exactly the action (to float round-off; the official env is
    kinematic, p += a). Contacts use a near-hard impedance and no friction, so walls and the
    +-4 joint limits stop the point within a few mm and it slides along them (docs/tasks.md).
    """

    # Near-hard constraints (default solimp is 0.9..0.95, which lets the servo push ~4 cm in).
    SOLIMP = (0.999, 0.999, 0.001)

    def _build(self, control_timestep: float, physics_timestep: float, radius: float = 0.25,
               mass: float = 1.0, height: float = 0.3, bound: float = 4.0):
        self._mjcf_root = root = mjcf.RootElement(model="point")
        self._control_timestep = float(control_timestep)
        self._mass = float(mass)
        self._body = body = root.worldbody.add("body", name="point", pos=(0, 0, height))
        # Joint limits keep the centre inside [-bound, bound]^2 (the official env clips there).
        joint_kw = dict(type="slide", limited=True, range=(-bound, bound), damping=0,
                        armature=0, solimplimit=self.SOLIMP)
        self._jx = body.add("joint", name="x", axis=(1, 0, 0), **joint_kw)
        self._jy = body.add("joint", name="y", axis=(0, 1, 0), **joint_kw)
        # contype/conaffinity 2: collides with walls (same bits), never with the floor (bit 1);
        # condim 1: frictionless, so it slides along a wall instead of sticking to it.
        self._geom = body.add("geom", name="point", type="sphere", size=(radius,), mass=mass,
                              contype=2, conaffinity=2, condim=1, solimp=self.SOLIMP,
                              rgba=(0.2, 0.4, 0.9, 1))
        self._actuators = [
            root.actuator.add("general", name=joint.name, joint=joint, ctrllimited=True,
                              ctrlrange=(-1, 1), gaintype="fixed", biastype="affine")
            for joint in (self._jx, self._jy)]
        self._radius = radius
        self._cache = None
        self.set_physics_timestep(physics_timestep)

    def set_physics_timestep(self, physics_timestep: float) -> None:
        """Tunes the servo and the contacts to physics timestep ``h`` (before compiling):
        ``kv = mass / h`` (dead-beat, see the class docstring) and ``solref = (2 h, 1)`` on the
        point and its joint limits (``contact_solref``: the boxes built afterwards take it).
        nav2d calls it once, with its contact timestep, when the first box enters its world
        (tasks/navigation.py); the values written for a timestep are those ``_build`` writes."""
        h = float(physics_timestep)
        solref = (2 * h, 1.0)  # the stiffest MuJoCo accepts (refsafe: 2 h)
        kv = self._mass / h
        for joint in (self._jx, self._jy):
            joint.solreflimit = solref
        self._geom.solref = solref
        for actuator in self._actuators:
            actuator.gainprm = (kv / self._control_timestep,)
            actuator.biasprm = (0, 0, -kv)
        self._solref = solref
        self._physics_timestep = h

    def _build_observables(self):
        return _PointObservables(self)

    def observation_functions(self):
        return {"position": self.observe_position}

    def observation_indices(self):
        return {"position": ("qpos", self._cache["adr"].copy())}

    @property
    def mjcf_model(self):
        return self._mjcf_root

    @property
    def spec(self) -> RobotFacts:
        return POINT

    @property
    def radius(self) -> float:
        return self._radius

    @property
    def contact_solref(self):
        return self._solref

    @property
    def physics_timestep(self) -> float:
        return self._physics_timestep

    @property
    def compiled(self) -> bool:
        """Whether an environment has compiled this robot's model (``after_compile`` ran)."""
        return self._cache is not None

    @property
    def body(self):
        return self._body

    @property
    def joints(self):
        return (self._jx, self._jy)

    @property
    def x_joint(self):
        return self._jx

    def after_compile(self, physics, random_state):
        del random_state
        data = physics.data.ptr
        self._cache = {
            "qpos": data.qpos,
            "xpos": data.xpos,
            "adr": np.asarray([int(physics.bind(j).qposadr) for j in self.joints], np.intp),
            "body_id": int(physics.bind(self._body).element_id),
        }
        self._cache["adr_tuple"] = tuple(int(i) for i in self._cache["adr"])

    def observe_position(self, physics):
        del physics
        c = self._cache
        return c["qpos"][c["adr"]]

    def x(self) -> float:
        c = self._cache
        return c["qpos"].item(c["adr_tuple"][0])

    def xy(self) -> tuple[float, float]:
        c = self._cache
        q, (ax, ay) = c["qpos"], c["adr_tuple"]
        return q.item(ax), q.item(ay)

    def body_xyz(self) -> np.ndarray:
        c = self._cache
        return c["xpos"][c["body_id"]].copy()

    def set_position(self, physics, xy) -> None:
        c = self._cache
        c["qpos"][c["adr"]] = xy
