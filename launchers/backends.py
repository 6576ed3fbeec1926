"""Where the commands of a grid of runs run: ``LocalBackend`` (a process pool on this machine)
or ``RayBackend`` (one Ray task per command, on a cluster or a local Ray). Both run the very same
command lines, each under ``launchers.with_parent`` (it dies with the process that started it),
so their outputs are the same; both start a job's ``then`` jobs once it has succeeded."""

from __future__ import annotations

import os
import sys

from launchers import common, pool

RAY_INSTALL = ("the ray backend needs Ray, which is not installed: pip install -e .[ray] "
               "(or pip install the ray pin of requirements.lock)")


def die_with_parent(argv: list[str], parent_pid: int) -> list[str]:
    return [sys.executable, "-m", "launchers.with_parent", str(parent_pid), *argv]


class LocalBackend:
    """launchers.pool: at most ``parallel`` subprocesses at a time."""

    name = "local"

    def __init__(self, parallel: int | None):
        self.parallel = max(1, parallel or os.cpu_count() or 1)

    def describe(self) -> str:
        return f"local pool, {self.parallel} at a time"

    def run(self, jobs: list[pool.Job]) -> None:
        pid = os.getpid()
        wrapped = [pool.wrapped(j, lambda argv: die_with_parent(argv, pid)) for j in jobs]
        pool.run_jobs(wrapped, parallel=self.parallel)
        for job, done in zip(jobs, wrapped, strict=True):
            pool.copy_results(done, job)

    def close(self) -> None:
        pass


def _ray_command(argv: list[str], log: str, env_overlay: dict) -> tuple[int, float, str]:
    """Body of the Ray task: the same subprocess the local backend runs (self-contained)."""
    import os
    import socket
    import subprocess
    import sys
    import time

    env = dict(os.environ)
    env.update(env_overlay)
    os.makedirs(os.path.dirname(log), exist_ok=True)
    wrapper = argv[:]  # [python, -m, launchers.with_parent, parent pid, python, -m, ...]
    wrapper[3] = str(os.getpid())
    for i in (0, 4):  # the driver's interpreter, or this node's when its path differs
        if not os.path.exists(wrapper[i]):
            wrapper[i] = sys.executable
    t0 = time.perf_counter()
    with open(log, "a") as f:
        proc = subprocess.Popen(wrapper, stdout=f, stderr=subprocess.STDOUT, env=env)
        try:
            rc = proc.wait()
        except BaseException:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
            raise
    return rc, time.perf_counter() - t0, socket.gethostname()


class RayBackend:
    """One Ray task (one CPU) per command; the task runs the same subprocess as the local pool."""

    name = "ray"

    def __init__(self, address: str | None, parallel: int | None, gpus_per_run: float = 0.0):
        ray = import_ray()
        import logging

        self.ray = ray
        self.address = address or os.environ.get("RAY_ADDRESS") or None
        kwargs = dict(logging_level=logging.WARNING, log_to_driver=False)
        self.cpus = max(1, parallel or os.cpu_count() or 1)
        try:
            if self.address:
                ray.init(address=self.address, **kwargs)
            else:
                ray.init(address="local", num_cpus=self.cpus, include_dashboard=False, **kwargs)
        except (ConnectionError, RuntimeError, ValueError) as e:
            where = self.address or "a local Ray"
            raise common.UserError(f"cannot start Ray ({where}): {e}") from None
        self.gpus = float(gpus_per_run)
        self.remote = ray.remote(num_cpus=1, num_gpus=self.gpus, max_retries=2)(_ray_command)
        env = pool.child_env()
        keys = ("MUJOCO_GL", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "PYTHONPATH", "PYTHONHASHSEED")
        self.env_overlay = {k: env[k] for k in keys if k in env}

    def describe(self) -> str:
        if self.address:
            return f"Ray cluster at {self.address}, one CPU per run"
        return f"local Ray with {self.cpus} CPUs, one CPU per run"

    def run(self, jobs: list[pool.Job]) -> None:
        ray = self.ray
        refs = {}

        def submit(job: pool.Job) -> None:
            argv = die_with_parent(job.argv, 0)
            refs[self.remote.remote(argv, os.path.abspath(job.log), self.env_overlay)] = job
            print(f"  submitted {job.name} (log: {job.log})", file=sys.stderr, flush=True)

        for job in jobs:
            submit(job)
        try:
            while refs:
                done, _ = ray.wait(list(refs), num_returns=1)
                for ref in done:
                    job = refs.pop(ref)
                    try:
                        job.returncode, job.seconds, host = ray.get(ref)
                    except ray.exceptions.RayError as e:
                        job.returncode, host = -1, "?"
                        first = str(e).strip().splitlines()[0] if str(e).strip() else repr(e)
                        with open(job.log, "a") as f:
                            f.write(f"\n[sweep] Ray task failed: {e}\n")
                        print(f"  Ray task of {job.name} failed: {first}", file=sys.stderr)
                    status = ("done" if job.returncode == 0
                              else f"FAILED (exit {job.returncode}; see {job.log})")
                    print(f"  {status}: {job.name} in {job.seconds:.0f}s on {host}",
                          file=sys.stderr, flush=True)
                    if job.returncode == 0:
                        for follow in job.then:
                            submit(follow)
        except BaseException:
            for ref in refs:
                ray.cancel(ref, force=True)
            raise

    def close(self) -> None:
        self.ray.shutdown()


def import_ray():
    try:
        import ray
    except ImportError:
        raise common.UserError(RAY_INSTALL) from None
    return ray


def define_flags(flags, parallel_help: str) -> None:
    """The backend flags of the launchers that run grids (sweep, reproduce)."""
    flags.DEFINE_enum("backend", "local", ["local", "ray"], "where runs run")
    flags.DEFINE_integer("parallel", None, parallel_help)
    flags.DEFINE_string("ray_address", None, "Ray cluster address (default $RAY_ADDRESS, else a "
                        "local Ray for this command)")
    flags.DEFINE_float("gpus_per_run", 0.0, "ray: GPUs per run")
    flags.DEFINE_enum("trainer", "train", ["train", "population"],
                      "train: one launchers.train process per run; population: compatible runs "
                      "(same task, K, sizes, shared hyper-parameters) in one launchers.population "
                      "process each, updated as one batch (RARL runs stay on train)")
    flags.DEFINE_integer("population_size", 15, "population: most members per process")


def population_size(FLAGS) -> int | None:
    """The largest population the flags ask for, or None for one process per run."""
    if FLAGS.trainer != "population":
        return None
    if FLAGS.population_size < 1:
        raise common.UserError(f"--population_size={FLAGS.population_size} is out of range; "
                               "valid: >= 1")
    return FLAGS.population_size


def from_flags(FLAGS):
    """The backend the flags of ``define_flags`` ask for (started: a Ray backend connects)."""
    if FLAGS.parallel is not None and FLAGS.parallel < 1:
        raise common.UserError(f"--parallel={FLAGS.parallel} is out of range; valid: >= 1 "
                               "(default: every core)")
    if FLAGS.backend == "ray":
        return RayBackend(FLAGS.ray_address, FLAGS.parallel, FLAGS.gpus_per_run)
    return LocalBackend(FLAGS.parallel)
