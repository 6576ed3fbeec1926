"""Runs that cannot lie: range checks before anything is written, one writer per run directory,
divergence caught, one-line errors, nonsense refused, and run-file hygiene (docs/errors.md)."""

import json
import math
import os
import re
import resource
import shutil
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
    (["--config.agent.hidden_sizes=abc"],
     "config.agent.hidden_sizes is a tuple of ints; got 'abc'"),
    (["--config.agent.hidden_sizes=0,32"], "hidden_sizes=(0, 32)"),
    (["--config.agent.batch_size=0"], "batch_size=0"),
    (["--config.agent.buffer_size=0"], "buffer_size=0"),
    (["--config.agent.num_threads=-1"], "num_threads=-1"),
    (["--config.agent.r_sac=nan"], "r_sac=nan (a finite number or None)"),
    (["--config.agent.r_sac=high"], "config.agent.r_sac is a float or none; got 'high'"),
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
        line = error_line(proc)
        assert ("out of range" in line or "invalid DiversityConfig" in line
                or "config.agent.hidden_sizes is a tuple of ints" in line), line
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


# 9: memory is estimated before anything is allocated ----------------------------------------

@pytest.mark.parametrize("config, part", [
    ({"agent.buffer_size": 1_000_000_000, "total_steps": 1_000_000_000},
     "replay buffer of 1,000,000,000 transitions"),
    ({"agent.buffer_size": 10 ** 12, "total_steps": 10 ** 12},
     "replay buffer of 1,000,000,000,000 transitions"),
    ({"agent.hidden_sizes": "100000,100000"}, "networks and optimiser 670.6 GiB"),
])
def test_a_run_that_cannot_fit_in_memory_is_refused_before_anything_is_allocated(
        tmp_path, config, part):
    from smerl_dmc import memory

    wd = tmp_path / "run"
    proc = launch("train", *SAC, f"--workdir={wd}", config={**TINY, **config}, check=False)
    line = error_line(proc)
    assert "of memory (" in line and part in line, line
    assert f"more than 50% of this machine's {memory.format_bytes(memory.physical_memory())}" \
        in line
    assert not wd.exists()


def test_the_replay_buffer_holds_at_most_total_steps(tmp_path):
    from launchers import configs, runs, train
    from smerl_dmc import memory
    from smerl_dmc.replay import ReplayBuffer

    config = configs.get_config("nav2d", "sac")
    config.total_steps, config.agent.buffer_size = 200, 100_000_000
    # what this command allocated before the clip: 6.1 GiB for a run that stores 200 steps
    assert memory.format_bytes(ReplayBuffer.nbytes_for(100_000_000, 2, 2)) == "6.1 GiB"
    env, agent = train.prepare(config, str(tmp_path / "run"))
    assert agent.buffer.capacity == runs.replay_capacity(config) == 200
    parts = runs.memory_estimate(config, env)
    assert parts["replay"] == ReplayBuffer.nbytes_for(200, 2, 2) == \
        agent.buffer.data.numel() * 4 + 200 * (8 + 8 + 8 + 1 + 8)
    assert sum(parts.values()) < 2 * 2 ** 20
    # a buffer that fits is left as it is; an agent built only to act gets one transition
    config.agent.buffer_size = 150
    assert runs.make_agent(config, env).buffer.capacity == 150
    assert runs.make_agent(config, env, policy_only=True).buffer.capacity == 1
    assert not (tmp_path / "run").exists()


def _networks(agent):
    return {**{f"policy.{k}": v for k, v in agent.policy_net.state_dict().items()},
            **{f"critic.{k}": v for k, v in agent.critic.state_dict().items()},
            **{f"discriminator.{k}": v for k, v in agent.discriminator.state_dict().items()}}


