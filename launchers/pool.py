"""Run launcher commands as subprocesses, at most ``parallel`` at a time (one torch thread each).

One failing command is reported and does not stop the others. Each command's stdout/stderr goes
to its own log file; a line is printed as each one starts and ends.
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
