"""Runs that cannot lie: range checks before anything is written, one writer per run directory,
divergence caught, one-line errors, nonsense refused, and run-file hygiene (docs/errors.md)."""

import json
import math
import os
import re
import resource
import signal
import stat
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from test_launchers import ROOT, TINY, launch, read_metrics

from agents import DiversityConfig, method_config
from smerl_dmc import checkpoint, files
from smerl_dmc.loop import EnvironmentLoop, NonFiniteError

SAC = ["--task=nav2d", "--method=sac", "--seed=0", "--progress=false"]


def error_line(proc, code=2):
    """The one ``error:`` line a failed launcher printed last (library log lines aside), with
    no traceback."""
    lines = [line for line in proc.stderr.strip().splitlines() if line]
    errors = [line for line in lines if line.startswith("error: ")]
    assert proc.returncode == code and errors == lines[-1:], proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    return errors[0]


def popen_train(workdir, *args, config=None, slow_writes=None):
    env = dict(os.environ, MUJOCO_GL="disable", OMP_NUM_THREADS="1",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    if slow_writes:
        env[files.FAULT_SLEEP_ENV] = str(slow_writes)
    cmd = [sys.executable, "-m", "launchers.train", *args, f"--workdir={workdir}",
           *[f"--config.{k}={v}" for k, v in (config or {}).items()]]
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def wait_for_lock(workdir, proc, timeout=120):
    deadline = time.time() + timeout
    path = os.path.join(workdir, ".lock")
    while time.time() < deadline and proc.poll() is None:
        if os.path.exists(path) and open(path).read().split()[:1] == [str(proc.pid)]:
            return
        time.sleep(0.01)
    raise AssertionError(f"{proc.args} never took the lock")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    wd = str(tmp_path_factory.mktemp("runs") / "sac-s0")
    launch("train", *SAC, f"--workdir={wd}", config=TINY)
    return wd


# 1, 3, 4, 7: every count, interval and size is checked before anything is written ------------

@pytest.mark.parametrize("args, message", [
    (["--config.checkpoint_every=-5"], "config.checkpoint_every=-5 is out of range; valid: >= 1"),
    (["--config.log_every=0"], "config.log_every=0 is out of range; valid: >= 1"),
    (["--config.total_steps=0"], "config.total_steps=0 is out of range"),
    (["--config.total_steps=-100"], "config.total_steps=-100 is out of range"),
    (["--config.final_episodes=0"], "config.final_episodes=0 is out of range"),
    (["--config.r_sac_episodes=-1"], "config.r_sac_episodes=-1 is out of range"),
    (["--config.eval.n_select=0"], "config.eval.n_select=0 is out of range"),
    (["--config.eval.workers=-2"], "config.eval.workers=-2 is out of range; valid: >= 0"),
    (["--config.eval.force_mode=gentle"], "config.eval.force_mode='gentle'; valid: pulse"),
    (["--seed=-1"], "--seed=-1 is out of range; valid: 0..4294967295"),
    (["--config.agent.hidden_sizes=abc"], "hidden_sizes=('abc',) (positive integers)"),
    (["--config.agent.hidden_sizes=0,32"], "hidden_sizes=(0, 32)"),
    (["--config.agent.batch_size=0"], "batch_size=0"),
    (["--config.agent.buffer_size=0"], "buffer_size=0"),
    (["--config.agent.num_threads=-1"], "num_threads=-1"),
    (["--config.agent.r_sac=nan"], "r_sac='nan' (a finite number or None)"),
    (["--config.agent.learning_rate=inf"], "learning_rate=inf (a finite number)"),
    (["--config.agent=5"], "config.agent is a group of settings, not a value"),
])
def test_nonsense_is_refused_before_anything_is_written(tmp_path, args, message):
    wd = tmp_path / "run"
    proc = launch("train", *[a for a in SAC if not (args[0].startswith("--seed")
                                                   and a.startswith("--seed"))],
                  *args, f"--workdir={wd}", check=False)
    assert message in error_line(proc)
    assert not wd.exists()


def test_a_corrected_retry_is_never_refused(tmp_path):
    wd = tmp_path / "run"
    for args, bad in (([], {"log_every": 0}), ([], {"agent.hidden_sizes": "abc"}),
                      (["--method=smerl"], {"agent.r_sac": "nan"})):
        proc = launch("train", *SAC, *args, f"--workdir={wd}", config={**TINY, **bad},
                      check=False)
        assert "out of range" in error_line(proc) or "invalid DiversityConfig" in proc.stderr
        assert not wd.exists()
    proc = launch("train", "--task=nav2d", "--method=sac", "--seed=-1", f"--workdir={wd}",
                  config=TINY, check=False)
    error_line(proc)
    launch("train", *SAC, f"--workdir={wd}", config=TINY)  # the fixed command
    assert json.load(open(wd / "final.json"))["env_steps"] == TINY["total_steps"]


def test_train_refuses_a_workdir_that_is_a_file(tmp_path):
    path = tmp_path / "file"
    path.write_text("x")
    proc = launch("train", *SAC, f"--workdir={path}", check=False)
    assert f"--workdir {path} exists and is not a directory" in error_line(proc)
    assert path.read_text() == "x"


def test_diversity_config_refuses_values_of_the_wrong_kind():
    for bad in (dict(r_sac=float("nan")), dict(r_sac="nan"), dict(threshold=math.inf),
                dict(batch_size=True), dict(batch_size=2.5), dict(hidden_sizes=("a",)),
                dict(discriminator_hidden_sizes=(0,)), dict(gate="yes"),
                dict(observation_keys=(3,)), dict(alpha=float("nan"))):
        with pytest.raises(ValueError, match="invalid DiversityConfig values: " + next(iter(bad))):
            method_config("smerl", **bad)
    ok = DiversityConfig(batch_size=np.int64(8), r_sac=np.float64(-3.0), alpha=1)
    assert ok.batch_size == 8


def test_rarl_config_refuses_values_of_the_wrong_kind():
    import agents
    from launchers import configs

    base = configs.agent_config("cheetah_goal", "rarl")
    for bad, message in ((dict(max_kl=float("nan")), "max_kl=nan"),
                         (dict(hidden_sizes=("abc",)), "hidden_sizes=('abc',)"),
                         (dict(batch_size=2.5), "batch_size=2.5")):
        with pytest.raises(ValueError, match=r"invalid RarlConfig values: " + re.escape(message)):
            agents.RarlConfig.from_dict({**base, **bad})


def test_num_threads_zero_leaves_torchs_default(tmp_path):
    from launchers import configs, train

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        config = configs.get_config("nav2d", "sac")
        config.total_steps, config.final_episodes, config.r_sac_episodes = 50, 1, 1
        config.agent.num_threads = 0
        train.train(config, str(tmp_path / "zero"), progress=False)
        assert torch.get_num_threads() == 2
        config.agent.num_threads = 1
        train.train(config, str(tmp_path / "one"), progress=False)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


# 2: one writer per run directory -------------------------------------------------------------

def test_one_writer_per_run_directory_and_stale_locks_are_taken_over(tmp_path):
    wd = str(tmp_path / "run")
    # every write sleeps 0.5 s: each run lasts long enough for the others to meet it
    config = {**TINY, "total_steps": 2000, "checkpoint_every": 100, "log_every": 100}
    first = popen_train(wd, *SAC, config=config, slow_writes=0.5)
    wait_for_lock(wd, first)
    for extra in ([], ["--resume"]):
        second = launch("train", *SAC, f"--workdir={wd}", *extra, config=config, check=False)
        assert f"is in use by another training process (pid {first.pid})" in error_line(second)
    first.send_signal(signal.SIGKILL)  # a crash: the lock file still names the dead process
    first.wait()
    assert open(os.path.join(wd, ".lock")).read().split()[0] == str(first.pid)

    # two resumes of the killed run: one trains, the other is refused while the first runs
    resumed = popen_train(wd, *SAC, "--resume", config=config, slow_writes=0.5)
    wait_for_lock(wd, resumed)
    other = launch("train", *SAC, f"--workdir={wd}", "--resume", config=config, check=False)
    assert f"in use by another training process (pid {resumed.pid})" in error_line(other)
    _, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    assert f"the previous training process (pid {first.pid}) ended without releasing" in err
    assert open(os.path.join(wd, ".lock")).read() == ""  # released cleanly
    rows = read_metrics(os.path.join(wd, "metrics.csv"))
    intervals = [int(r["env_steps"]) for r in rows if r["row"] == "interval"]
    assert intervals == list(range(100, 2001, 100))  # one writer's rows, none twice
    episodes = [int(r["episode"]) for r in rows if r["row"] == "episode"]
    assert episodes == list(range(1, len(episodes) + 1))


# 5: divergence ---------------------------------------------------------------------------------

def test_divergence_stops_keeps_the_last_finite_checkpoint_and_resume_says_what_to_do(tmp_path):
    from launchers import train

    wd = tmp_path / "run"
    config = {**TINY, "checkpoint_every": 100, "agent.learning_rate": 10.0}
    proc = launch("train", *SAC, f"--workdir={wd}", config=config, check=False)
    line = error_line(proc, code=1)
    assert line.startswith("error: training diverged at env step ")
    step = int(line.split("env step ")[1].split(":")[0])
    assert 100 < step <= 200 and "critic_loss is inf" in line
    assert "latest.pt keeps the last finite state (env step 100)" in line
    assert not (wd / "final.json").exists() and not (wd / "checkpoints" / "policy.pt").exists()
    state = checkpoint.load(wd / "checkpoints" / "latest.pt")
    assert state["loop"]["counters"]["env_steps"] == 100
    assert train._nonfinite_tensor(state["loop"]["agent"]) is None
    marker = json.load(open(wd / "diverged.json"))
    assert marker == {"env_steps": step, "quantity": "critic_loss", "value": "inf",
                      "checkpoint_env_steps": 100}
    again = launch("train", f"--workdir={wd}", "--resume", check=False)
    assert f"diverged at env step {step} (critic_loss was inf)" in error_line(again)
    assert "train in a new workdir with other settings" in error_line(again)


class _ScriptedAgent:
    """Acts and reports update statistics from a script, to drive EnvironmentLoop's checks."""

    finite_stat_keys = ("critic_loss",)

    def __init__(self, bad_step, action=0.0, stats=None):
        self.bad_step, self.bad_action, self.bad_stats, self.steps = bad_step, action, stats, 0

    def observe_first(self, timestep):
        pass

    def select_action(self, observation):
        self.steps += 1
        bad = self.steps == self.bad_step
        return np.full(2, self.bad_action if bad else 0.0)

    def observe(self, action, timestep):
        pass

    def update(self):
        stats = {"critic_loss": 1.0, "intrinsic_mean": float("nan")}
        if self.steps == self.bad_step and self.bad_stats:
            stats.update(self.bad_stats)
        return stats


@pytest.mark.parametrize("kwargs, quantity, value", [
    (dict(action=float("nan")), "action", "nan"),
    (dict(action=-math.inf), "action", "-inf"),
    (dict(stats={"critic_loss": float("nan")}), "critic_loss", "nan"),
    (dict(stats={"q_mean": math.inf}), "q_mean", "inf"),
])
def test_loop_names_the_step_and_the_non_finite_quantity(kwargs, quantity, value):
    from test_agents_helpers import PointEnv

    loop = EnvironmentLoop(PointEnv(seed=0), _ScriptedAgent(7, **kwargs))
    with pytest.raises(NonFiniteError) as info:
        loop.run(20)
    assert (info.value.step, info.value.quantity, str(info.value.value)) == (7, quantity, value)
    assert loop.env_steps == 6
    # NaN in a key that is NaN by design (intrinsic_mean for SAC) is no divergence
    EnvironmentLoop(PointEnv(seed=0), _ScriptedAgent(0)).run(20)


def test_non_finite_parameters_are_named_by_path():
    from launchers import train

    state = {"policy": {"w": torch.ones(3)}, "critic": {"b": torch.tensor([0.0, math.nan])},
             "replay": np.zeros(4), "episode": {"last_episode": {"intrinsic_return": math.nan}}}
    assert train._nonfinite_tensor(state, "agent")[0] == "agent.critic.b"
    state["critic"]["b"] = torch.zeros(2)
    assert train._nonfinite_tensor(state, "agent") is None
    state["replay"][2] = -math.inf
    assert train._nonfinite_tensor(state, "agent") == ("agent.replay", -math.inf)


# 6: one-line errors ------------------------------------------------------------------------

@pytest.mark.parametrize("module, args, message", [
    ("evaluate", ["--workdir=WD", "--n_select=-3"], "--n_select=-3 is out of range; valid: >= 1"),
    ("evaluate", ["--workdir=WD", "--n_select=0"], "--n_select=0 is out of range"),
    ("evaluate", ["--workdir=WD", "--n_report=0"], "--n_report=0 is out of range"),
    ("evaluate", ["--workdir=WD", "--workers=-2"], "--workers=-2 is out of range; valid: >= 0"),
    ("record", ["--workdir=WD", "--latents=a"], "--latents must be integers"),
    ("record", ["--workdir=WD", "--latents=7"], "latent 7 out of range; valid: 0..0"),
    ("reproduce", ["--task=nav2d", "--root=FILE"], "--root FILE exists and is not a directory"),
    ("reproduce", ["--task=nav2d", "--root=TMP/r", "--parallel=0"], "--parallel=0 is out of"),
    ("report", ["--runs=WD", "--out=FILE"], "--out FILE exists and is not a directory"),
])
def test_bad_flags_of_every_launcher_end_in_one_line(trained, tmp_path, module, args, message):
    file = tmp_path / "file"
    file.write_text("x")
    sub = {"WD": trained, "FILE": str(file), "TMP": str(tmp_path)}
    for key, value in sub.items():
        args = [a.replace(key, value) for a in args]
        message = message.replace(key, value)
    before = sorted(os.listdir(trained))
    assert message in error_line(launch(module, *args, check=False))
    assert sorted(os.listdir(trained)) == before and file.read_text() == "x"
    assert not (tmp_path / "r").exists()


def test_corrupt_run_files_end_in_one_line_saying_what_to_do(trained, tmp_path):
    import shutil

    wd = str(tmp_path / "copy")
    shutil.copytree(trained, wd)
    final = os.path.join(wd, "final.json")
    good = open(final).read()

    # a corrupt final.json: every reader says what to do, and doing it restores the file
    open(final, "w").write(good[:40])
    for module, args in (("evaluate", [f"--workdir={wd}"]), ("train", [f"--workdir={wd}"])):
        line = error_line(launch(module, *args, check=False))
        assert f"{final} is not valid JSON" in line and "--resume" in line
    os.unlink(final)
    launch("train", f"--workdir={wd}", "--resume")
    assert json.load(open(final))["latent_returns"] == json.loads(good)["latent_returns"]

    # final.json of the wrong shape, or with no training
    for text, message in (("[1, 2]", "is not a smerl_dmc final.json"),
                          ('{"env_steps": 0, "latent_returns": [1.0]}',
                           "records no training (env_steps=0)")):
        open(final, "w").write(text)
        assert message in error_line(launch("evaluate", f"--workdir={wd}", check=False))
    open(final, "w").write(good)

    # a corrupt eval/<condition>.json: evaluate (without --force) and report name it
    launch("evaluate", f"--workdir={wd}", "--perturbation=wall")
    ev = os.path.join(wd, "eval", "wall.json")
    open(ev, "w").write("{")
    line = error_line(launch("evaluate", f"--workdir={wd}", "--perturbation=wall", check=False))
    assert f"{ev} is not valid JSON" in line and "--force" in line
    line = error_line(launch("report", f"--runs={wd}", f"--out={tmp_path}/rep", check=False))
    assert f"{ev} is not valid JSON" in line and "--force" in line
    launch("evaluate", f"--workdir={wd}", "--perturbation=wall", "--force")
    assert isinstance(json.load(open(ev)), dict)

    # an unreadable policy: one line from the parent, no worker tracebacks
    open(os.path.join(wd, "checkpoints", "policy.pt"), "wb").write(b"not a checkpoint")
    proc = launch("evaluate", f"--workdir={wd}", "--perturbation=wall", "--force", check=False)
    line = error_line(proc)
    assert "policy.pt" in line and "not a readable smerl_dmc checkpoint" in line
    assert "BrokenProcessPool" not in proc.stderr


def test_a_full_disk_ends_in_one_line_and_the_run_resumes(tmp_path):
    """RLIMIT_FSIZE stands in for a full disk: every write past the limit fails (EFBIG)."""
    wd = tmp_path / "run"
    cmd = [sys.executable, "-m", "launchers.train", *SAC, f"--workdir={wd}",
           *[f"--config.{k}={v}" for k, v in TINY.items()]]
    env = dict(os.environ, MUJOCO_GL="disable", OMP_NUM_THREADS="1")
    limit = 64 * 1024  # config.json and metrics.csv fit, a checkpoint does not

    def small_disk():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
                          preexec_fn=small_disk)
    line = error_line(proc, code=1)
    assert f"{wd}/checkpoints/latest.pt: File too large" in line
    assert sorted(os.listdir(wd / "checkpoints")) == []  # no temporary file left behind
    assert not (wd / "final.json").exists()
    launch("train", f"--workdir={wd}", "--resume")
    assert json.load(open(wd / "final.json"))["env_steps"] == TINY["total_steps"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_a_read_only_directory_ends_in_one_line(tmp_path):
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o555)
    try:
        proc = launch("train", *SAC, f"--workdir={parent}/run", config=TINY, check=False)
        assert "Permission denied" in error_line(proc, code=1)
    finally:
        parent.chmod(0o755)