@pytest.mark.parametrize("method", ["smerl", "sac_diayn"])
def test_clipping_the_buffer_to_total_steps_changes_no_number(tmp_path, method):
    """A buffer at least as large as the transitions a run stores never wraps: the clipped
    buffer, the preset's larger one and a resume of the larger one's checkpoint into the
    clipped one train bit for bit alike. The golden-fingerprint runs (benchmarks/fingerprint.py)
    have such buffers: nav2d's preset holds 1000 episodes of 100 steps, more than their 1500
    steps; cheetah_goal's 1000 episodes of 1000."""
    from agents import make_agent
    from launchers import configs, runs
    from smerl_dmc.loop import EnvironmentLoop

    config = configs.get_config("nav2d", method)
    config.total_steps = 300
    config.agent.learning_starts, config.agent.batch_size, config.agent.r_sac = 50, 32, -8.0
    preset = config.agent.buffer_episodes * config.agent.max_episode_steps
    assert runs.replay_capacity(config) == 300 < preset

    def build(capacity=None):
        env = runs.make_env(config, seed=0)
        if capacity is None:
            return EnvironmentLoop(env, runs.make_agent(config, env))  # clipped
        section = {**config.agent.to_dict(), "buffer_size": capacity}
        return EnvironmentLoop(env, make_agent({"method": method, "seed": 0, "agent": section},
                                               env))

    clipped, large, resumed = build(), build(preset), build()
    clipped.run(300)
    large.run(150)
    checkpoint.save(tmp_path / "latest.pt", large.state_dict())  # written before the clip
    resumed.load_state_dict(checkpoint.load(tmp_path / "latest.pt"))
    large.run(150)
    resumed.run(150)
    assert (clipped.agent.buffer.capacity, large.agent.buffer.capacity,
            resumed.agent.buffer.capacity) == (300, preset, 300)
    reference = _networks(clipped.agent)
    for other in (large.agent, resumed.agent):
        assert other.num_updates == clipped.agent.num_updates > 0
        theirs = _networks(other)
        assert all(torch.equal(reference[k], theirs[k]) for k in reference)
        assert torch.equal(other.buffer.data[:300], clipped.agent.buffer.data[:300])
        assert torch.equal(other.buffer.episode_return[:300],
                           clipped.agent.buffer.episode_return[:300])


def test_an_allocation_that_fails_is_one_error_line(tmp_path):
    """The estimate passes (a buffer of 5e7 transitions, 6 GiB with its checkpoint copy), but
    the process may not have that much (RLIMIT_AS): torch's allocator fails, in one line."""
    wd = tmp_path / "run"
    cmd = [sys.executable, "-m", "launchers.train", *SAC, f"--workdir={wd}",
           *[f"--config.{k}={v}" for k, v in {**TINY, "total_steps": 50_000_000,
                                              "agent.buffer_size": 50_000_000}.items()]]
    env = dict(os.environ, MUJOCO_GL="disable", OMP_NUM_THREADS="1")
    limit = 3 * 2 ** 30  # the interpreter, torch and MuJoCo fit; the buffer (3 GiB) does not

    def small_memory():
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
                          preexec_fn=small_memory)
    line = error_line(proc)
    assert "the run's agent could not be allocated (about 6.1 GiB estimated)" in line, line
    assert not wd.exists()


# 10: evaluation workers, sweep and reproduce children die with their parent ------------------

_EVAL_DRIVER = '''
import os, sys, time
sys.path.insert(0, {root!r})
from smerl_dmc import evaluation

MARKS = {marks!r}

class Policy:
    num_latents = 1

def make_policy():  # runs in each worker, after its initializer's other steps
    open(os.path.join(MARKS, str(os.getpid())), "w").close()
    return Policy()

def make_env(level, seed):  # a level that takes minutes, like a real one
    time.sleep(300)

if __name__ == "__main__":
    evaluation.evaluate_perturbation(make_env, [0.0, 1.0], make_policy=make_policy,
                                     n_select=1, n_report=1, workers=2)
'''


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has ended
    except FileNotFoundError:
        return False


def _wait_gone(pids, seconds):
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds and any(_alive(p) for p in pids):
        time.sleep(0.05)
    return time.perf_counter() - t0


def _kill_leftovers(pids):
    for pid in pids:
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)


