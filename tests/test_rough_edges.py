"""The rough cases a new user hit, each run for real once: collect's incomplete runs and full
disks, Ctrl-C in train, a damaged metrics.csv, two reports into one directory, too many
evaluation workers, unwritable output paths found after the work, a finished run without its
policy, the Gymnasium wrapper's reset options and steps after the end, population's missing
member list and lock takeover notes that say what is true (docs/errors.md)."""

import gzip
import json
import os
import re
import resource
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np
import pytest
from test_launchers import ROOT, TINY, launch
from test_report import write_run
from test_run_safety import SAC, _set, _snapshot, _train_until, error_line

from launchers import common

ENV = dict(os.environ, MUJOCO_GL="disable", OMP_NUM_THREADS="1",
           PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
DEAD_PID = 99_999_999  # above Linux's pid_max (4194304): never a running process


def run_module(module, *args, preexec_fn=None, env=None, timeout=300):
    """``python -m launchers.<module> *args``: a real process where the test needs one (a
    ``preexec_fn`` limiting it, an environment of its own), otherwise in this process."""
    if preexec_fn is None and env is None:
        return launch(module, *args, check=False)
    return subprocess.run([sys.executable, "-m", f"launchers.{module}", *args], cwd=ROOT,
                          env=env or ENV, capture_output=True, text=True, timeout=timeout,
                          preexec_fn=preexec_fn)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A finished tiny nav2d SAC run (policy.pt, latest.pt at its last step, final.json)."""
    wd = str(tmp_path_factory.mktemp("runs") / "sac-s0")
    launch("train", *SAC, f"--workdir={wd}", config=TINY)
    return wd


def _copy_run(src, dst):
    shutil.copytree(src, dst)
    return str(dst)


def _unwritable_dir():
    """A directory no one may create files in, root included (sysfs), or None."""
    for d in ("/sys/kernel", "/sys"):
        if os.path.isdir(d):
            try:
                fd, tmp = tempfile.mkstemp(dir=d)
            except OSError:
                return d
            os.close(fd)
            os.unlink(tmp)
    return None


# launchers.collect: incomplete runs are skipped and named; final.json is copied last ----------

def _fake_run(root, name, *, policy=b"weights", final=True):
    wd = root / name
    (wd / "checkpoints").mkdir(parents=True)
    (wd / "config.json").write_text(json.dumps({"task": "nav2d", "method": "sac", "seed": 0,
                                                 "agent": {}}))
    (wd / "metrics.csv").write_text("row,episode,env_steps,task_return,latent,gate_open\n"
                                    "episode,1,100,-7.5,0,0\n")
    (wd / "checkpoints" / "latest.pt").write_bytes(b"replay buffer")
    if policy is not None:
        (wd / "checkpoints" / "policy.pt").write_bytes(policy)
    if final:
        (wd / "final.json").write_text(json.dumps({"env_steps": 100, "latent_returns": [-7.0]}))
    return wd


def test_collect_skips_and_names_a_finished_run_without_its_policy(tmp_path):
    root, out = tmp_path / "runs", tmp_path / "results"
    _fake_run(root, "sac-s0")
    _fake_run(root, "sac-s1", policy=None)  # final.json, but no policy.pt
    (root / "logs").mkdir()
    (root / "logs" / "sac-s1.log").write_text("log")
    proc = run_module("collect", f"--root={root}", f"--out={out}")
    line = error_line(proc, code=1)
    assert "1 finished run is incomplete and was not collected: sac-s1" in line
    skipped = [x for x in proc.stderr.splitlines() if x.startswith("skipped ")]
    assert skipped == [f"skipped sac-s1: final.json is there but checkpoints/policy.pt is "
                       f"missing; launchers.train --workdir={root}/sac-s1 --resume rebuilds "
                       "policy.pt from checkpoints/latest.pt"]
    assert "incomplete, skipped: sac-s1" in proc.stderr
    assert not (out / "sac-s1").exists() and not (out / "logs" / "sac-s1.log").exists()
    assert (out / "sac-s0" / "final.json").exists()
    assert (out / "sac-s0" / "checkpoints" / "policy.pt").read_bytes() == b"weights"


def test_collect_copies_final_json_last_so_a_full_disk_leaves_no_finished_looking_run(
        tmp_path):
    """RLIMIT_FSIZE stands in for a full disk: policy.pt does not fit."""
    root, out = tmp_path / "runs", tmp_path / "results"
    _fake_run(root, "sac-s0", policy=os.urandom(256 * 1024))
    limit = 64 * 1024

    def small_disk():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    proc = run_module("collect", f"--root={root}", f"--out={out}", preexec_fn=small_disk)
    line = error_line(proc, code=1)
    assert f"{out}/sac-s0/checkpoints/policy.pt: File too large" in line
    assert not (out / "sac-s0" / "final.json").exists()
    assert [n for n in os.listdir(out / "sac-s0" / "checkpoints")] == []  # no temporary file
    # with room again, the same command completes it, final.json included
    proc = run_module("collect", f"--root={root}", f"--out={out}")
    assert proc.returncode == 0, proc.stderr
    assert (out / "sac-s0" / "final.json").exists()
    with gzip.open(out / "sac-s0" / "metrics.csv.gz", "rt") as f:
        assert f.read() == (root / "sac-s0" / "metrics.csv").read_text()


# launchers.train: Ctrl-C, a damaged metrics.csv, a finished run without policy.pt -------------

def test_ctrl_c_says_where_resume_continues_and_exits_130(tmp_path):
    wd = tmp_path / "run"
    config = {**TINY, "total_steps": 2000, "checkpoint_every": 100, "log_every": 100}
    env = dict(ENV, SMERL_DMC_FAULT_SLEEP_IN_WRITE="0.3")  # each checkpoint write lasts 0.3 s
    cmd = [sys.executable, "-m", "launchers.train", *SAC, f"--workdir={wd}",
           *[f"--config.{k}={v}" for k, v in config.items()]]
    # (a pytest-xdist worker ignores SIGINT and a child inherits that, so Python would install
    # no KeyboardInterrupt handler: the child gets SIGINT's default disposition back, as a
    # command started from a terminal has it)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.time() + 120
        while not (wd / "checkpoints" / "latest.pt").exists() and time.time() < deadline \
                and proc.poll() is None:
            time.sleep(0.02)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    last = err.strip().splitlines()[-1]
    m = re.fullmatch(r"interrupted at step (\d+); --resume continues from step (\d+) "
                     rf"\(launchers.train --workdir={re.escape(str(wd))} --resume\)", last)
    assert m, err
    at, ckpt = int(m[1]), int(m[2])
    assert 100 <= ckpt <= at < 2000 and ckpt % 100 == 0
    assert open(wd / ".lock").read() == ""  # released cleanly
    resumed = launch("train", f"--workdir={wd}", "--resume")
    assert f"{wd}: resuming at step {ckpt}" in resumed.stderr
    assert json.load(open(wd / "final.json"))["env_steps"] == 2000


@pytest.fixture(scope="module")
def unfinished_run(tmp_path_factory):
    """A run stopped at step 400 (its checkpoint there), as a kill would leave it."""
    from launchers import configs

    config = configs.get_config("nav2d", "sac")
    for key, value in TINY.items():
        _set(config, key, value)
    wd = str(tmp_path_factory.mktemp("unfinished") / "run")
    _train_until(wd, 400, config)
    return wd


def test_a_garbage_line_in_metrics_csv_is_named_with_its_line_number(unfinished_run, tmp_path):
    wd = _copy_run(unfinished_run, tmp_path / "run")
    path = os.path.join(wd, "metrics.csv")
    lines = open(path).read().splitlines(keepends=True)
    for garbage, message in (
            ("garbage here\n", "line 4 is not a metrics row (1 field, the header has "),
            (lines[2].replace(lines[2].split(",")[2], "xyz", 1),
             "line 4 is not a metrics row (env_steps is 'xyz', not a step count")):
        open(path, "w").write("".join(lines[:3] + [garbage] + lines[3:]))
        before = _snapshot(wd)
        proc = launch("train", f"--workdir={wd}", "--resume", check=False)
        line = error_line(proc, code=2)
        assert line.startswith(f"error: {path}, {message}"), line
        assert "repair or delete that line and --resume again" in line
        assert _snapshot(wd) == before  # refused before anything was written


def test_a_last_line_cut_short_by_an_interrupted_write_is_dropped_on_resume(unfinished_run,
                                                                            tmp_path):
    wd = _copy_run(unfinished_run, tmp_path / "run")
    path = os.path.join(wd, "metrics.csv")
    whole = open(path).read()
    open(path, "w").write(whole + "episode,9,45")  # a full disk cut this row short
    proc = launch("train", f"--workdir={wd}", "--resume")
    assert f"{wd}: resuming at step 400" in proc.stderr
    assert json.load(open(os.path.join(wd, "final.json")))["env_steps"] == TINY["total_steps"]


def test_a_finished_run_without_policy_pt_gets_it_back_from_latest_pt(trained, tmp_path):
    wd = _copy_run(trained, tmp_path / "run")
    policy = os.path.join(wd, "checkpoints", "policy.pt")
    original = open(policy, "rb").read()
    os.unlink(policy)
    proc = launch("train", f"--workdir={wd}", "--resume")
    assert (f"{wd}: {policy} was missing; rebuilt it from {wd}/checkpoints/latest.pt (env step "
            f"{TINY['total_steps']}, the run's last state)") in proc.stderr
    assert open(policy, "rb").read() == original  # the same networks, the same bytes
    assert "already trained" in launch("train", f"--workdir={wd}", "--resume").stderr
    # without latest.pt there is nothing to rebuild it from: say how to recover
    os.unlink(policy)
    os.unlink(os.path.join(wd, "checkpoints", "latest.pt"))
    proc = launch("train", f"--workdir={wd}", "--resume", check=False)
    line = error_line(proc, code=2)
    assert f"its trained policy {policy} is missing and there is no" in line
    assert "put back" in line and "launchers.collect copies it" in line
    assert not os.path.exists(policy)


def test_a_finished_run_whose_latest_pt_is_not_its_last_state_is_refused(trained,
                                                                         unfinished_run,
                                                                         tmp_path):
    wd = _copy_run(trained, tmp_path / "run")
    os.unlink(os.path.join(wd, "checkpoints", "policy.pt"))
    shutil.copy(os.path.join(unfinished_run, "checkpoints", "latest.pt"),
                os.path.join(wd, "checkpoints", "latest.pt"))  # a step-400 checkpoint
    proc = launch("train", f"--workdir={wd}", "--resume", check=False)
    line = error_line(proc, code=2)
    assert "was written at env step 400, not at the end of training" in line
    assert not os.path.exists(os.path.join(wd, "checkpoints", "policy.pt"))


# launchers.report: one report per --out; report.md last; files named; paths checked first -----

def _report_runs(root):
    dirs = []
    for seed in (0, 1):
        dirs.append(write_run(root, f"nav2d-sac-s{seed}", task="nav2d", method="sac", seed=seed,
                              reported=[1.0, 2.0, 3.0], select_means=[[0.0]] * 3,
                              perturbation="wall", config={"format": "smerl_dmc.run/1"}))
    return dirs


def test_two_reports_into_one_out_the_second_is_refused(tmp_path):
    from launchers import report as launchers_report

    dirs = _report_runs(tmp_path / "runs")
    out = tmp_path / "out"
    with launchers_report.output_lock(str(out)):  # a report writing into out right now
        proc = run_module("report", f"--runs={','.join(dirs)}", f"--out={out}",
                          "--bootstrap_reps=20")
        line = error_line(proc, code=2)
        assert f"--out {out} is in use by another launchers.report (pid {os.getpid()})" in line
        assert sorted(os.listdir(out)) == [".report.lock"]  # it wrote nothing
    # a report killed while writing left its pid in the lock: the next one takes it over
    (out / ".report.lock").write_text(f"{DEAD_PID} {socket.gethostname()}\n")
    proc = run_module("report", f"--runs={','.join(dirs)}", f"--out={out}",
                      "--bootstrap_reps=20")
    assert proc.returncode == 0, proc.stderr
    assert (f"note: {out}: the previous launchers.report (pid {DEAD_PID}) ended without "
            f"releasing its output directory (killed or crashed: pid {DEAD_PID} is not "
            "running); taking it over") in proc.stderr
    assert (out / "report.md").exists() and (out / ".report.lock").read_text() == ""


def test_a_full_disk_during_a_report_names_the_file_and_leaves_no_report_md(tmp_path):
    dirs = _report_runs(tmp_path / "runs")
    out = tmp_path / "out"
    limit = 8 * 1024  # the tables fit, a figure does not

    def small_disk():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    proc = run_module("report", f"--runs={','.join(dirs)}", f"--out={out}",
                      "--bootstrap_reps=20", preexec_fn=small_disk)
    line = error_line(proc, code=1)
    assert f"error: {out}/" in line and ".png: File too large" in line
    assert not (out / "report.md").exists()  # written last: no report.md of half a report
    assert not [n for n in os.listdir(out) if n.endswith(".tmp")]


def test_an_output_path_under_a_file_is_exit_2_before_any_work(trained, tmp_path):
    somefile = tmp_path / "somefile"
    somefile.write_text("x")
    dirs = _report_runs(tmp_path / "runs")
    proc = run_module("report", f"--runs={','.join(dirs)}", f"--out={somefile}/x")
    assert f"--out: {somefile}/x is under {somefile}, a file, not a directory" in \
        error_line(proc, code=2)
    wd = _copy_run(trained, tmp_path / "run")
    open(os.path.join(wd, "eval"), "w").write("not a directory")
    proc = run_module("evaluate", f"--workdir={wd}", "--perturbation=wall")
    line = error_line(proc, code=2)
    assert f"cannot write the evaluation: {wd}/eval is a file, not a directory" in line
    assert "[eval" not in proc.stderr  # no level was evaluated first


def test_an_unwritable_output_directory_is_found_before_any_work(trained, tmp_path,
                                                                 monkeypatch):
    from launchers import evaluate
    from launchers import report as launchers_report
    from smerl_dmc import evaluation
    from smerl_dmc import report as smerl_report

    blocked = _unwritable_dir()
    if blocked is None:
        pytest.skip("no directory here refuses new files to this user")

    def never(*args, **kwargs):
        raise AssertionError("the work started before the output directory was checked")

    monkeypatch.setattr(evaluation, "evaluate_perturbation", never)
    monkeypatch.setattr(smerl_report, "make_report", never)
    wd = _copy_run(trained, tmp_path / "run")
    os.symlink(blocked, os.path.join(wd, "eval"))  # the run's eval/ refuses new files
    with pytest.raises(OSError) as err:
        evaluate.evaluate(wd, "wall", progress=False)
    assert err.value.filename == os.path.join(wd, "eval") and err.value.strerror
    dirs = _report_runs(tmp_path / "runs")
    with pytest.raises(OSError) as err:
        launchers_report.make(dirs, os.path.join(blocked, "report"), reps=20)
    assert err.value.filename == os.path.join(blocked, "report")


# launchers.evaluate: workers capped at the cores and the levels --------------------------------

def test_evaluation_workers_are_capped_at_the_cores_and_the_levels(trained, tmp_path, capsys,
                                                                   monkeypatch):
    from launchers import evaluate
    from smerl_dmc import evaluation

    asked = []

    class Stop(Exception):
        pass

    def record(*args, workers=None, **kwargs):
        asked.append(workers)
        raise Stop

    monkeypatch.setattr(evaluation, "evaluate_perturbation", record)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})  # two cores
    wd = _copy_run(trained, tmp_path / "run")
    for workers in (64, 2, 0):
        with pytest.raises(Stop):
            evaluate.evaluate(wd, "wall", workers=workers, progress=False)
    assert asked == [2, 2, 2]
    notes = [x for x in capsys.readouterr().err.splitlines() if x.startswith("note:")]
    assert notes == ["note: 64 evaluation workers capped at 2 (2 cores here and 13 levels to "
                     "evaluate)"]
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(64)))
    assert evaluate.resolve_workers(64, 13) == 13
    assert capsys.readouterr().err.strip() == ("note: 64 evaluation workers capped at 13 (13 "
                                               "levels to evaluate)")
    assert evaluate.resolve_workers(0, 13) == 13 and capsys.readouterr().err == ""


# tasks.gym: reset options and a step after the end ---------------------------------------------

def test_gym_reset_refuses_unknown_options_and_applies_the_level():
    pytest.importorskip("shimmy")
    import tasks
    import tasks.gym

    env = tasks.gym.make("nav2d", perturbation="barrier", level=0.0, seed=0)
    for options in ({"foo": 1}, {"level": 0.2, "foo": 1}):
        with pytest.raises(ValueError, match=r"unknown reset option\(s\) 'foo'; valid: level"):
            env.reset(options=options)
    with pytest.raises(ValueError, match="outside the range"):
        env.reset(options={"level": 5.0})
    with pytest.raises(ValueError, match="no perturbation"):
        tasks.gym.make("nav2d", seed=0).reset(options={"level": 0.2})
    env.reset(options={})  # gymnasium's check_env resets with options={}

    # {"level": 0.2} gives the episodes of an environment built at 0.2
    fresh = tasks.gym.make("nav2d", perturbation="barrier", level=0.2, seed=0)
    actions = [np.array([0.8, 0.8], np.float32)] * 30
    obs_a, _ = env.reset(seed=3, options={"level": 0.2})
    obs_b, _ = fresh.reset(seed=3)
    np.testing.assert_array_equal(obs_a, obs_b)
    for a in actions:
        np.testing.assert_array_equal(env.step(a)[0], fresh.step(a)[0])
    assert env.unwrapped._env.perturbation.level == 0.2
    # the level differs from the one built: the trajectory does too
    plain = tasks.gym.make("nav2d", perturbation="barrier", level=0.0, seed=0)
    plain.reset(seed=3)
    env.reset(seed=3)
    assert any(not np.array_equal(plain.step(a)[0], env.step(a)[0]) for a in actions)


def test_gym_step_after_the_episode_ended_warns_once_as_gymnasium_envs_do():
    pytest.importorskip("shimmy")
    from gymnasium.utils.env_checker import check_env

    import tasks.gym

    env = tasks.gym.make("nav2d", seed=0)
    env.reset(seed=0)
    action = np.zeros(2, np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning within the episode
        for _ in range(1000):
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    ended = "terminated" if terminated else "truncated"
    with pytest.warns(UserWarning, match=f"You are calling 'step\\(\\)' even though this "
                                         f"environment has already returned {ended} = True"):
        env.step(action)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.step(action)  # (a new episode of the dm_env began: no second warning)
        env.reset()
        env.step(action)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (its warnings about unbounded Box spaces)
        check_env(env.unwrapped)
        check_env(env)


# launchers.population and the locks' takeover notes --------------------------------------------

def test_population_with_a_missing_member_list_is_exit_2(tmp_path):
    proc = run_module("population", f"--members={tmp_path}/missing.json")
    assert f"--members {tmp_path}/missing.json does not exist" in error_line(proc, code=2)


@pytest.mark.parametrize("holder, says", [
    (lambda: f"{DEAD_PID} {socket.gethostname()}", f"(pid {DEAD_PID}) ended without releasing "
                                                   f"its lock (killed or crashed: pid "
                                                   f"{DEAD_PID} is not running)"),
    (lambda: f"{os.getpid()} {socket.gethostname()}", f"the lock file names pid {os.getpid()}, "
                                                      "which is still running but does not "
                                                      "hold the lock"),
    (lambda: "4242 another-host.example", "names pid 4242 on host another-host.example, which "
                                          "this machine cannot see"),
], ids=["not-running", "still-running", "another-host"])
def test_a_taken_over_sweep_lock_says_what_is_true_of_its_pid(tmp_path, capsys, holder, says):
    from launchers import sweep

    (tmp_path / ".sweep.lock").write_text(holder() + "\n")
    with sweep.holding(str(tmp_path)):
        with pytest.raises(common.UserError, match=f"another sweep or reproduce is running on "
                                                   f"{tmp_path} \\(pid {os.getpid()}\\)"):
            with sweep.holding(str(tmp_path)):
                pass
    err = capsys.readouterr().err
    assert says in err and err.count("note:") == 1 and "taking it over" in err
    assert (tmp_path / ".sweep.lock").read_text() == ""
    with sweep.holding(str(tmp_path)):  # a clean release leaves nothing to take over
        pass
    assert capsys.readouterr().err == ""


def test_a_run_lock_copied_with_its_directory_is_not_said_to_have_ended(tmp_path, capsys):
    from launchers import runs

    wd = tmp_path / "run"
    wd.mkdir()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (wd / ".lock").write_text(f"{live.pid} {socket.gethostname()}\n")
        with runs.RunLock(str(wd)):
            pass
        err = capsys.readouterr().err
        assert f"the lock file names pid {live.pid}, which is still running" in err
        assert "ended without releasing" not in err
    finally:
        live.kill()
        live.wait()
    (wd / ".lock").write_text(f"{live.pid} {socket.gethostname()}\n")  # now it has ended
    with runs.RunLock(str(wd)):
        pass
    assert (f"the previous training process (pid {live.pid}) ended without releasing the run "
            f"(killed or crashed: pid {live.pid} is not running)") in capsys.readouterr().err


@pytest.mark.parametrize("seed", ["x", 1.5, -1, 2**32, True])
def test_tasks_load_names_a_bad_seed(seed):
    import tasks

    with pytest.raises(ValueError, match=r"seed must be None, an integer in \[0, 2\*\*32\)"):
        tasks.load("nav2d", seed=seed)


def test_record_lists_each_choice_once(tmp_path):
    """nav2d's 'wall' is a perturbation and an evaluation condition: named once."""
    proc = subprocess.run(
        [sys.executable, "-m", "launchers.record",
         f"--workdir={os.path.join(ROOT, 'results', 'nav2d_paper', 'smerl-s0')}",
         "--perturbation=bogus", f"--out={tmp_path / 'x.rrd'}"],
        capture_output=True, text=True, env={**os.environ, "MUJOCO_GL": "disable"}, cwd=ROOT)
    line = [x for x in proc.stderr.splitlines() if x.startswith("error:")][0]
    assert proc.returncode == 2
    valid = line.split("valid: ")[1].split(", ")
    assert len(valid) == len(set(valid)) and "wall" in valid


def test_an_interrupted_train_call_leaves_the_process_sigint_handler_as_it_was(tmp_path,
                                                                               monkeypatch):
    """train() ignores a second Ctrl-C only during its clean-up: a process that goes on (a test
    runner's worker, a notebook) keeps its own handler, and its children inherit no ignored
    SIGINT."""
    from launchers import configs, train

    config = common.apply_overrides(configs.get_config("nav2d", "sac"),
                                    {k: str(v) for k, v in TINY.items()})

    def interrupt(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(train.RunWriter, "at_stop", interrupt)
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(train.Interrupted, match="interrupted at step"):
        train.train(config, str(tmp_path / "run"), progress=False)
    assert signal.getsignal(signal.SIGINT) is before
