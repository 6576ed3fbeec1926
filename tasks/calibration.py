"""Measurements behind docs/tasks.md: force calibration and healthy thresholds.

    MUJOCO_GL=disable python -m tasks.calibration            # both tables (needs gymnasium)

Force calibration. The official force perturbation pushes dof 4 of the Gym models with
``-level`` during control steps 10..15. For each robot this script runs, with zero control, at
SMERL's control dt, from rest (qpos0, limited joints clipped into range, zero velocity):

- the Gym model (gymnasium's ``half_cheetah.xml``, ``walker2d.xml``, ``hopper.xml``, the models
  of the official code, with its frame skip 5), force ``-level`` on dof 4 in steps 10..15;
- the dm model compiled by this package's task, force ``sign * scale * level`` on the named
  joint in the same steps,

and compares the change of that joint's angle at the end of the window (step 15) against the
unforced run. Two protocols: ``air`` (gravity off, lifted 1 m, nothing touches: the joint's own
response to the push, set by inertia, armature, damping and limits) is the calibration;
``ground`` (on the floor, gravity on) is reported for context: there the response also depends
on how each robot lands and falls (the dm hopper starts 6 cm above the floor and lands during
the window; walker and hopper fall under zero control).

The fitted scale is the one (grid 0.01) that minimises the squared log-ratio of the angle
changes' magnitudes over the lowest ``FIT_LEVELS`` levels of the grid. Higher levels press the
joint into its limit, and there the response measures the limits (Gym's are softer), not the
push: for the cheetah no scale matches both ends (dm/Gym ratio 1.0 at level 100 with scale 1,
0.69 at 1900; a scale of 2 would still give only 0.82 at 1900 and make level 100 1.5x too
strong). The sign is chosen so that the push bends the joint the same way (flexion) as in the
official code (the dm hopper's knee axis is flipped: +y, range 5..150 deg).

Healthy thresholds. For walker and hopper: torso height and pitch just after reset (standing)
and after 3 s of zero control (fallen), and the task's ``healthy()`` in both states.

Robot sizes and differences. Each robot's hip height above its foot sole (the lowest point of
the foot's geoms) at the standing reset pose (qpos0, limited joints clipped into range, forward
kinematics), in this package's dm model and in the Gym model, and their ratio: the factor that
scales the hopper obstacle grid (the task's ``spec.obstacle.size_scale``). Also each model's
physics timestep, integrator, total mass, actuators and gears, for docs/tasks.md.

Each dm robot names what it is measured against (tasks/robots.py): its ``calibration_model``
(the Gym model, run with that spec's frame skip) and both robots' ``standing_leg`` (hip joint,
foot body) for the sizes; its ``force`` is the calibration checked here.
"""

from __future__ import annotations

import copy
import math
import os

import mujoco
import numpy as np

import tasks
from tasks import perturbations

GYM_DOF = 4  # the official code writes force[4]
FIT_LEVELS = 5  # the scale is fitted on the lowest 5 levels of the grid (see module doc)


def _gym_assets_dir() -> str:
    try:
        import gymnasium.envs.mujoco as gm
    except ImportError as e:  # pragma: no cover - depends on the [test]/[bench] extra
        raise SystemExit("force calibration needs gymnasium (pip install -e .[test])") from e
    return os.path.join(os.path.dirname(gm.__file__), "assets")


def _rest_qpos(model: mujoco.MjModel) -> np.ndarray:
    """qpos0 with limited hinges/slides clipped into their range (the dm hopper's knee range,
    5..150 deg, excludes 0; the tasks' reset clips the same way)."""
    qpos = model.qpos0.copy()
    for j in range(model.njnt):
        if model.jnt_limited[j] and model.jnt_type[j] in (2, 3):  # slide, hinge
            a = model.jnt_qposadr[j]
            qpos[a] = np.clip(qpos[a], *model.jnt_range[j])
    return qpos


def _joint_change(model, dof: int, root_z_adr: int, frame_skip: int, force: float,
                  protocol: str) -> float:
    """Angle change of ``dof``'s joint at the end of the window (steps 10..15) vs no force.

    ``ground``: from rest on the floor, gravity on. ``air``: gravity off and lifted 1 m, so
    that nothing touches: the joint's own response (inertia, armature, damping, limits).
    """
    model = copy.copy(model)
    if protocol == "air":
        model.opt.gravity[:] = 0.0
    qadr = model.jnt_qposadr[model.dof_jntid[dof]]
    angles = []
    for f in (0.0, force):
        data = mujoco.MjData(model)
        data.qpos[:] = _rest_qpos(model)
        if protocol == "air":
            data.qpos[root_z_adr] += 1.0
        mujoco.mj_forward(model, data)
        for step in range(1, perturbations.PULSE_END + 1):
            active = perturbations.WINDOW_START <= step <= perturbations.PULSE_END
            data.qfrc_applied[dof] = f if active else 0.0
            mujoco.mj_step(model, data, frame_skip)
        angles.append(float(data.qpos[qadr]))
    return angles[1] - angles[0]