def test_evaluation_workers_die_with_their_parent(tmp_path):
    marks = tmp_path / "workers"
    marks.mkdir()
    script = tmp_path / "driver.py"
    script.write_text(_EVAL_DRIVER.format(root=ROOT, marks=str(marks)))
    parent = subprocess.Popen([sys.executable, str(script)], cwd=str(tmp_path),
                              env=dict(os.environ, OMP_NUM_THREADS="1"))
    workers = []
    try:
        deadline = time.time() + 120
        while len(os.listdir(marks)) < 2 and time.time() < deadline:
            assert parent.poll() is None, "the driver ended"
            time.sleep(0.05)
        workers = [int(p) for p in os.listdir(marks)]
        assert len(workers) == 2 and all(_alive(p) for p in workers)
        time.sleep(0.5)  # both are inside their level now, asleep for minutes
        _kill_and_check_gone(parent, workers, "workers")
    finally:
        if parent.poll() is None:
            parent.kill()
        _kill_leftovers(workers)


def _kill_and_check_gone(parent, pids, what):
    """kill -9 of ``parent``; asserts ``pids`` are gone within 10 s."""
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    seconds = _wait_gone(pids, 10)
    assert not any(_alive(p) for p in pids), f"{what} outlived their parent by {seconds}s"


_SWEEP_DRIVER = '''
import sys
sys.path.insert(0, {root!r})
from launchers import backends, pool

job = pool.Job("sleeper", [sys.executable, "-c", "import time; time.sleep(300)"], {log!r})
backends.LocalBackend(1).run([job])  # what launchers.sweep and launchers.reproduce run
'''


def _children(pid):
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(entry))
            except (FileNotFoundError, ProcessLookupError, ValueError, IndexError):
                continue
    return out


def test_sweep_and_reproduce_children_die_with_their_parent(tmp_path):
    script = tmp_path / "driver.py"
    script.write_text(_SWEEP_DRIVER.format(root=ROOT, log=str(tmp_path / "job.log")))
    parent = subprocess.Popen([sys.executable, str(script)], cwd=str(tmp_path))
    children = []
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            children = [c for c in _children(parent.pid) if _alive(c)]
            # the job runs once launchers.with_parent has exec'd it
            if children and "time.sleep" in open(f"/proc/{children[0]}/cmdline").read():
                break
            time.sleep(0.05)
        assert children, "the job never started"
        _kill_and_check_gone(parent, children, "children")
    finally:
        if parent.poll() is None:
            parent.kill()
        _kill_leftovers(children)


# 11: a checkpoint that is not the run's latest one is refused --------------------------------

def _train_until(workdir, steps, config):
    """Trains a run up to ``steps`` (its checkpoints and metrics as ``train`` writes them) and
    leaves it unfinished there, as a kill right after that checkpoint would."""
    from launchers import runs, train

    env, agent = train.prepare(config, workdir)
    os.makedirs(workdir, exist_ok=True)
    with runs.RunLock(workdir):
        run = train.RunWriter(config, workdir, env, agent, resume=False, progress=False,
                              fresh=True)
        while run.loop.env_steps < steps:
            run.loop.run(run.next_stop() - run.loop.env_steps)
            run.at_stop()
        run.tb.close()


def _snapshot(workdir):
    out = {}
    for dirpath, _, names in os.walk(workdir):
        for name in names:
            path = os.path.join(dirpath, name)
            out[os.path.relpath(path, workdir)] = open(path, "rb").read()
    return out


@pytest.fixture(scope="module")
def unfinished(tmp_path_factory):
    """Two runs of one config: ``early`` stopped at step 200, ``later`` at step 400."""
    from launchers import configs

    config = configs.get_config("nav2d", "sac")
    for key, value in TINY.items():
        _set(config, key, value)
    root = tmp_path_factory.mktemp("unfinished")
    _train_until(str(root / "early"), 200, config)
    _train_until(str(root / "later"), 400, config)
    return root


def _set(config, key, value):
    from launchers import common

    common.apply_overrides(config, {key: str(value)})


def _copy(src, dst):
    shutil.copytree(src, dst)
    return str(dst)


