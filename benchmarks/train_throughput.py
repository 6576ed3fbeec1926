"""Training throughput: SMERL (ours, fp32 and bf16) vs Stable-Baselines3 SAC, in one run.

    MUJOCO_GL=disable python benchmarks/train_throughput.py [--task cheetah_goal]
        [--burst 250] [--rounds 6] [--sections train,parallel,eval]

Sections (``--sections``):

- ``train``: in one process, on the same task with the same network sizes (2x256), batch (256),
  one gradient step per env step and 1 torch thread, it times bursts of ``--burst`` training
  steps (env step + action + SAC update, and for ours the discriminator update) for
  ``ours-fp32``, ``ours-bf16`` and ``sb3-sac`` (SB3 through ``tasks.gym``), interleaved round by
  round (so a busy shared machine slows all of them alike), after a warm-up past
  ``learning_starts`` (1000). Prints, per configuration, steps/s in wall time and in process CPU
  time (time the process was actually running: robust to other processes), each the median over
  ``--rounds``, and the ratio ours/SB3 (median of the per-round ratios).
- ``parallel``: one training process alone, then two side by side (``ours-fp32``); prints each
  one's steps/s and the total of two over one.
  Then the machine's own ceiling: a pure fp32 GEMM loop alone and two side by side.
- ``eval``: ``smerl_dmc.evaluation.evaluate_perturbation`` on the ``force`` grid of the task with
  an untrained 2x256 agent, ``workers=2`` (5 selection + 5 report episodes per latent/level);
  prints env steps/s (wall) and per CPU-second of the workers.
- ``profile`` (not in the default set): torch.profiler over 100 training steps of each trainer;
  prints ms per step, the part spent in GEMMs, and the number of GEMM and aten calls per step.

The first line, and the train section's, name the CPU: its model and ISA flags
(``smerl_dmc.cpu.describe()``) and whether it computes bf16 natively (without AVX-512 BF16 or
AMX, torch emulates bf16 and ``ours-bf16`` is many times slower than ``ours-fp32``); ``--json``
records them under ``cpu``.

``--device`` (default ``auto``: CUDA when present) applies to ours and SB3 alike; on a GPU
machine ``--task walker_velocity --sections train`` gives the 1M-step walker time (the train
table's last column: 10^6 / wall steps/s, in hours; CPU-s figures do not count GPU time). Figures in
docs/performance.md are CPU-only. Nothing is asserted: speed is not a test.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import resource
import statistics
import subprocess
import sys
import time

os.environ.setdefault("MUJOCO_GL", "disable")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import agents  # noqa: E402
import tasks  # noqa: E402
from launchers import configs  # noqa: E402
from smerl_dmc import cpu as cpu_info  # noqa: E402
from smerl_dmc import evaluation  # noqa: E402
from smerl_dmc.loop import EnvironmentLoop  # noqa: E402

LEARNING_STARTS = 1000
# Network sizes and batch of every trainer (ours and SB3 alike): the benchmark's 2x256 and 256,
# or with --net=paper the task's paper values (nav2d: 2x32, batch 128; the others: the same).
NET = dict(hidden_sizes=(256, 256), batch_size=256)


# ------------------------------------------------------------------------------ trainers
class Ours:
    """SMERL (K=5, discriminator trained every step; gate threshold never reached here, which
    changes no compute: the intrinsic reward is computed for every minibatch either way)."""

    def __init__(self, task: str, bf16: bool, seed: int = 0, device: str = "auto"):
        self.env = tasks.load(task, seed=seed)
        self.episode_steps = configs.EPISODE_STEPS[task]
        cfg = agents.method_config(
            "smerl", r_sac=1e6, bf16=bf16, learning_starts=LEARNING_STARTS, num_threads=1,
            max_episode_steps=configs.EPISODE_STEPS[task], buffer_episodes=200, device=device,
            **NET)
        self.agent = agents.DiversityAgent(self.env.observation_spec(), self.env.action_spec(),
                                           cfg, seed=seed)
        self.loop = EnvironmentLoop(self.env, self.agent)

    def warm_up(self) -> None:
        self.loop.run(LEARNING_STARTS + self.episode_steps + 100)
        assert self.agent.num_updates > 0

    def run(self, steps: int) -> None:
        self.loop.run(steps)


class OursPopulation:
    """``size`` SMERL members (Ours' config, seeds 0..size-1, each with its own environment)
    trained as one agents.Population: one batched policy forward and one batched update per
    population step. ``run(steps)`` takes ``steps`` agent-steps (steps // size population
    steps), so rates are per agent-step, comparable with one agent's."""

    def __init__(self, task: str, bf16: bool, size: int, device: str = "auto"):
        from agents.population import Population

        self.size = size
        self.episode_steps = configs.EPISODE_STEPS[task]
        cfg = agents.method_config(
            "smerl", r_sac=1e6, bf16=bf16, learning_starts=LEARNING_STARTS, num_threads=1,
            max_episode_steps=self.episode_steps, buffer_episodes=200, device=device, **NET)
        members, self.loops = [], []
        for seed in range(size):
            env = tasks.load(task, seed=seed)
            members.append(agents.DiversityAgent(env.observation_spec(), env.action_spec(), cfg,
                                                 seed=seed))
            self.loops.append(EnvironmentLoop(env, members[-1]))
        self.population = Population(members)

    def warm_up(self) -> None:
        for _ in range(LEARNING_STARTS + self.episode_steps + 100):
            self.population.step(self.loops)
        assert all(m.num_updates > 0 for m in self.population.members)

    def run(self, steps: int) -> None:
        for _ in range(max(steps // self.size, 1)):
            self.population.step(self.loops)


class SB3:
    """Stable-Baselines3 SAC on the same task through tasks.gym (shimmy)."""

    def __init__(self, task: str, seed: int = 0, device: str = "auto"):
        import stable_baselines3 as sb3

        import tasks.gym
        self.model = sb3.SAC(
            "MlpPolicy", tasks.gym.make(task, seed=seed), learning_starts=LEARNING_STARTS,
            batch_size=NET["batch_size"], buffer_size=200_000, train_freq=1, gradient_steps=1,
            policy_kwargs=dict(net_arch=list(NET["hidden_sizes"])), seed=seed, device=device,
            verbose=0)
        # No outputs (SB3's default logger makes a /tmp/SB3-<date> folder at every learn()).
        self.model.set_logger(sb3.common.logger.Logger(folder=None, output_formats=[]))

    def warm_up(self) -> None:
        self.run(LEARNING_STARTS + 200)

    def run(self, steps: int) -> None:
        self.model.learn(steps, reset_num_timesteps=False, log_interval=10**9)


def make_trainer(name: str, task: str, device: str = "auto"):
    """``device``: "auto" (CUDA when present, for ours and SB3 alike), "cpu" or "cuda"."""
    if name == "ours-fp32":
        return Ours(task, bf16=False, device=device)
    if name == "ours-bf16":
        return Ours(task, bf16=True, device=device)
    if name == "sb3-sac":
        return SB3(task, device=device)
    if name.startswith("ours-pop"):  # ours-pop<N>-fp32 / ours-pop<N>-bf16
        size, precision = name[len("ours-pop"):].split("-")
        return OursPopulation(task, bf16=precision == "bf16", size=int(size), device=device)
    raise ValueError(name)


def burst_steps(name: str, burst: int) -> int:
    """Agent-steps a trainer's ``run(burst)`` takes (a population: whole population steps)."""
    if name.startswith("ours-pop"):
        size = int(name[len("ours-pop"):].split("-")[0])
        return max(burst // size, 1) * size
    return burst


def timed(fn, *args) -> tuple[float, float]:
    w, c = time.perf_counter(), time.process_time()
    fn(*args)
    return time.perf_counter() - w, time.process_time() - c


# ------------------------------------------------------------------------------ sections
def section_train(args) -> dict:
    torch.set_num_threads(1)
    names = ["ours-fp32", "ours-bf16", "sb3-sac"]
    names += [f"ours-pop{n}-{p}" for n in args.pop_sizes for p in ("fp32", "bf16")]
    trainers = {}
    for name in names:
        trainers[name] = make_trainer(name, args.task, args.device)
        trainers[name].warm_up()
    wall = {n: [] for n in names}
    cpu = {n: [] for n in names}
    for _ in range(args.rounds):
        for name in names:
            steps = burst_steps(name, args.burst)
            w, c = timed(trainers[name].run, args.burst)
            wall[name].append(steps / w)
            cpu[name].append(steps / c)
    net = "x".join(map(str, NET["hidden_sizes"]))
    print(f"\n[train] {args.task}, {net} ({len(NET['hidden_sizes'])} layers), batch "
          f"{NET['batch_size']}, 1 update/step, 1 thread; "
          f"{args.rounds} interleaved rounds of {args.burst} steps (median)")
    print(f"CPU: {cpu_info.describe()}; native bf16: "
          f"{'yes' if cpu_info.has_native_bf16() else 'no (bf16 is emulated: much slower)'}")
    print("(a population's figures are agent-steps: its members' env steps together)")
    print(f"{'config':<17} {'steps/s wall':>13} {'steps/s CPU':>12} {'x SB3 wall':>11} "
          f"{'x SB3 CPU':>10} {'1M steps, h':>12}")
    out = {}
    for name in names:
        rw = statistics.median(a / b for a, b in zip(wall[name], wall["sb3-sac"], strict=True))
        rc = statistics.median(a / b for a, b in zip(cpu[name], cpu["sb3-sac"], strict=True))
        out[name] = dict(wall=statistics.median(wall[name]), cpu=statistics.median(cpu[name]),
                         ratio_wall=rw, ratio_cpu=rc)
        out[name]["hours_per_million_steps"] = 1e6 / out[name]["wall"] / 3600
        print(f"{name:<17} {out[name]['wall']:>13.1f} {out[name]['cpu']:>12.1f} {rw:>11.2f} "
              f"{rc:>10.2f} {out[name]['hours_per_million_steps']:>12.1f}")
    return out


def gemm_worker(seconds: float) -> dict:
    """A pure 256x256x256 fp32 GEMM loop for ``seconds``: the machine's own ceiling for
    GEMM-bound work run side by side (two vCPUs that share a physical core or its power budget
    cannot give 2x)."""
    x, w = torch.randn(256, 256), torch.randn(256, 256)
    n, w0, c0 = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - w0 < seconds:
        for _ in range(20):
            x @ w
        n += 20
    return dict(steps=n, wall=time.perf_counter() - w0, cpu=time.process_time() - c0)


def worker_main(args) -> None:
    """One process of the parallel section: warm up, then train for --seconds (or, for
    ``--worker gemm``, run the GEMM loop)."""
    torch.set_num_threads(1)
    if args.worker == "gemm":
        print(json.dumps(gemm_worker(args.seconds / 4)))
        return
    trainer = make_trainer(args.worker, args.task, args.device)
    trainer.warm_up()
    steps, w0, c0 = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - w0 < args.seconds:
        trainer.run(100)
        steps += 100
    w, c = time.perf_counter() - w0, time.process_time() - c0
    print(json.dumps(dict(steps=steps, wall=w, cpu=c)))


def _spawn(args, n: int, worker: str = "ours-fp32") -> list[dict]:
    cmd = [sys.executable, os.path.abspath(__file__), "--task", args.task, "--worker",
           worker, "--seconds", str(args.seconds), "--device", args.device]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True) for _ in range(n)]
    return [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]


def section_parallel(args) -> dict:
    one = _spawn(args, 1)[0]
    two = _spawn(args, 2)
    rate1 = one["steps"] / one["wall"]
    rates2 = [r["steps"] / r["wall"] for r in two]
    print(f"\n[parallel] ours-fp32 on {args.task}, {args.seconds:.0f} s of training per process")
    print(f"one process alone:     {rate1:7.1f} steps/s wall ({one['steps'] / one['cpu']:.1f} "
          f"per CPU-s)")
    for i, (r, rate) in enumerate(zip(two, rates2, strict=True)):
        print(f"side by side, run {i}:  {rate:7.1f} steps/s wall ({r['steps'] / r['cpu']:.1f} "
              f"per CPU-s)")
    cpu1 = one["steps"] / one["cpu"]
    cpu2 = [r["steps"] / r["cpu"] for r in two]
    print(f"total of two / one:    {sum(rates2) / rate1:7.2f}x wall "
          f"({sum(cpu2) / cpu1:.2f}x per CPU-s: what two free cores would give)")
    g1 = _spawn(args, 1, "gemm")[0]
    g2 = _spawn(args, 2, "gemm")
    gemm_ratio = sum(r["steps"] / r["wall"] for r in g2) / (g1["steps"] / g1["wall"])
    flops = 2 * 256 ** 3 / 1e9
    print(f"machine ceiling, a pure fp32 GEMM loop: alone {g1['steps'] / g1['wall'] * flops:.0f} "
          f"GFLOP/s, side by side "
          + " + ".join(f"{r['steps'] / r['wall'] * flops:.0f}" for r in g2)
          + f" GFLOP/s: {gemm_ratio:.2f}x")
    return dict(one=rate1, two=rates2, ratio=sum(rates2) / rate1, cpu_one=cpu1, cpu_two=cpu2,
                cpu_ratio=sum(cpu2) / cpu1, gemm_ratio=gemm_ratio)


GEMM_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")


def section_profile(args) -> dict:
    """torch.profiler over 100 training steps of each trainer: time in GEMMs vs the rest."""
    from torch.profiler import ProfilerActivity, profile

    torch.set_num_threads(1)
    print(f"\n[profile] {args.task}, 100 training steps each (torch.profiler, CPU); ms per step")
    print(f"{'config':<10} {'ms/step':>8} {'GEMM ms':>8} {'rest ms':>8} {'GEMM calls':>11} "
          f"{'aten calls':>11}")
    out = {}
    for name in ("ours-fp32", "ours-bf16", "sb3-sac"):
        trainer = make_trainer(name, args.task, args.device)
        trainer.warm_up()
        trainer.run(200)
        _, cpu = timed(trainer.run, 300)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            trainer.run(100)
        events = prof.key_averages()
        gemm = sum(e.self_cpu_time_total for e in events if e.key in GEMM_OPS) / 100 / 1e3
        ms = cpu / 300 * 1e3  # unprofiled CPU time per step
        out[name] = dict(
            ms_per_step=ms, gemm_ms=gemm,
            gemm_calls=sum(e.count for e in events if e.key in GEMM_OPS) / 100,
            aten_calls=sum(e.count for e in events if e.key.startswith("aten::")) / 100)
        print(f"{name:<10} {ms:>8.2f} {gemm:>8.2f} {ms - gemm:>8.2f} "
              f"{out[name]['gemm_calls']:>11.0f} {out[name]['aten_calls']:>11.0f}")
    return out


def _untrained_policy(task: str):
    env = tasks.load(task, seed=0)
    cfg = agents.method_config("smerl", r_sac=1e6, num_threads=1, buffer_size=1, device="cpu",
                               max_episode_steps=configs.EPISODE_STEPS[task])
    return agents.DiversityAgent(env.observation_spec(), env.action_spec(), cfg, seed=0)


def _make_env(task: str, perturbation: str, level: float, seed: int):
    return tasks.load(task, perturbation=perturbation, level=level, seed=seed)


def section_eval(args) -> dict:
    grid = tasks.levels(args.task, "force")
    if args.eval_levels:
        grid = grid[:args.eval_levels]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.perf_counter()
    result = evaluation.evaluate_perturbation(
        functools.partial(_make_env, args.task, "force"), grid,
        make_policy=functools.partial(_untrained_policy, args.task), workers=2,
        max_batch=args.eval_batch)
    wall = time.perf_counter() - w0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    steps = result["env_steps"]
    print(f"\n[eval] evaluate_perturbation {args.task}/force, {len(grid)} levels, workers=2, "
          f"max_batch={args.eval_batch}, untrained 2x256 agent")
    print(f"{steps} env steps in {wall:.1f} s: {steps / wall:,.0f} env steps/s wall "
          f"({steps / cpu:,.0f} per worker CPU-s; incl. process start-up)")
    return dict(steps=steps, wall=wall, cpu=cpu, rate=steps / wall)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="cheetah_goal")
    parser.add_argument("--device", default="auto",
                        help="auto (CUDA when present, ours and SB3 alike), cpu or cuda")
    parser.add_argument("--burst", type=int, default=250)
    parser.add_argument("--net", default="2x256", choices=["2x256", "paper"],
                        help="network sizes and batch of every trainer: 2x256 and 256, or the "
                        "task's paper values (nav2d: 2x32, batch 128)")
    parser.add_argument("--pop-sizes", default="1,3,5,15",
                        help="train section: populations of these sizes (ours-pop<N>-fp32 and "
                        "-bf16); '' for none")
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--seconds", type=float, default=40.0)
    parser.add_argument("--eval-levels", type=int, default=0, help="0: the whole grid")
    parser.add_argument("--eval-batch", type=int, default=8,
                        help="max_batch of the evaluation's lock-step batches")
    parser.add_argument("--sections", default="train,parallel,eval",
                        help="comma-separated: train, parallel, eval, profile")
    parser.add_argument("--json", default="", help="also write the figures to this file")
    parser.add_argument("--worker", default="", help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.pop_sizes = [int(n) for n in args.pop_sizes.split(",") if n]
    if args.net == "paper" and args.task == "nav2d":
        NET.update(hidden_sizes=agents.PAPER_NAV2D["hidden_sizes"],
                   batch_size=agents.PAPER_NAV2D["batch_size"])
    if args.worker:
        worker_main(args)
        return
    load = os.getloadavg()
    print(f"{cpu_info.describe()}, {os.cpu_count()} CPUs, torch "
          f"{torch.__version__}, device "
          f"{agents.DiversityConfig(device=args.device).resolved_device()}, "
          f"load average before {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    figures = {"cpu": {**cpu_info.signature(), "native_bf16": cpu_info.has_native_bf16()}}
    for section in args.sections.split(","):
        figures[section] = {"train": section_train, "parallel": section_parallel,
                            "eval": section_eval, "profile": section_profile}[section](args)
    load = os.getloadavg()
    print(f"\nload average after {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    figures["load_after"] = load
    if args.json:
        with open(args.json, "w") as f:
            json.dump(figures, f, indent=1, default=float)


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