# 8: hygiene ------------------------------------------------------------------------------------

def test_run_files_follow_the_umask_and_final_json_holds_no_nan(tmp_path):
    wd = tmp_path / "run"
    cmd = [sys.executable, "-m", "launchers.train", *SAC, f"--workdir={wd}",
           "--config.total_steps=50", "--config.final_episodes=1", "--config.r_sac_episodes=1"]
    env = dict(os.environ, MUJOCO_GL="disable", OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
                          preexec_fn=lambda: os.umask(0o027))
    assert proc.returncode == 0, proc.stderr
    for name in ("config.json", "metrics.csv", "final.json", ".lock", "checkpoints/latest.pt",
                 "checkpoints/policy.pt"):
        assert stat.S_IMODE(os.stat(wd / name).st_mode) == 0o640, name

    def no_nan(token):
        raise AssertionError(f"final.json holds {token}, which is not JSON")

    # 50 steps: no episode ended, so the training return is undefined: null, not NaN
    final = json.loads((wd / "final.json").read_text(), parse_constant=no_nan)
    assert final["training_return"] is None and final["env_steps"] == 50


def test_stale_temporary_files_are_removed_on_start(tmp_path):
    wd = tmp_path / "run"
    config = {**TINY, "total_steps": 400}
    proc = popen_train(wd, *SAC, config=config, slow_writes=0.3)
    wait_for_lock(str(wd), proc)
    deadline = time.time() + 120
    while not (wd / "checkpoints" / "latest.pt").exists() and time.time() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    stale = [wd / "checkpoints" / ".latest.pt.k1ll3d.tmp", wd / ".metrics.csv.k1ll3d.tmp",
             wd / ".final.json.k1ll3d.tmp"]
    for path in stale:
        path.write_bytes(b"\0" * 1000)
    keep = wd / "checkpoints" / "notes.txt"
    keep.write_text("mine")
    proc = launch("train", f"--workdir={wd}", "--resume")
    for path in stale:
        assert not path.exists() and f"removed {path.name}" in proc.stderr
    assert keep.read_text() == "mine"


def test_checkpoint_errors_never_advise_weights_only_false(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    path = tmp_path / "evil.pt"
    torch.save({"format": checkpoint.FORMAT, "state": Evil()}, path)
    with pytest.raises(checkpoint.CheckpointError) as info:
        checkpoint.load(path)
    message = str(info.value)
    assert "weights_only" not in message and "\x1b" not in message
    assert "never unpickled" in message and "system" in message
    assert "\n" not in message