def test_a_checkpoint_of_another_run_is_refused_and_nothing_is_written(unfinished, tmp_path):
    wd = _copy(unfinished / "early", tmp_path / "run")
    shutil.copy(unfinished / "later" / "checkpoints" / "latest.pt",
                os.path.join(wd, "checkpoints", "latest.pt"))
    before = _snapshot(wd)
    line = error_line(launch("train", f"--workdir={wd}", "--resume", check=False))
    ids = {name: json.load(open(unfinished / name / "run.json"))["run_id"]
           for name in ("early", "later")}
    assert ids["early"] != ids["later"]
    assert f"{wd}/checkpoints/latest.pt was written by run {ids['later']}, but " \
           f"{wd}/run.json names run {ids['early']}" in line
    assert _snapshot(wd) == before  # refused before anything was written


def test_a_checkpoint_ahead_of_the_metrics_is_refused(unfinished, tmp_path):
    """The run's own latest.pt (step 400) beside the metrics.csv it had at step 200: resuming
    would "finish" the run with the rows of steps 200-400 missing."""
    wd = _copy(unfinished / "later", tmp_path / "run")
    early_rows = len(read_metrics(unfinished / "early" / "metrics.csv"))
    late_rows = len(read_metrics(unfinished / "later" / "metrics.csv"))
    assert early_rows < late_rows
    shutil.copy(unfinished / "early" / "metrics.csv", os.path.join(wd, "metrics.csv"))
    before = _snapshot(wd)
    line = error_line(launch("train", f"--workdir={wd}", "--resume", check=False))
    assert (f"{wd}/checkpoints/latest.pt was written at env step 400 after {late_rows} rows of "
            f"metrics, but {wd}/metrics.csv has {early_rows} rows up to that step: the "
            "checkpoint is ahead of the metrics") in line
    assert _snapshot(wd) == before
    # and one behind them: rows the checkpoint never saw, at steps it claims
    rows = open(os.path.join(unfinished, "later", "metrics.csv")).read().splitlines()
    open(os.path.join(wd, "metrics.csv"), "w").write("\n".join(rows + rows[1:3]) + "\n")
    line = error_line(launch("train", f"--workdir={wd}", "--resume", check=False))
    assert "the checkpoint is behind the metrics" in line


def test_a_checkpoint_written_before_the_identity_fields_still_resumes(unfinished, tmp_path):
    from launchers import configs, runs, train

    wd = _copy(unfinished / "early", tmp_path / "run")
    path = os.path.join(wd, "checkpoints", "latest.pt")
    state = checkpoint.load(path)
    assert {state["env_steps"], state["loop"]["counters"]["env_steps"]} == {200}
    for key in ("run_id", "env_steps", "metric_rows"):  # as earlier code wrote it
        del state[key]
    checkpoint.save(path, state)
    os.unlink(os.path.join(wd, "run.json"))
    final = train.train(runs.load_run_config(wd), wd, resume=True, progress=False)
    assert final["env_steps"] == TINY["total_steps"]
    assert runs.read_run_id(wd) is not None  # it has an identity now
    assert checkpoint.load(path)["run_id"] == runs.read_run_id(wd)
    # the same run resumed from its own checkpoint: the same numbers as one trained whole
    whole = str(tmp_path / "whole")
    config = configs.get_config("nav2d", "sac")
    for key, value in TINY.items():
        _set(config, key, value)
    reference = train.train(config, whole, progress=False)
    assert final["latent_returns"] == reference["latent_returns"]
    assert read_metrics(os.path.join(wd, "metrics.csv")) == \
        read_metrics(os.path.join(whole, "metrics.csv"))


# 12: an edited config.json is refused on every load ------------------------------------------

@pytest.fixture(scope="module")
def smerl_run(tmp_path_factory):
    wd = str(tmp_path_factory.mktemp("smerl") / "smerl-s0")
    launch("train", "--task=nav2d", "--method=smerl", "--seed=0", "--progress=false",
           f"--workdir={wd}", config={**TINY, "total_steps": 200, "agent.r_sac": -8.0})
    return wd


def _edited(smerl_run, tmp_path, edit):
    wd = _copy(smerl_run, tmp_path / "edited")
    path = os.path.join(wd, "config.json")
    config = json.load(open(path))
    edit(config)
    open(path, "w").write(json.dumps(config))
    return wd


