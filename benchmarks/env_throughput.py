"""Environment throughput: composer backend vs fast backend vs a raw MuJoCo frame-skip loop.

    MUJOCO_GL=disable python benchmarks/env_throughput.py [--steps 2000] [--repeats 15]
        [--tasks nav2d,cheetah_goal,...] [--perturbation force --level 500]

For every task, on the same compiled model (the one ``tasks.load`` builds), it times
``env.step`` with pre-generated uniform random actions for

- ``composer``: ``tasks.load(..., backend='composer')`` (composer.Environment's step),
- ``fast``: ``tasks.load(...)`` (the default backend),
- ``raw``: a bare loop on a fresh ``MjData`` of the same ``MjModel``: write ctrl, ``mj_step(m, d,
  n_substeps)``, copy the observation arrays; where the fast run reset, it resets to the same
  initial state (``mj_resetData``, qpos/qvel, ``mj_forward``), so both simulate the same
  trajectories (same contacts, same physics cost) and do the same resets.

and prints steps/s and the slow-down factors ``composer/raw`` and ``fast/raw`` (time per step
relative to the raw loop; 1.0 = as fast as raw), measured in process CPU time (robust to a
shared machine: time spent preempted is not counted). Each figure is the best of ``--repeats``
interleaved bursts of ``--steps`` steps (short interleaved bursts and the minimum make the
figures robust to a shared, busy machine). Nothing is asserted: speed is not a test.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

os.environ.setdefault("MUJOCO_GL", "disable")
# `make bench` installs the package (pip install -e .); also run from a plain checkout
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import tasks  # noqa: E402

_clock = time.process_time  # CPU time: robust to a shared machine (preemption is not counted)


def _actions(env, steps, seed=0):
    spec = env.action_spec()
    return np.random.RandomState(seed).uniform(spec.minimum, spec.maximum, (steps, *spec.shape))


def time_env(env, actions):
    """CPU seconds for len(actions) env.step calls (after one reset), and the episode starts:
    {step index: (qpos, qvel)} for index -1 (the reset) and every step that returned FIRST."""
    env.reset()
    data = env.physics.data
    starts = {-1: (data.qpos.copy(), data.qvel.copy())}
    step = env.step
    t0 = _clock()
    for i, a in enumerate(actions):
        if step(a).step_type == 0:  # FIRST: the step after a LAST reset the env
            starts[i] = (data.qpos.copy(), data.qvel.copy())
    return _clock() - t0, starts


def time_raw(env, actions, starts):
    """A Gym-style frame-skip loop on the env's compiled model (fresh MjData).

    Mirrors the env run: the same actions, and where the env reset, a reset to the same initial
    state (mj_resetData, set qpos/qvel, mj_forward), so both simulate the same trajectories.
    """
    m = env.physics.model.ptr
    d = mujoco.MjData(m)
    n = env._n_sub_steps
    # the same observation entries the task returns
    fields = env.task.robot.observation_indices().values()
    arrays = [(getattr(d, field), idx) for field, idx in fields]
    ctrl, qpos, qvel = d.ctrl, d.qpos, d.qvel
    q, v = starts[-1]
    qpos[:], qvel[:] = q, v
    mujoco.mj_forward(m, d)
    t0 = _clock()
    for i, a in enumerate(actions):
        start = starts.get(i)
        if start is None:
            ctrl[:] = a
            mujoco.mj_step(m, d, n)
        else:
            mujoco.mj_resetData(m, d)
            qpos[:], qvel[:] = start
            mujoco.mj_forward(m, d)
        obs = [arr[idx] for arr, idx in arrays]
    del obs
    return _clock() - t0


def bench(name, steps, repeats, perturbation=None, level=0.0, **options):
    envs = {b: tasks.load(name, perturbation=perturbation, level=level, seed=0, backend=b,
                          **options) for b in ("composer", "fast")}
    best = {"composer": np.inf, "fast": np.inf, "raw": np.inf}
    episodes = 0
    for r in range(repeats):
        actions = _actions(envs["fast"], steps, seed=r)
        t_fast, starts = time_env(envs["fast"], actions)
        t_comp, _ = time_env(envs["composer"], actions)
        t_raw = time_raw(envs["fast"], actions, starts)
        best["fast"] = min(best["fast"], t_fast)
        best["composer"] = min(best["composer"], t_comp)
        best["raw"] = min(best["raw"], t_raw)
        episodes += len(starts) - 1
    sps = {k: steps / v for k, v in best.items()}
    return sps, episodes / (repeats * steps) * 1000


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--tasks", default=",".join(tasks.TASKS))
    parser.add_argument("--perturbation", default=None)
    parser.add_argument("--level", type=float, default=None)
    args = parser.parse_args(argv)
    print(f"# env throughput: best of {args.repeats} bursts of {args.steps} steps, uniform "
          f"random actions; {platform.processor() or platform.machine()}, "
          f"mujoco {mujoco.__version__}; ends/1k: episodes ended per 1000 steps")
    if args.perturbation:
        print(f"# perturbation: {args.perturbation}, level {args.level}")
    header = (f"{'task':<17} {'substeps':>8} {'composer/s':>11} {'fast/s':>9} {'raw/s':>9} "
              f"{'composer/raw':>13} {'fast/raw':>9} {'ends/1k':>8}")
    print(header)
    print("-" * len(header))
    for name in args.tasks.split(","):
        pert = args.perturbation
        if pert is not None and pert not in tasks.PERTURBATIONS[name]:
            continue
        level = 0.0
        if pert is not None:
            grid = tasks.levels(name, pert)
            level = args.level if args.level is not None else float(grid[len(grid) // 2])
        sps, episodes = bench(name, args.steps, args.repeats, pert, level)
        env = tasks.load(name, seed=0)
        print(f"{name:<17} {env._n_sub_steps:>8d} {sps['composer']:>11,.0f} {sps['fast']:>9,.0f} "
              f"{sps['raw']:>9,.0f} {sps['raw'] / sps['composer']:>12.2f}x "
              f"{sps['raw'] / sps['fast']:>8.2f}x {episodes:>8.1f}")


if __name__ == "__main__":
    main()