def _robot(name: str):
    """The dm robot of task ``name`` (its spec: force calibration, landmarks, Gym model)."""
    return tasks.spec(name).robot("dm")


def _gym_model(name: str):
    gym = _robot(name).calibration_model
    model = mujoco.MjModel.from_xml_path(os.path.join(_gym_assets_dir(), gym.xml))
    rootz = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "rootz")]
    return model, GYM_DOF, int(rootz), gym.substeps


def _dm_model(name: str):
    env = tasks.load(name, seed=0, robot="dm")
    physics = env.physics
    robot = env.task.robot
    cal = robot.spec.force
    dof = int(physics.bind(robot.joint(cal.joint)).dofadr)
    rootz = int(physics.bind(robot.joint(robot.spec.root_z)).qposadr)
    return physics.model.ptr, dof, rootz, robot.spec.substeps


_INTEGRATORS = {0: "Euler", 1: "RK4", 2: "implicit", 3: "implicitfast"}


def _lowest_z(model, data, body: int) -> float:
    """The lowest world z of ``body``'s geoms (capsules, spheres, boxes; else the bounding
    sphere)."""
    low = math.inf
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != body:
            continue
        z = data.geom_xpos[g][2]
        size = model.geom_size[g]
        mat = data.geom_xmat[g].reshape(3, 3)
        kind = int(model.geom_type[g])
        if kind in (int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_CYLINDER)):
            r = size[0] if kind == int(mujoco.mjtGeom.mjGEOM_CAPSULE) else 0.0
            low = min(low, z - abs(mat[2, 2]) * size[1] - r)
        elif kind == int(mujoco.mjtGeom.mjGEOM_SPHERE):
            low = min(low, z - size[0])
        elif kind == int(mujoco.mjtGeom.mjGEOM_BOX):
            low = min(low, z - float(np.abs(mat[2]) @ size))
        else:
            low = min(low, z - model.geom_rbound[g])
    return float(low)


def _standing(model):
    data = mujoco.MjData(model)
    data.qpos[:] = _rest_qpos(model)
    mujoco.mj_forward(model, data)
    return data


def _model_summary(model, prefix: str, hip: str, foot: str, substeps: int,
                   torso: str = "torso") -> dict:
    data = _standing(model)
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, prefix + hip)
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, prefix + foot)
    tid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, prefix + torso)
    if min(jid, bid, tid) < 0:
        raise ValueError(f"landmarks {hip!r}/{foot!r}/{torso!r} not found in the model")
    sole = _lowest_z(model, data, bid)
    actuators = []
    for a in range(model.nu):
        joint = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[a][0])
        actuators.append((joint[len(prefix):], float(model.actuator_gear[a][0])))
    robot_root = int(model.body_rootid[tid])
    dofs = [d for d in range(model.nv) if model.body_rootid[model.dof_bodyid[d]] == robot_root
            and model.jnt_type[model.dof_jntid[d]] == int(mujoco.mjtJoint.mjJNT_HINGE)
            and model.dof_jntid[d] != mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT,
                                                        prefix + "rooty")]
    return {
        "hip_height": float(data.xanchor[jid][2]) - sole,
        "sole_z": sole,
        "torso_z": float(data.xpos[tid][2]),
        "mass": float(model.body_subtreemass[robot_root]),
        "timestep": float(model.opt.timestep),
        "substeps": int(substeps),
        "control_dt": float(model.opt.timestep) * substeps,
        "integrator": _INTEGRATORS.get(int(model.opt.integrator), str(model.opt.integrator)),
        "actuators": actuators,
        "armature": sorted({round(float(model.dof_armature[d]), 4) for d in dofs}),
        "damping": sorted({round(float(model.dof_damping[d]), 4) for d in dofs}),
    }


def robot_sizes(name: str) -> dict:
    """The dm and Gym models of a task's robot side by side, and their hip-height ratio."""
    dm_hip, dm_foot = _robot(name).standing_leg
    gym_spec = _robot(name).calibration_model
    gym_hip, gym_foot = gym_spec.standing_leg
    env = tasks.load(name, seed=0, robot="dm")
    robot = env.task.robot
    dm = _model_summary(env.physics.model.ptr, robot.spec.name + "/", dm_hip, dm_foot,
                        robot.spec.substeps)
    gm = mujoco.MjModel.from_xml_path(os.path.join(_gym_assets_dir(), gym_spec.xml))
    gym = _model_summary(gm, "", gym_hip, gym_foot, gym_spec.substeps)
    return {"task": name, "dm": dm, "gym": gym, "ratio": dm["hip_height"] / gym["hip_height"],
            "configured_scale": tasks.spec(name).obstacle.size_scale["dm"]}