def _sac_agent(config):
    config["method"] = "sac"
    config["agent"].update(method="sac", num_latents=1, gate=False, alpha=0.0)


EVERY_LOADER = ("evaluate", "record", "train")


@pytest.mark.parametrize("edit, message, loaders", [
    (lambda c: c.update(method="sac"),
     "config.json: its agent section is not a sac agent (agent.method='smerl', "
     "agent.num_latents=5 (the preset's 1: 1 (one policy)), agent.gate=True (the preset's "
     "False), agent.alpha=10.0 (the preset's 0.0: 0)", EVERY_LOADER),
    (_sac_agent, "config.json says method 'sac', but ", EVERY_LOADER),  # (its policy says)
    (lambda c: c.update(method="bogus"), "config.json: unknown method 'bogus'; valid: sac, ",
     ("evaluate",)),
    (lambda c: c.pop("task"), "config.json names no task; valid: nav2d, ", ("evaluate",)),
    (lambda c: c.update(seed="zero"), "config.json: seed 'zero' is not a run seed",
     ("evaluate",)),
    (lambda c: c["agent"].update(gate=False), "is not a smerl agent (agent.gate=False",
     ("evaluate",)),
])
def test_an_edited_config_json_is_refused_on_every_load(smerl_run, tmp_path, edit, message,
                                                        loaders):
    wd = _edited(smerl_run, tmp_path, edit)
    before = _snapshot(wd)
    args = {"evaluate": ["--perturbation=wall"], "record": [], "train": ["--resume"]}
    for module in loaders:
        line = error_line(launch(module, f"--workdir={wd}", *args[module], check=False))
        assert message in line, (module, line)
        assert "restore the run's own config.json" in line
    assert _snapshot(wd) == before


def test_a_config_json_of_another_task_is_refused_against_the_policy(smerl_run, tmp_path):
    from launchers import common, runs

    wd = _edited(smerl_run, tmp_path, lambda c: c.update(task="cheetah_goal"))
    with pytest.raises(common.UserError) as info:
        runs.load_policy(wd)
    assert "config.json says task 'cheetah_goal', with observations of size 17 (the " \
        "policy's: 2) and actions of size 6 (the policy's: 2), which is not the task" \
        in str(info.value)


def test_every_committed_run_loads_through_the_checked_path():
    """results/ holds runs written by earlier code (config.json files without newer fields):
    every one loads, and so does every committed policy."""
    import glob

    from launchers import runs

    paths = sorted(glob.glob(os.path.join(ROOT, "results", "**", "config.json"),
                             recursive=True))
    assert len(paths) >= 79
    policies = 0
    for path in paths:
        workdir = os.path.dirname(path)
        config = runs.load_run_config(workdir)
        assert config.task and config.method
        if os.path.exists(runs.policy_checkpoint(workdir)):
            agent = runs.load_policy(workdir)
            assert agent.num_latents == config.agent.get("num_latents", 1)
            policies += 1
    assert policies >= 70


# 13: bf16 on a CPU without native bf16 warns --------------------------------------------------

@pytest.mark.parametrize("native, bf16, warned", [
    (False, True, True), (True, True, False), (False, False, False)])
def test_bf16_on_a_cpu_without_native_bf16_warns_in_one_line(tmp_path, capsys, monkeypatch,
                                                            native, bf16, warned):
    from launchers import configs, train
    from smerl_dmc import cpu

    monkeypatch.setattr(cpu, "has_native_bf16", lambda sig=None: native)
    config = configs.get_config("nav2d", "sac")
    config.total_steps, config.agent.bf16, config.agent.device = 100, bf16, "cpu"
    capsys.readouterr()
    assert train.prepare(config, str(tmp_path / "run")) is not None
    lines = [line for line in capsys.readouterr().err.splitlines() if line]
    if warned:
        assert len(lines) == 1 and lines[0].startswith("warning: config.agent.bf16=true")
        assert cpu.describe() in lines[0] and "emulates bf16" in lines[0]
        assert "much slower than in fp32" in lines[0]
    else:
        assert lines == []
