"""Robots: dm_control.suite's planar cheetah, walker and hopper as composer Entities, and a point.

The suite XMLs are loaded unchanged from the installed dm_control and only the parts that conflict
with (or silently change physics after) ``arena.attach`` are edited; see ``_fix_suite_model`` and
docs/tasks.md. With these fixes the compiled physics equals ``dm_control.suite.load`` (tested in
tests/test_tasks.py::test_physics_parity_with_suite).
"""

from __future__ import annotations

import dataclasses
import functools
import os

import numpy as np
from dm_control import composer, mjcf, suite
from dm_control.composer.observation import observable

_SUITE_DIR = os.path.dirname(suite.__file__)


@dataclasses.dataclass(frozen=True)
class RobotSpec:
    """What the tasks and perturbations need to know about one suite robot."""

    name: str  # model name after attach; observation keys are "<name>/qpos", "<name>/qvel"
    xml: str  # file in dm_control/suite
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

    @property
    def control_timestep(self) -> float:
        return self.physics_timestep * self.substeps


CHEETAH = RobotSpec(
    name="cheetah", xml="cheetah.xml", physics_timestep=0.01, substeps=5, total_mass=14.0,
    init_qpos_noise=0.1, init_qvel_gaussian=0.1,
)
WALKER = RobotSpec(
    name="walker", xml="walker.xml", physics_timestep=0.0025, substeps=4, qvel_clip=10.0,
    init_qpos_noise=0.005, init_qvel_noise=0.005,
)
HOPPER = RobotSpec(
    name="hopper", xml="hopper.xml", physics_timestep=0.005, substeps=2, qvel_clip=10.0,
    init_qpos_noise=0.005, init_qvel_noise=0.005,
)
ROBOTS = {spec.name: spec for spec in (CHEETAH, WALKER, HOPPER)}


def suite_xml_path(spec: RobotSpec) -> str:
    return os.path.join(_SUITE_DIR, spec.xml)


@functools.cache
def _default_density_total_mass(xml: str) -> float:
    """Total mass of a suite model compiled without its settotalmass (default density 1000)."""
    root = mjcf.from_path(os.path.join(_SUITE_DIR, xml))
    root.compiler.settotalmass = None
    physics = mjcf.Physics.from_mjcf_model(root)
    return float(np.sum(physics.model.body_mass))


def _fix_suite_model(root: mjcf.RootElement, spec: RobotSpec) -> None:
    """Edits a suite model so that attaching it to PlanarArena leaves its physics unchanged."""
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
    if spec.total_mass is not None:
        # settotalmass would rescale the whole scene after attach (props included). A density
        # that gives the same masses (and inertias) for this model alone is equivalent.
        root.compiler.settotalmass = None
        unscaled = _default_density_total_mass(spec.xml)
        root.default.geom.density = 1000.0 * spec.total_mass / unscaled


class _SuiteRobotObservables(composer.Observables):
    @composer.observable
    def qpos(self):
        return observable.Generic(self._entity.observe_qpos)

    @composer.observable
    def qvel(self):
        return observable.Generic(self._entity.observe_qvel)


class SuiteRobot(composer.Entity):
    """A dm_control.suite planar robot (cheetah, walker or hopper) as a composer Entity.

    Observations: ``qpos`` = all joint positions except the root x slide (the policy never sees
    how far it has gone, as in the official code), ``qvel`` = all joint velocities (clipped at
    ``spec.qvel_clip`` for walker and hopper, as the official code does).
    """

    def _build(self, spec: RobotSpec):
        self._spec = spec
        self._mjcf_root = mjcf.from_path(suite_xml_path(spec))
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
        if limited.size:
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
        solref = (2 * physics_timestep, 1.0)  # the stiffest MuJoCo accepts (refsafe: 2 h)
        self._body = body = root.worldbody.add("body", name="point", pos=(0, 0, height))
        # Joint limits keep the centre inside [-bound, bound]^2 (the official env clips there).
        joint_kw = dict(type="slide", limited=True, range=(-bound, bound), damping=0,
                        armature=0, solimplimit=self.SOLIMP, solreflimit=solref)
        self._jx = body.add("joint", name="x", axis=(1, 0, 0), **joint_kw)
        self._jy = body.add("joint", name="y", axis=(0, 1, 0), **joint_kw)
        # contype/conaffinity 2: collides with walls (same bits), never with the floor (bit 1);
        # condim 1: frictionless, so it slides along a wall instead of sticking to it.
        self._geom = body.add("geom", name="point", type="sphere", size=(radius,), mass=mass,
                              contype=2, conaffinity=2, condim=1, solimp=self.SOLIMP,
                              solref=solref, rgba=(0.2, 0.4, 0.9, 1))
        kv = mass / physics_timestep
        for joint in (self._jx, self._jy):
            root.actuator.add(
                "general", name=joint.name, joint=joint, ctrllimited=True, ctrlrange=(-1, 1),
                gaintype="fixed", gainprm=(kv / control_timestep,), biastype="affine",
                biasprm=(0, 0, -kv),
            )
        self._solref = solref
        self._radius = radius
        self._cache = None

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
    def radius(self) -> float:
        return self._radius

    @property
    def contact_solref(self):
        return self._solref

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
