"""Run launcher commands as subprocesses, at most ``parallel`` at a time (one torch thread each).

One failing command is reported and does not stop the others. Each command's stdout/stderr goes
to its own log file; a line is printed as each one starts and ends. A job's ``then`` jobs (a run's
evaluations after its training) start once it has succeeded, ahead of the jobs still waiting, so
that a finished run's results come while the rest of the grid trains.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time


@dataclasses.dataclass
class Job:
    name: str
    argv: list[str]
    log: str
    returncode: int | None = None
    seconds: float = 0.0
    then: list[Job] = dataclasses.field(default_factory=list)  # run after it, if it succeeds


def wrapped(job: Job, wrap) -> Job:
    """A copy of ``job`` and of its ``then`` jobs with every argv passed through ``wrap``."""
    return Job(job.name, wrap(job.argv), job.log, then=[wrapped(j, wrap) for j in job.then])


def copy_results(done: Job, job: Job) -> None:
    """``done``'s return codes and times (and its ``then`` jobs') into ``job`` and its own."""
    job.returncode, job.seconds = done.returncode, done.seconds
    for a, b in zip(done.then, job.then, strict=True):
        copy_results(a, b)


def child_env() -> dict:
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "disable")
    env["OMP_NUM_THREADS"] = "1"
    env["MKL_NUM_THREADS"] = "1"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def run_jobs(jobs: list[Job], *, parallel: int | None = None, quiet: bool = False) -> list[Job]:
    parallel = max(1, parallel or os.cpu_count() or 1)
    pending = list(jobs)
    running: list[tuple[Job, subprocess.Popen, float, object]] = []
    env = child_env()
    while pending or running:
        while pending and len(running) < parallel:
            job = pending.pop(0)
            os.makedirs(os.path.dirname(os.path.abspath(job.log)), exist_ok=True)
            logf = open(job.log, "a")
            proc = subprocess.Popen(job.argv, stdout=logf, stderr=subprocess.STDOUT, env=env)
            running.append((job, proc, time.perf_counter(), logf))
            if not quiet:
                print(f"  started {job.name} (log: {job.log})", file=sys.stderr, flush=True)
        time.sleep(0.2)
        still = []
        for job, proc, t0, logf in running:
            rc = proc.poll()
            if rc is None:
                still.append((job, proc, t0, logf))
                continue
            logf.close()
            job.returncode, job.seconds = rc, time.perf_counter() - t0
            if not quiet:
                status = "done" if rc == 0 else f"FAILED (exit {rc}; see {job.log})"
                print(f"  {status}: {job.name} in {job.seconds:.0f}s", file=sys.stderr,
                      flush=True)
            if rc == 0:
                pending[:0] = job.then
        running = still
    return jobs


def launcher_argv(module: str, **flags) -> list[str]:
    argv = [sys.executable, "-m", f"launchers.{module}"]
    for key, value in flags.items():
        if value is None:
            continue
        if key == "config":
            argv.extend(f"--config.{k}={v}" for k, v in value.items())
        elif isinstance(value, bool):
            argv.append(f"--{key}" if value else f"--no{key}")
        else:
            argv.append(f"--{key}={value}")
    return argv