def calibrate(name: str, protocol: str = "air") -> dict:
    """Gym and dm angle changes over the level grid; the fitted scale (see module doc)."""
    grid = tasks.levels(name, "force")
    cal = _robot(name).force
    gm, gdof, grz, gskip = _gym_model(name)
    dm_model, ddof, drz, dskip = _dm_model(name)
    gym = np.array([_joint_change(gm, gdof, grz, gskip, -lv, protocol) for lv in grid])

    def dm(scale, levels=grid):
        return np.array([_joint_change(dm_model, ddof, drz, dskip, cal.sign * scale * lv,
                                       protocol) for lv in levels])

    fit = grid[:FIT_LEVELS]

    def error(scale):
        return float(np.sum((np.log(np.abs(dm(scale, fit)))
                             - np.log(np.abs(gym[:FIT_LEVELS]))) ** 2))

    coarse = np.round(np.arange(0.05, 2.0001, 0.05), 3)
    best = float(coarse[int(np.argmin([error(s) for s in coarse]))])
    fine = np.round(np.arange(max(0.01, best - 0.05), best + 0.0501, 0.01), 3)
    best = float(fine[int(np.argmin([error(s) for s in fine]))])
    return {
        "task": name, "protocol": protocol, "joint": cal.joint, "sign": cal.sign,
        "configured_scale": cal.scale, "fitted_scale": best, "levels": grid, "gym": gym,
        "dm_scale1": dm(1.0), "dm_configured": dm(cal.scale),
    }


def healthy_check(name: str, seconds: float = 3.0) -> dict:
    env = tasks.load(name, seed=0, robot="dm")
    env.reset()
    task = env.task
    robot = task.robot
    physics = env.physics
    standing = (robot.torso_height(), robot.pitch(), task.healthy())
    n = int(round(seconds / physics.timestep()))
    physics.data.ctrl[:] = 0.0
    physics.step(n)
    fallen = (robot.torso_height(), robot.pitch(), task.healthy())
    return {"task": name, "standing": standing, "fallen": fallen}


def main():
    print("## Force calibration (zero control, from rest, window steps 10..15)")
    for protocol in ("air", "ground"):
        print(f"\n### protocol: {protocol}\n")
        print("| task | joint | sign | scale (configured / fitted) | level | Gym dtheta | "
              "dm dtheta, scale 1 | dm dtheta, configured | ratio dm/Gym |")
        print("|---|---|---|---|---|---|---|---|---|")
        for name in ("cheetah_goal", "walker_velocity", "hopper_velocity"):
            r = calibrate(name, protocol)
            ratio = np.abs(r["dm_configured"]) / np.abs(r["gym"])
            for i in (0, 4, 9, 18):
                print(f"| {name} | {r['joint']} | {r['sign']:+.0f} | {r['configured_scale']} / "
                      f"{r['fitted_scale']} | {r['levels'][i]:g} | {r['gym'][i]:+.3f} | "
                      f"{r['dm_scale1'][i]:+.3f} | {r['dm_configured'][i]:+.3f} | "
                      f"{ratio[i]:.2f} |")
            print(f"| {name} | | | | all {len(ratio)} levels | | | | "
                  f"{ratio.min():.2f}..{ratio.max():.2f} |")
    print("\n## Robot sizes (standing reset pose) and differences, dm / Gym\n")
    print("| task | hip above sole (m) | ratio (configured obstacle scale) | torso z | mass (kg) "
          "| physics dt x substeps, integrator | actuators: gear | armature | damping |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in ("cheetah_goal", "walker_velocity", "hopper_velocity"):
        r = robot_sizes(name)
        dm, gym = r["dm"], r["gym"]

        def both(fmt, key, dm=dm, gym=gym):
            return f"{fmt(dm[key])} / {fmt(gym[key])}"

        print(f"| {name} | {dm['hip_height']:.3f} / {gym['hip_height']:.3f} | {r['ratio']:.3f} "
              f"({r['configured_scale']}) | {both('{:.3f}'.format, 'torso_z')} | "
              f"{both('{:.2f}'.format, 'mass')} | "
              f"{dm['timestep']:g} x {dm['substeps']}, {dm['integrator']} / "
              f"{gym['timestep']:g} x {gym['substeps']}, {gym['integrator']} | "
              f"{', '.join(f'{j} {g:g}' for j, g in dm['actuators'])} / "
              f"{', '.join(f'{j} {g:g}' for j, g in gym['actuators'])} | "
              f"{both(str, 'armature')} | {both(str, 'damping')} |")
    print("\n## Healthy thresholds (torso z, pitch, healthy)\n")
    for name in ("walker_velocity", "hopper_velocity"):
        r = healthy_check(name)
        s, f = r["standing"], r["fallen"]
        print(f"{name}: standing z={s[0]:.3f} pitch={s[1]:+.3f} healthy={s[2]}; "
              f"after 3 s zero control z={f[0]:.3f} pitch={f[1]:+.3f} healthy={f[2]}")


if __name__ == "__main__":
    main()
