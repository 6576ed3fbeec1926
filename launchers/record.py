"""rerun recording of every latent's rollout in one task / perturbation / level.

    python -m launchers.record --workdir=DIR [--perturbation=obstacle --level=0.2] [--out=F.rrd]

Writes ``F.rrd`` (default ``DIR/recordings/<perturbation>_<level>.rrd``) and, beside it,
``F.paths.npz`` (each latent's torso/point path, used by the report's path figure). Open the
recording with ``rerun F.rrd``.
"""

from __future__ import annotations

import os
import sys

import numpy as np
from absl import flags

import tasks
from launchers import common, runs
from smerl_dmc import recording

FLAGS = flags.FLAGS


def default_path(workdir: str, perturbation: str | None, level: float) -> str:
    name = "train" if perturbation is None else f"{perturbation}_{level:g}"
    return os.path.join(workdir, "recordings", f"{name}.rrd")


def record(workdir: str, perturbation: str | None = None, level: float = 0.0, *,
           out: str | None = None, seed: int = 0, latents=None) -> str:
    config = runs.load_run_config(workdir)
    if perturbation is not None:
        common.check_choice(f"perturbation for {config.task}", perturbation,
                            tasks.PERTURBATIONS[config.task])
    agent = runs.load_policy(workdir)
    latents = list(range(agent.num_latents)) if latents is None else [int(z) for z in latents]
    for z in latents:
        if not 0 <= z < agent.num_latents:
            raise common.UserError(f"latent {z} out of range; valid: 0..{agent.num_latents - 1}")
    out = out or default_path(workdir, perturbation, level)
    options = runs.perturbation_options(config, perturbation)
    try:
        env = runs.make_env(config, perturbation=perturbation, level=level, seed=seed, **options)
    except ValueError as e:
        raise common.UserError(str(e)) from None
    planar = config.task == "nav2d"
    rollouts = [recording.collect_rollout(env, agent, z, planar_xy=planar) for z in latents]
    recording.write_recording(
        out, rollouts, dt=env.control_timestep,
        recording_id=f"{config.task}-{config.method}-s{config.seed}-{perturbation}-{level:g}",
        properties={"task": config.task, "method": config.method, "seed": config.seed,
                    "perturbation": perturbation, "level": level, "workdir": workdir})
    paths = out[:-4] + ".paths.npz" if out.endswith(".rrd") else out + ".paths.npz"
    tmp = paths + ".tmp.npz"
    np.savez(tmp, **{f"latent_{r.latent}": r.body_xyz for r in rollouts},
             returns=np.array([r.task_return for r in rollouts]))
    os.replace(tmp, paths)
    for r in rollouts:
        print(f"  z={r.latent}: {r.num_steps} steps, return {r.task_return:.2f}", file=sys.stderr)
    print(f"wrote {out}; open it with: rerun {out}", file=sys.stderr)
    return out


def define_flags() -> None:
    """Command-line flags; defined only when this module is the program (not when imported)."""
    flags.DEFINE_string("workdir", None, "a finished training run directory")
    flags.DEFINE_string("perturbation", None, "perturbation (default: none, the training task)")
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
