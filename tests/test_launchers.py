"""Launchers end to end on tiny nav2d runs: train, evaluate, report, record, resume, bad input."""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = {
    "total_steps": 600, "checkpoint_every": 200, "log_every": 200, "r_sac_episodes": 2,
    "final_episodes": 2,
    "agent.learning_starts": 100, "agent.batch_size": 32, "eval.n_select": 1, "eval.n_report": 1,
    "eval.workers": 2,
}
TIMING = ("steps_per_second", "wall_time", "recent_return_wall")


def launch(module, *args, config=None, check=True, timeout=600, process=False):
    """``python -m launchers.<module> *args --config.K=V...``: in this process
    (``common.run_in_process``, the same flags, errors and exit codes without Python's start-up),
    or with ``process`` as a real command (the smoke tests of the command line itself)."""
    args = [*args, *[f"--config.{k}={v}" for k, v in (config or {}).items()]]
    cmd = [sys.executable, "-m", f"launchers.{module}", *args]
    if process:
        env = dict(os.environ, MUJOCO_GL="disable", OMP_NUM_THREADS="1",
                   PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True,
                              timeout=timeout)
    else:
        from launchers import common

        proc = subprocess.CompletedProcess(cmd, *common.run_in_process(module, args))
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


def read_metrics(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def test_a_launcher_in_this_process_answers_as_its_command_line(tmp_path):
    """The in-process harness the other tests use gives the command's exit code and error
    line, and leaves no flag behind for the next launcher."""
    cases = [("train", ["--task=nav2d", "--method=sac", "--seed=0",
                        f"--workdir={tmp_path}/a", "--config.agent.alpha=abc"]),
             ("evaluate", [f"--workdir={tmp_path}/none", "--config.seed=1"]),
             ("report", ["--runs=x", "--no_such_flag"]),
             ("record", ["positional"])]
    for module, args in cases:
        real = launch(module, *args, check=False, process=True)
        here = launch(module, *args, check=False)
        assert here.returncode == real.returncode == 2, (module, real.stderr)
        assert here.stderr.strip().splitlines()[-1] == real.stderr.strip().splitlines()[-1]
    from absl import flags

    assert "workdir" not in flags.FLAGS and "runs" not in flags.FLAGS


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    wd = str(root / "smerl-s0")
    launch("train", "--task=nav2d", "--method=smerl", "--seed=0", f"--workdir={wd}",
           config={**TINY, "agent.r_sac": -10.0}, process=True)  # the command line, for real
    return wd


def test_train_writes_run_directory(trained):
    for name in ("config.json", "metrics.csv", "final.json", "checkpoints/latest.pt",
                 "checkpoints/policy.pt"):
        assert os.path.exists(os.path.join(trained, name)), name
    final = json.load(open(os.path.join(trained, "final.json")))
    assert final["env_steps"] == 600 and len(final["latent_returns"]) == 5
    # the code that trained it: this checkout's commit, at the end and at the (one) start
    head = subprocess.run(["git", "-C", ROOT, "rev-parse", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    assert final["code"]["commit"] == head and len(head) == 40
    assert [s["env_steps"] for s in final["code_starts"]] == [0]
    assert json.load(open(os.path.join(trained, "code.json")))["starts"] == final["code_starts"]
    rows = read_metrics(os.path.join(trained, "metrics.csv"))
    episodes = [r for r in rows if r["row"] == "episode"]
    intervals = [r for r in rows if r["row"] == "interval"]
    assert [int(r["env_steps"]) for r in intervals] == [200, 400, 600]
    assert episodes and all(r["latent"] in {"0", "1", "2", "3", "4"} for r in episodes)


def test_final_records_fresh_stochastic_episodes_and_r_sac_is_their_mean(trained):
    from launchers import runs, train

    final = json.load(open(os.path.join(trained, "final.json")))
    stochastic = np.asarray(final["stochastic_episode_returns"])
    assert stochastic.shape == (5, TINY["r_sac_episodes"])
    np.testing.assert_allclose(final["stochastic_returns"], stochastic.mean(axis=1))
    # Re-measured from the saved policy: the same numbers (seeded episodes and sampling noise),
    # and they are not the deterministic episodes.
    config = runs.load_run_config(trained)
    again = train.latent_episode_returns(config, runs.load_policy(trained),
                                         TINY["r_sac_episodes"], deterministic=False)
    np.testing.assert_array_equal(again, stochastic)
    det = train.latent_episode_returns(config, runs.load_policy(trained),
                                       TINY["r_sac_episodes"], deterministic=True)
    assert not np.array_equal(det, stochastic)
    record = runs.r_sac_record(final, "nav2d", 0.05, trained)
    assert record["r_sac"] == pytest.approx(stochastic[0].mean())
    assert record["threshold"] == pytest.approx(record["r_sac"] - 0.05 * abs(record["r_sac"]))
    assert record["stochastic_median"] == pytest.approx(np.median(stochastic[0]))
    assert record["deterministic_return"] == final["latent_returns"][0]
    with pytest.raises(Exception, match="stochastic_episode_returns"):
        runs.r_sac_record({"latent_returns": [-7.0]}, "nav2d", 0.05, "old-run")


def test_finished_run_is_not_retrained(trained):
    before = os.path.getmtime(os.path.join(trained, "checkpoints", "latest.pt"))
    proc = launch("train", f"--workdir={trained}", "--resume")
    assert "already trained" in proc.stderr
    assert os.path.getmtime(os.path.join(trained, "checkpoints", "latest.pt")) == before


def test_evaluate_report_record_chain(trained, tmp_path):
    launch("evaluate", f"--workdir={trained}", "--perturbation=wall")
    ev = json.load(open(os.path.join(trained, "eval", "wall.json")))
    assert len(ev["selected_latent"]) == len(ev["levels"]) > 1
    assert len(ev["unperturbed_select_means"]) == 5
    for pl in ev["per_level"]:
        assert pl["selected_latent"] == int(np.argmax(pl["select_means"]))
    proc = launch("record", f"--workdir={trained}")
    rrd = os.path.join(trained, "recordings", "train.rrd")
    assert os.path.exists(rrd) and f"rerun {rrd}" in proc.stderr
    out = tmp_path / "report"
    launch("report", f"--runs={trained}", f"--out={out}")
    assert (out / "report.md").exists()
    assert (out / "robustness_nav2d_wall.png").exists()
    assert (out / "paths_nav2d_smerl-s0.png").exists()


@pytest.fixture(scope="module")
def trained_cheetah(tmp_path_factory):
    """A tiny SAC run on cheetah_goal: no early terminations, so every evaluation episode lasts
    500 steps, well past the force pulse (steps 10..15)."""
    wd = str(tmp_path_factory.mktemp("runs") / "sac-s0")
    launch("train", "--task=cheetah_goal", "--method=sac", "--seed=0", f"--workdir={wd}",
           config={**TINY, "r_sac_episodes": 1})
    return wd


def test_force_modes_are_evaluated_each_into_its_own_file(trained_cheetah):
    wd = trained_cheetah
    for condition in ("force_pulse", "force_constant"):
        launch("evaluate", f"--workdir={wd}", f"--perturbation={condition}")
    pulse = json.load(open(os.path.join(wd, "eval", "force_pulse.json")))
    constant = json.load(open(os.path.join(wd, "eval", "force_constant.json")))
    assert not os.path.exists(os.path.join(wd, "eval", "force.json"))
    assert (pulse["condition"], pulse["perturbation"]) == ("force_pulse", "force")
    assert (constant["condition"], constant["perturbation"]) == ("force_constant", "force")
    assert pulse["perturbation_options"]["mode"] == "pulse"
    assert constant["perturbation_options"]["mode"] == "constant"
    assert pulse["levels"] == constant["levels"] == list(np.arange(100.0, 1901.0, 100.0))
    for p, c in zip(pulse["per_level"], constant["per_level"], strict=True):
        # same seeds, every episode runs its 500 steps; the constant torque acts on every one of
        # them, the pulse on steps 10..15 only, so every selection episode's return differs
        assert p["select_seeds"] == c["select_seeds"]
        assert p["env_steps"] == c["env_steps"] == 500 * 2
        assert np.all(np.asarray(p["select_returns"]) != np.asarray(c["select_returns"]))
    # the unperturbed reference does not depend on the condition
    assert pulse["unperturbed_select_means"] == constant["unperturbed_select_means"]


def test_evaluation_conditions_resolve_and_unknown_ones_are_refused(trained_cheetah):
    from launchers import evaluate, runs

    config = runs.load_run_config(trained_cheetah)
    every = ["obstacle", "force_constant", "force_pulse", "motor"]
    assert config.env.robot == "gym"  # the paper preset's robot
    assert list(config.eval.perturbations) == every
    assert evaluate.selected_conditions(config, None) == every
    assert evaluate.selected_conditions(config, "all") == every
    assert evaluate.selected_conditions(config, "force") == ["force_constant"]
    config.eval.force_mode = "pulse"  # the plain name follows the run's force mode
    assert evaluate.selected_conditions(config, "force") == ["force_pulse"]
    config.eval.perturbations = ("obstacle", "force", "motor")  # an older run's config
    assert evaluate.selected_conditions(config, None) == ["obstacle", "force_pulse", "motor"]
    proc = launch("evaluate", f"--workdir={trained_cheetah}", "--perturbation=force_gentle",
                  check=False)
    lines = [line for line in proc.stderr.strip().splitlines() if line]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: unknown evaluation condition 'force_gentle'")
    assert "valid: obstacle, force_constant, force_pulse, motor" in lines[0]
    assert not os.path.exists(os.path.join(trained_cheetah, "eval", "force_gentle.json"))


def test_resume_after_kill_equals_straight_run(tmp_path):
    config = {**TINY, "total_steps": 1000, "agent.r_sac": -10.0}
    straight = str(tmp_path / "straight")
    launch("train", "--task=nav2d", "--method=smerl", "--seed=3", f"--workdir={straight}",
           config=config)
    killed = str(tmp_path / "killed")
    cmd = [sys.executable, "-m", "launchers.train", "--task=nav2d", "--method=smerl",
           "--seed=3", f"--workdir={killed}", *[f"--config.{k}={v}" for k, v in config.items()]]
    env = dict(os.environ, MUJOCO_GL="disable", OMP_NUM_THREADS="1",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    ckpt = os.path.join(killed, "checkpoints", "latest.pt")
    deadline = time.time() + 300
    while not os.path.exists(ckpt) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not os.path.exists(os.path.join(killed, "final.json")), "killed too late"
    # Without --resume the interrupted run is refused; with it, it completes.
    refused = launch("train", f"--workdir={killed}", check=False)
    assert refused.returncode == 2 and "--resume" in refused.stderr
    launch("train", f"--workdir={killed}", "--resume")
    assert read_metrics(os.path.join(killed, "metrics.csv")) == \
        read_metrics(os.path.join(straight, "metrics.csv"))
    a = json.load(open(os.path.join(straight, "final.json")))
    b = json.load(open(os.path.join(killed, "final.json")))
    assert a["latent_returns"] == b["latent_returns"]


@pytest.mark.parametrize("args, message", [
    (["--task=moon", "--method=smerl"], "unknown task 'moon'; valid: nav2d"),
    (["--task=nav2d", "--method=ppo"], "unknown method 'ppo'; valid: sac"),
    (["--task=nav2d", "--method=sac", "--config.agent.nope=1"], "unknown config key"),
    (["--task=nav2d", "--method=sac", "--config.total_steps=abc"], "is an int"),
    (["--task=nav2d", "--method=smerl"], "smerl needs R_SAC"),
    # the gate needs R_SAC or a threshold, whatever the method is called
    (["--task=nav2d", "--method=sac_diayn", "--config.agent.gate=True"], "sac_diayn needs R_SAC"),
    (["stray", "--task=nav2d", "--method=sac"], "unexpected arguments: stray"),
])
def test_bad_train_flags_fail_cleanly(tmp_path, args, message):
    wd = tmp_path / "run"
    proc = launch("train", *args, f"--workdir={wd}", check=False)
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.strip().splitlines() if line]
    assert lines[-1].startswith("error: ") and message in lines[-1], proc.stderr
    assert not (wd / "final.json").exists() and not (wd / "checkpoints").exists()


def test_the_method_registry_is_the_one_list_of_methods():
    import agents
    from launchers import configs, methods

    assert configs.ALL_METHODS == methods.ALL_METHODS
    assert set(methods.ALL_METHODS) == set(agents.ALL_METHODS)
    for name, method in methods.METHODS.items():
        c = configs.get_config("nav2d", name)
        assert c.method == c.agent.method == name
        assert c.total_steps == configs.BUDGETS["nav2d"] * method.budget_factor
        assert method.family == agents.family(name) and method.label
        # per-latent tables for the methods that train several policies, none for one policy
        assert method.latent_tables == (c.agent.get("num_latents", 1) > 1), name
    assert methods.get("rarl").budget_factor == 5 and methods.get("smerl").budget_factor == 1
    with pytest.raises(ValueError, match="unknown method 'ppo'"):
        methods.get("ppo")


def test_bad_evaluate_and_report_inputs(tmp_path, trained):
    proc = launch("evaluate", f"--workdir={tmp_path}/missing", check=False)
    assert proc.returncode == 2 and "does not exist" in proc.stderr
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "config.json").write_text('{"hello": 1}')
    proc = launch("evaluate", f"--workdir={foreign}", check=False)
    assert proc.returncode == 2 and "foreign" in proc.stderr
    proc = launch("evaluate", f"--workdir={trained}", "--perturbation=obstacle", check=False)
    assert proc.returncode == 2 and "unknown evaluation condition 'obstacle'" in proc.stderr
    assert "valid: barrier_plus, barrier_minus, wall" in proc.stderr
    proc = launch("report", f"--runs={foreign}", f"--out={tmp_path}/r", check=False)
    assert proc.returncode == 2 and not (tmp_path / "r").exists()


# --config overrides: validated and forwarded, or refused in one line; never ignored.

def one_line_error(proc):
    lines = [line for line in proc.stderr.strip().splitlines() if line]
    assert proc.returncode == 2 and lines and lines[-1].startswith("error: "), proc.stderr
    return lines[-1]


@pytest.mark.parametrize("overrides, message", [
    (["--config.total_step=10"], "unknown config key config.total_step; valid keys of config:"),
    (["--config.agent.nope=1"], "unknown config key config.agent.nope"),
    (["--config.total_steps=abc"], "config.total_steps is an int; got 'abc'"),
    (["--config.agent.r_sac=-7"], "does not take --config.agent.r_sac"),
    (["--config.agent.threshold=-7"], "does not take --config.agent.threshold"),
    (["--config.seed=3"], "does not take --config.seed: use --seeds"),
])
def test_reproduce_refuses_bad_overrides_before_anything(tmp_path, overrides, message):
    root = tmp_path / "root"
    proc = launch("reproduce", "--task=nav2d", "--preset=demo", f"--root={root}", *overrides,
                  check=False)
    assert message in one_line_error(proc)
    assert not root.exists()


@pytest.mark.parametrize("module, args", [
    ("record", ["--workdir=WD"]),
    ("report", ["--runs=WD", "--out=OUT"]),
    ("evaluate", ["--workdir=WD"]),
])
def test_launchers_without_config_refuse_overrides(trained, tmp_path, module, args):
    args = [a.replace("WD", trained).replace("OUT", str(tmp_path / "out")) for a in args]
    before = sorted(os.listdir(trained))
    proc = launch(module, *args, "--config.eval.n_select=3", check=False)
    line = one_line_error(proc)
    assert f"{module} takes no --config overrides (got --config.eval.n_select)" in line
    assert sorted(os.listdir(trained)) == before and not (tmp_path / "out").exists()


def test_train_refuses_other_overrides_for_a_finished_run(trained):
    proc = launch("train", f"--workdir={trained}", "--config.total_steps=999", check=False)
    assert "was trained with config.total_steps=600, this command asks for 999" in \
        one_line_error(proc)
    proc = launch("train", f"--workdir={trained}", "--config.total_step=600", check=False)
    assert "unknown config key config.total_step" in one_line_error(proc)
    same = launch("train", f"--workdir={trained}", "--config.total_steps=600")
    assert "already trained" in same.stderr


def test_reproduce_forwards_overrides_to_every_training_run(tmp_path):
    root = tmp_path / "root"
    tiny = {**TINY, "total_steps": 300, "log_every": 100, "checkpoint_every": 300,
            "final_episodes": 1, "eval.workers": 1}
    proc = launch("reproduce", "--task=nav2d", "--preset=demo", "--methods=sac,smerl",
                  "--seeds=0", f"--root={root}", "--parallel=1", config=tiny)
    r_sac = json.load(open(root / "r_sac.json"))["r_sac"]
    for name in ("sac-s0", "smerl-s0"):
        cfg = json.load(open(root / name / "config.json"))
        assert cfg["total_steps"] == 300  # the user's value, not the demo preset's 10k
        assert cfg["agent"]["batch_size"] == 32 and cfg["eval"]["n_select"] == 1
        assert json.load(open(root / name / "final.json"))["env_steps"] == 300
    assert json.load(open(root / "smerl-s0" / "config.json"))["agent"]["r_sac"] == r_sac
    summary = json.load(open(root / "reproduce.json"))
    assert summary["config_overrides"]["total_steps"] == "300"
    assert "R_SAC" in proc.stdout
    # The same root with another value of an overridden key: refused before anything runs.
    mtime = os.path.getmtime(root / "reproduce.json")
    proc = launch("reproduce", "--task=nav2d", "--preset=demo", "--methods=sac,smerl",
                  "--seeds=0", f"--root={root}", config={**tiny, "total_steps": 400},
                  check=False)
    assert "was trained with config.total_steps=300, this command asks for 400" in \
        one_line_error(proc)
    assert os.path.getmtime(root / "reproduce.json") == mtime


def test_a_saved_env_section_is_kept_as_saved_not_merged_with_the_presets():
    """A run saved before a preset gained an env option (walker_velocity's robot="gym") took
    the task's default then, dm_control's robot: loading it must give it that robot, not the
    preset's (nor today's default, which is the preset's)."""
    import tasks
    from launchers import configs, runs

    config = configs.get_config("walker_velocity", "sac")
    assert config.env.robot == "gym"
    old = {**runs.config_to_json(config), "env": {}}
    loaded = runs.config_from_json(old)
    assert loaded.env.to_dict() == {"robot": "dm"}
    nav = runs.config_from_json({**runs.config_to_json(configs.get_config("nav2d", "sac")),
                                 "env": {}})
    assert nav.env.to_dict() == {}  # (nav2d has one robot)
    def mass(env):  # the dm walker weighs 28.54 kg, Gym's 23.68 kg (docs/tasks.md)
        return float(env.physics.model.body_mass.sum())

    assert mass(runs.make_env(loaded, seed=0)) == mass(tasks.load("walker_velocity", robot="dm"))
    assert mass(runs.make_env(config, seed=0)) == mass(tasks.load("walker_velocity", robot="gym"))
    assert runs.config_from_json(runs.config_to_json(config)).env.to_dict() == {"robot": "gym"}
