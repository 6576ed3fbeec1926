"""Fault injection: training killed (SIGKILL) at random points, some inside checkpoint writes,
and resumed each time, ends with the same policy bytes, metrics and final returns as a run that
was never interrupted.

Kills land inside a write through ``SMERL_DMC_FAULT_SLEEP_IN_WRITE`` (smerl_dmc.files): every
atomic write then sleeps between writing its temporary file and renaming it, so a poll that sees
``checkpoints/.latest.pt.*.tmp`` kills the process in the middle of that write.
"""

import glob
import json
import os
import random
import signal
import subprocess
import sys
import time

from test_launchers import ROOT, launch, read_metrics

from smerl_dmc import files

CONFIG = {"total_steps": 2000, "checkpoint_every": 100, "log_every": 50, "final_episodes": 1,
          "r_sac_episodes": 1, "agent.learning_starts": 100, "agent.batch_size": 16,
          "agent.r_sac": -10.0, "eval.workers": 1}
ARGS = ["--task=nav2d", "--method=smerl", "--seed=1", "--progress=false"]
KILLS = 10


def _start(workdir, log, slow_writes):
    env = dict(os.environ, MUJOCO_GL="disable", OMP_NUM_THREADS="1",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    if slow_writes:
        env[files.FAULT_SLEEP_ENV] = "0.2"
    cmd = [sys.executable, "-m", "launchers.train", *ARGS, f"--workdir={workdir}", "--resume",
           *[f"--config.{k}={v}" for k, v in CONFIG.items()]]
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=open(log, "w"))


def _signature(path):
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_mtime_ns


def _wait(predicate, proc, timeout=120.0):
    """Polls ``predicate`` every 5 ms until it holds (True) or ``proc`` ends (False)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if predicate():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.005)
    raise AssertionError("training made no progress in time")


def _lock_taken(workdir, proc):
    """The run's lock file names ``proc``: it has built everything and started training."""
    def holds():
        try:
            with open(os.path.join(workdir, ".lock")) as f:
                return f.read().split()[:1] == [str(proc.pid)]
        except FileNotFoundError:
            return False
    return holds


def test_random_kills_and_resumes_equal_an_uninterrupted_run(tmp_path):
    straight = str(tmp_path / "straight")
    launch("train", *ARGS, f"--workdir={straight}", config=CONFIG)

    killed = str(tmp_path / "killed")
    ckpt_dir = os.path.join(killed, "checkpoints")
    latest = os.path.join(ckpt_dir, "latest.pt")
    temps = os.path.join(ckpt_dir, ".latest.pt.*.tmp")
    rng = random.Random(0)
    kills, in_write, attempt = 0, 0, 0
    while kills < KILLS:
        attempt += 1
        assert attempt < 4 * KILLS, "the run kept finishing before it could be killed"
        proc = _start(killed, tmp_path / f"attempt{attempt}.log", slow_writes=True)
        if kills % 2 == 0:
            # inside a checkpoint write, once this process has written one (so it progresses)
            before = _signature(latest)
            if not _wait(lambda before=before: _signature(latest) != before, proc):
                continue
            if not _wait(lambda: bool(glob.glob(temps)), proc):
                continue
        else:
            # at a random point of training
            if not _wait(_lock_taken(killed, proc), proc):
                continue
            time.sleep(rng.uniform(0.0, 0.8))
        if proc.poll() is not None:
            continue
        writing = bool(glob.glob(temps))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert not os.path.exists(os.path.join(killed, "final.json")), "killed after the end"
        kills += 1
        in_write += writing and bool(glob.glob(temps))  # a temporary file was left behind
    assert in_write >= KILLS // 2, f"only {in_write} kills landed inside a checkpoint write"

    log = tmp_path / "last.log"
    proc = _start(killed, log, slow_writes=False)
    assert proc.wait(timeout=300) == 0, log.read_text()
    messages = "".join(p.read_text() for p in tmp_path.glob("*.log"))
    assert "removed .latest.pt." in messages  # the killed writes' temporary files were cleaned
    assert "taking it over" in messages       # the killed runs' locks were taken over

    with open(os.path.join(straight, "checkpoints", "policy.pt"), "rb") as a, \
            open(os.path.join(killed, "checkpoints", "policy.pt"), "rb") as b:
        assert a.read() == b.read()
    assert read_metrics(os.path.join(killed, "metrics.csv")) == \
        read_metrics(os.path.join(straight, "metrics.csv"))
    finals = [json.load(open(os.path.join(d, "final.json"))) for d in (straight, killed)]
    for final in finals:
        final.pop("wall_time")
        final.pop("code_starts")  # one entry per (re)start: the killed run's history
    assert finals[0] == finals[1]
    left = [p for d in (killed, ckpt_dir) for p in os.listdir(d) if files.is_temp_name(p)]
    assert left == []
