"""rerun recording of every latent's rollout in one task / perturbation / level.

    python -m launchers.record --workdir=DIR [--perturbation=obstacle --level=0.2] [--out=F.rrd]

Writes ``F.rrd`` (default ``DIR/recordings/<perturbation>_<level>.rrd``) and, beside it,
``F.paths.npz`` (each latent's torso/point path, used by the report's path figure) and
``F.overlay.png`` (the recording's overlay view drawn with matplotlib: every latent's path with
the goal and the perturbation, for reports; docs/recordings.md). Open the recording with
``rerun F.rrd``: its first screen overlays every latent.
"""

from __future__ import annotations

import os
import sys

import numpy as np
from absl import flags

import tasks
from launchers import common, configs, runs
from smerl_dmc import files, recording

FLAGS = flags.FLAGS


def default_path(workdir: str, perturbation: str | None, level: float) -> str:
    name = "train" if perturbation is None else f"{perturbation}_{level:g}"
    return os.path.join(workdir, "recordings", f"{name}.rrd")


def beside(out: str, suffix: str) -> str:
    """``F.rrd`` -> ``F<suffix>`` (``F.paths.npz``, ``F.overlay.png``)."""
    return (out[:-4] if out.endswith(".rrd") else out) + suffix


def record(workdir: str, perturbation: str | None = None, level: float = 0.0, *,
           out: str | None = None, seed: int = 0, latents=None) -> str:
    run = runs.Run.open(workdir)
    config = run.config
    condition = perturbation
    if perturbation is not None:
        conditions = configs.eval_conditions(config.task)
        if perturbation in conditions:  # an evaluation condition: its perturbation + options
            perturbation, options = conditions[perturbation]
        else:
            common.check_choice(f"perturbation or evaluation condition for {config.task}",
                                perturbation, list(dict.fromkeys(
                                    list(tasks.spec(config.task).perturbations)
                                    + list(conditions))))  # (nav2d's 'wall' is both)
            options = runs.perturbation_options(config, perturbation)
    else:
        options = {}
    if latents is not None:
        try:
            latents = [int(z) for z in latents]
        except (TypeError, ValueError):
            raise common.UserError(f"--latents must be integers (comma separated); got "
                                   f"{','.join(map(str, latents))}") from None
    agent = run.policy()
    latents = list(range(agent.num_latents)) if latents is None else latents
    for z in latents:
        if not 0 <= z < agent.num_latents:
            raise common.UserError(f"latent {z} out of range; valid: 0..{agent.num_latents - 1}")
    out = out or default_path(workdir, condition, level)
    if os.path.isdir(out):
        raise common.UserError(f"--out {out} is a directory; give a file name (F.rrd)")
    try:
        env = run.env(perturbation=perturbation, level=level, seed=seed, **options)
    except ValueError as e:
        raise common.UserError(str(e)) from None
    planar = tasks.spec(config.task).planar  # paths in the ground plane (x, y)
    rollouts = [recording.collect_rollout(env, agent, z, planar_xy=planar) for z in latents]
    recording.write_recording(
        out, rollouts, dt=env.control_timestep,
        recording_id=f"{config.task}-{config.method}-s{config.seed}-{condition}-{level:g}",
        properties={"task": config.task, "method": config.method, "seed": config.seed,
                    "perturbation": perturbation, "condition": condition, "level": level,
                    "options": dict(options), "workdir": workdir})
    where = "training task" if condition is None else f"{condition}, level {level:g}"
    figure = recording.write_overlay_figure(
        beside(out, ".overlay.png"), rollouts, dt=env.control_timestep,
        title=f"{config.task} / {config.method} seed {config.seed}: {where}")
    paths = beside(out, ".paths.npz")
    # (2D tasks) the outlines of the perturbation's boxes, world xy: the report draws them
    outlines = rollouts[0].wall_outlines if rollouts else []
    with files.atomic_open(paths, "wb") as f:
        np.savez(f, **{f"latent_{r.latent}": r.body_xyz for r in rollouts},
                 **{f"outline_{i}": o for i, o in enumerate(outlines)},
                 returns=np.array([r.task_return for r in rollouts]),
                 condition=np.array("train" if condition is None else condition),
                 level=np.array(float(level)))
    for r in rollouts:
        print(f"  z={r.latent}: {r.num_steps} steps, return {r.task_return:.2f}", file=sys.stderr)
    print(f"wrote {out}; open it with: rerun {out}", file=sys.stderr)
    print(f"wrote {figure} (the overlay of every latent)", file=sys.stderr)
    return out


def define_flags() -> None:
    """Command-line flags; defined only when this module is the program (not when imported)."""
    flags.DEFINE_string("workdir", None, "a finished training run directory")
    flags.DEFINE_string("perturbation", None, "perturbation or evaluation condition (e.g. "
                        "barrier_minus, force_sustained; default: none, the training task)")
    flags.DEFINE_float("level", 0.0, "perturbation level")
    flags.DEFINE_string("out", None, "output .rrd path")
    flags.DEFINE_integer("seed", 0, "environment seed of the recorded episodes")
    flags.DEFINE_list("latents", None, "latents to record (default: all)")


def main(argv):
    del argv  # (positional arguments are refused by common.main_with_errors)
    if not FLAGS.workdir:
        raise common.UserError("--workdir is required")
    record(FLAGS.workdir, FLAGS.perturbation, FLAGS.level, out=FLAGS.out, seed=FLAGS.seed,
           latents=FLAGS.latents)


if __name__ == "__main__":
    define_flags()
    common.main_with_errors(main)
