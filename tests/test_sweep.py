"""launchers.sweep and launchers.grid: exact grid expansion, the local pool, kill-and-resume,
failures, Ray = local."""

import csv
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from launchers import backends, common, grid, sweep

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# A tiny nav2d SAC run: 2 episodes of 100 steps, updates from step 100, a checkpoint every 100.
TINY = {"total_steps": 200, "checkpoint_every": 100, "log_every": 100, "r_sac_episodes": 1,
        "final_episodes": 1,
        "agent.learning_starts": 100, "agent.batch_size": 32}
TIMING = ("steps_per_second", "wall_time")


def sweep_cmd(root, *args, config=TINY):
    return [sys.executable, "-m", "launchers.sweep", f"--root={root}", "--tasks=nav2d",
            "--methods=sac", *args, *[f"--config.{k}={v}" for k, v in config.items()]]


def child_env():
    return dict(os.environ, MUJOCO_GL="disable", OMP_NUM_THREADS="1",
                PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))


def run_sweep(root, *args, config=TINY, timeout=300):
    return subprocess.run(sweep_cmd(root, *args, config=config), cwd=ROOT, env=child_env(),
                          capture_output=True, text=True, timeout=timeout)


def metrics(workdir):
    with open(os.path.join(workdir, "metrics.csv"), newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


def final(workdir):
    with open(os.path.join(workdir, "final.json")) as f:
        # (code_starts grows with every resume, by design)
        return {k: v for k, v in json.load(f).items() if k not in ("wall_time", "code_starts")}


def sweep_json(root):
    with open(os.path.join(root, "sweep.json")) as f:
        return json.load(f)


# ------------------------------------------------------------------------------------------
# Grid expansion (in-process, no training)


def test_grid_expansion_is_exact_and_names_are_stable(tmp_path):
    blocks = [(["nav2d"], ["sac", "smerl"], ["agent.alpha=0.1,0.5,1,10", "agent.batch_size=32,64"])]
    out = grid.expand(blocks, [0, 1], root=str(tmp_path), r_sac={"nav2d": -7.0},
                       fixed={"total_steps": "300"})
    combos = [(r.method, r.point["agent.alpha"], r.point["agent.batch_size"], r.seed) for r in out]
    want = list(itertools.product(["sac", "smerl"], [0.1, 0.5, 1.0, 10.0], [32, 64], [0, 1]))
    assert sorted(combos) == sorted(want) and len(combos) == len(set(combos)) == 32
    names = [r.name for r in out]
    assert len(set(names)) == 32
    assert "nav2d-smerl-agent.alpha=0.5-agent.batch_size=64-s1" in names
    for r in out:
        assert r.workdir == os.path.join(str(tmp_path), r.name)
        assert r.overrides["total_steps"] == "300"
        assert float(r.overrides["agent.r_sac"]) == -7.0
        assert r.train_argv()[-len(r.overrides):] == [f"--config.{k}={v}"
                                                      for k, v in r.overrides.items()]
        assert "--resume" in r.train_argv() and f"--seed={r.seed}" in r.train_argv()
    # Same grid written differently (axis order, value order, 1 vs 1.0, a repeated value,
    # a config. prefix): the same runs under the same names.
    again = grid.expand([(["nav2d"], ["smerl", "sac"],
                           ["config.agent.batch_size=64,32", "agent.alpha=10,1.0,1,0.5,0.1"])],
                         [1, 0, 1], root=str(tmp_path), r_sac={"nav2d": -7.0},
                         fixed={"total_steps": "300"})
    assert sorted(r.name for r in again) == sorted(names)
    # No grid: one run per task x method x seed.
    plain = grid.expand([(["nav2d"], ["sac"], [])], [0, 3], root=str(tmp_path))
    assert [r.name for r in plain] == ["nav2d-sac-s0", "nav2d-sac-s3"]
    assert plain[0].point == {} and plain[0].overrides == {}


def test_fig6_preset_is_the_papers_alpha_epsilon_points(tmp_path):
    (tmp_path / "repro").mkdir()
    (tmp_path / "repro" / "r_sac.json").write_text('{"r_sac": 123.5, "eps_fraction": 0.1}')
    r_sac = grid.read_r_sac([str(tmp_path / "repro")], ["cheetah_goal"])
    assert r_sac == {"cheetah_goal": 123.5}
    (tasks, methods, axes), = sweep.PRESETS["fig6"]["blocks"]
    out = grid.expand([(tasks, methods, axes)], [0], root=str(tmp_path / "s"), r_sac=r_sac,
                       evaluate=sweep.PRESETS["fig6"]["evaluate"])
    pairs = [(r.point["agent.alpha"], r.point["agent.eps_fraction"]) for r in out]
    assert pairs == [(0.1, 0.1), (0.5, 0.1), (1.0, 0.1), (10.0, 0.1), (1.0, 0.2), (1.0, 0.3)]
    assert all(r.task == "cheetah_goal" and r.method == "smerl" for r in out)
    assert all(r.evaluate == ("obstacle", "force_pulse") for r in out)
    # the plain name 'force' is an alias of force_<eval.force_mode>; 'all' = every condition
    alias = grid.expand([(tasks, methods, axes)], [0], root=str(tmp_path / "s"), r_sac=r_sac,
                         evaluate=("force", "force_pulse"))
    assert all(r.evaluate == ("force_constant", "force_pulse") for r in alias)
    every = grid.expand([(tasks, methods, axes)], [0], root=str(tmp_path / "s"), r_sac=r_sac,
                         evaluate=("all",), fixed={"eval.force_mode": "pulse"})
    assert every[0].evaluate == ("obstacle", "force_constant", "force_pulse", "motor")
    pulse = grid.expand([(tasks, methods, axes)], [0], root=str(tmp_path / "s"),
                         r_sac=r_sac, evaluate=("force",), fixed={"eval.force_mode": "pulse"})
    assert pulse[0].evaluate == ("force_pulse",)
    assert all(float(r.overrides["agent.r_sac"]) == 123.5 for r in out)
    assert out[0].name == "cheetah_goal-smerl-agent.alpha=0.1-agent.eps_fraction=0.1-s0"
    both = grid.expand(sweep.PRESETS["sensitivity"]["blocks"], [0], root=str(tmp_path / "s"),
                        r_sac=r_sac)
    assert len(both) == 6 + 2 * 4  # fig6 + SAC+DIAYN alpha on cheetah_goal and walker_velocity


@pytest.mark.parametrize("axes, message", [
    (["agent.alpha"], "expected KEY=V1,V2"),
    (["agent.alpha="], "no values"),
    (["agent.alpha=1,,2"], "empty value"),
    (["agent.alpha,agent.eps_fraction=1,2"], "joint values must be tuples"),
    (["agent.alpha,agent.eps_fraction=(1,0.1),(2)"], "has 1 values for 2 keys"),
    (["agent.hidden_sizes=(32,32"], "unclosed"),
    (["agent.alpha=1)"], "unbalanced"),
    (["seed=1,2"], "use --seeds"),
    (["agent.alpha=1", "agent.alpha=2"], "appears in two --grid axes"),
    (["agent.nope=1"], "unknown config key config.agent.nope"),
    (["agent.alpha=abc"], "config.agent.alpha is a float"),
    (["agent.batch_size=0"], "batch_size"),
])
def test_bad_grids_are_user_errors(tmp_path, axes, message):
    with pytest.raises(common.UserError) as e:
        grid.expand([(["nav2d"], ["sac"], axes)], [0], root=str(tmp_path / "s"))
    assert message in str(e.value)
    assert not (tmp_path / "s").exists()


def test_other_bad_input(tmp_path, monkeypatch):
    cases = [
        (dict(blocks=[(["moon"], ["sac"], [])]), "unknown task 'moon'; valid: nav2d"),
        (dict(blocks=[(["nav2d"], ["ppo"], [])]), "unknown method 'ppo'; valid: sac"),
        (dict(blocks=[(["nav2d"], ["smerl"], [])]), "smerl on nav2d needs R_SAC"),
        # the gate asks for R_SAC, whatever the method is called
        (dict(blocks=[(["nav2d"], ["sac_diayn"], [])], fixed={"agent.gate": "True"}),
         "sac_diayn on nav2d needs R_SAC"),
        (dict(blocks=[(["nav2d"], ["sac"], ["agent.alpha=1"])], fixed={"agent.alpha": "2"}),
         "both fixed"),
        (dict(blocks=[(["nav2d"], ["sac"], [])], evaluate=["obstacle"]), "valid: barrier_plus"),
    ]
    for kwargs, message in cases:
        with pytest.raises(common.UserError) as e:
            grid.expand(kwargs.pop("blocks"), [0], root=str(tmp_path / "s"), **kwargs)
        assert message in str(e.value)
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(common.UserError, match=r"pip install -e \.\[ray\]"):
        backends.import_ray()
    assert not (tmp_path / "s").exists()


def test_r_sac_goes_to_the_configs_that_have_it_and_only_the_gate_needs_it(tmp_path):
    out = grid.expand([(["nav2d"], ["sac", "rarl"], [])], [0], root=str(tmp_path / "s"),
                      r_sac={"nav2d": -7.0})
    assert {r.method: r.overrides.get("agent.r_sac") for r in out} == {"sac": "-7.0",
                                                                       "rarl": None}
    ungated = grid.expand([(["nav2d"], ["smerl"], [])], [0], root=str(tmp_path / "s"),
                          fixed={"agent.gate": "False"})
    assert [r.method for r in ungated] == ["smerl"]
    assert not (tmp_path / "s").exists()


def test_cli_bad_input_is_one_line_exit_2(tmp_path):
    root = tmp_path / "s"
    proc = run_sweep(root, "--grid=agent.alpha=0.1,,1")
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "error: empty value in --grid=agent.alpha=0.1,,1 (values are separated by single commas)"]
    assert not root.exists()


# ------------------------------------------------------------------------------------------
# Running sweeps: 2 tiny nav2d SAC runs (seeds 0 and 1)


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """seeds 0 and 1 on the local pool, side by side, plus seed 2 whose checkpoint is corrupt."""
    root = tmp_path_factory.mktemp("local")
    bad = root / "nav2d-sac-s2" / "checkpoints"
    bad.mkdir(parents=True)
    (bad / "latest.pt").write_bytes(b"not a checkpoint")
    t0 = time.perf_counter()
    proc = run_sweep(root, "--seeds=0,1,2", "--parallel=3")
    return root, proc, time.perf_counter() - t0


def test_local_backend_runs_two_runs_in_parallel(local_sweep):
    root, proc, _ = local_sweep
    lines = [ln.strip() for ln in proc.stderr.splitlines()]
    events = [ln.split()[0] for ln in lines if ln.startswith(("started", "done", "FAILED"))]
    assert events[:3] == ["started"] * 3, proc.stderr  # s0, s1 (and s2) at once
    data = sweep_json(root)
    assert data["format"] == "smerl_dmc.sweep/1" and data["backend"] == "local"
    by_name = {r["name"]: r for r in data["runs"]}
    for seed in (0, 1):
        r = by_name[f"nav2d-sac-s{seed}"]
        assert r["status"] == "trained" and r["env_steps"] == 200, r
        assert r["mean_return"] == final(r["workdir"])["mean_return"]
        assert f"nav2d-sac-s{seed}" in proc.stdout  # summary table
    assert metrics(root / "nav2d-sac-s0") != metrics(root / "nav2d-sac-s1")  # seeds differ


def test_failing_run_is_reported_and_does_not_stop_the_others(local_sweep):
    root, proc, _ = local_sweep
    assert proc.returncode == 1, proc.stderr
    r = {r["name"]: r for r in sweep_json(root)["runs"]}["nav2d-sac-s2"]
    assert r["status"] == "FAILED" and r["returncode"] == 2
    assert "checkpoint" in open(r["log"]).read().lower()
    table = [ln for ln in proc.stdout.splitlines() if ln.startswith("nav2d-sac-s2")]
    assert len(table) == 1 and "FAILED" in table[0] and r["log"] in table[0]
    assert "FAILED: nav2d-sac-s2" in proc.stdout
    assert all(os.path.exists(root / f"nav2d-sac-s{s}" / "final.json") for s in (0, 1))


def _processes_using(path):
    found = []
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    if str(path).encode() in f.read():
                        found.append(int(pid))
            except OSError:
                pass
    return found


def test_killed_sweep_resumes_without_retraining(tmp_path, local_sweep):
    """Seed 0 is finished (copied from the local sweep), seed 1 is killed mid-way, re-run."""
    local_root, root = local_sweep[0], tmp_path / "s"
    s0, s1 = root / "nav2d-sac-s0", root / "nav2d-sac-s1"
    shutil.copytree(local_root / "nav2d-sac-s0", s0)
    stamps = {p: os.stat(s0 / p).st_mtime_ns for p in ("final.json", "checkpoints/latest.pt",
                                                         "metrics.csv")}
    proc = subprocess.Popen(sweep_cmd(root, "--seeds=0,1", "--parallel=1"), cwd=ROOT,
                            env=child_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while not (s1 / "checkpoints" / "latest.pt").exists() and proc.poll() is None \
            and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)  # the sweep alone: its trainer must not outlive it
    proc.wait()
    assert not (s1 / "final.json").exists(), "killed too late"
    deadline = time.time() + 10
    while _processes_using(s1) and time.time() < deadline:
        time.sleep(0.05)
    assert not _processes_using(s1), "a trainer outlived the killed sweep"
    again = run_sweep(root, "--seeds=0,1", "--parallel=1")
    assert again.returncode == 0, again.stderr
    assert "1 already finished, 1 to train" in again.stderr
    assert {p: os.stat(s0 / p).st_mtime_ns for p in stamps} == stamps  # not retrained
    status = {r["name"]: r["status"] for r in sweep_json(root)["runs"]}
    assert status == {"nav2d-sac-s0": "skipped", "nav2d-sac-s1": "resumed"}
    assert "resuming at step" in open(root / "logs" / "nav2d-sac-s1.log").read()
    # The resumed run equals the uninterrupted one of the local sweep (same seed, same config).
    assert metrics(s1) == metrics(local_root / "nav2d-sac-s1")
    assert final(s1) == final(local_root / "nav2d-sac-s1")


def test_reused_root_with_another_config_is_refused(tmp_path, local_sweep):
    root = tmp_path / "s"
    shutil.copytree(local_sweep[0] / "nav2d-sac-s0", root / "nav2d-sac-s0")
    plan = grid.expand([(["nav2d"], ["sac"], [])], [0], root=str(root),
                        fixed={**TINY, "total_steps": 400})
    with pytest.raises(common.UserError) as e:
        grid.check_existing(plan, {})
    assert "trained with config.total_steps=200, this command asks for 400" in str(e.value)
    grid.check_existing(grid.expand([(["nav2d"], ["sac"], [])], [0], root=str(root),
                                      fixed=TINY), {})  # the same config is fine
    # Keys the previous sweep on this root overrode count too: dropping one is refused.
    plan = grid.expand([(["nav2d"], ["sac"], [])], [0], root=str(root),
                        fixed={k: v for k, v in TINY.items() if k != "total_steps"})
    with pytest.raises(common.UserError, match="config.total_steps=200"):
        grid.check_existing(plan, {"nav2d-sac-s0": {"overrides": TINY}})


def _then_jobs(tmp_path):
    """A (then A1, A2), B failing (then B1), C: each appends its name to order.txt."""
    from launchers import pool

    order = tmp_path / "order.txt"

    def job(name, rc=0, then=()):
        code = f"open({str(order)!r}, 'a').write({name!r} + '\\n'); raise SystemExit({rc})"
        return pool.Job(name, [sys.executable, "-c", code], str(tmp_path / f"{name}.log"),
                        then=list(then))

    jobs = [job("A", then=[job("A1"), job("A2")]), job("B", rc=3, then=[job("B1")]), job("C")]
    return jobs, order


@pytest.mark.parametrize("backend", ["local", pytest.param("ray", marks=pytest.mark.ray)])
def test_then_jobs_run_once_their_job_succeeded_and_never_after_a_failure(tmp_path, backend):
    if backend == "ray":
        pytest.importorskip("ray")
        runner = backends.RayBackend(None, parallel=1)
    else:
        runner = backends.LocalBackend(parallel=1)
    jobs, order = _then_jobs(tmp_path)
    try:
        runner.run(jobs)
    finally:
        runner.close()
    ran = order.read_text().split()
    assert sorted(ran) == ["A", "A1", "A2", "B", "C"]
    assert ran.index("A") < ran.index("A1") and ran.index("A") < ran.index("A2")
    if backend == "local":  # the pool starts a job's followers ahead of the jobs still waiting
        assert ran == ["A", "A1", "A2", "B", "C"]
    a, b, c = jobs
    assert [a.returncode, *[j.returncode for j in a.then], b.returncode, c.returncode] == \
        [0, 0, 0, 3, 0]
    assert b.then[0].returncode is None  # never started


def test_each_run_is_evaluated_as_soon_as_it_is_trained(tmp_path):
    root = tmp_path / "s"
    proc = run_sweep(root, "--seeds=0,1", "--parallel=1", "--evaluate=barrier_plus",
                     config={**TINY, "eval.n_select": 1, "eval.n_report": 1})
    assert proc.returncode == 0, proc.stderr
    started = [ln.strip().split(" (log")[0] for ln in proc.stderr.splitlines()
               if ln.strip().startswith("started")]
    assert started == [
        "started nav2d-sac-s0", "started nav2d-sac-s0 eval barrier_plus",
        "started nav2d-sac-s1", "started nav2d-sac-s1 eval barrier_plus"], proc.stderr
    assert "evaluating: 0 (run, condition) pairs (2 evaluated as their runs finished)" in \
        proc.stderr
    assert {r["name"]: r["eval"] for r in sweep_json(root)["runs"]} == {
        "nav2d-sac-s0": {"barrier_plus": "done"}, "nav2d-sac-s1": {"barrier_plus": "done"}}
    # A finished run that lacks an evaluation is evaluated before any training starts.
    os.remove(root / "nav2d-sac-s1" / "eval" / "barrier_plus.json")
    shutil.rmtree(root / "nav2d-sac-s0")
    again = run_sweep(root, "--seeds=0,1", "--parallel=1", "--evaluate=barrier_plus",
                      config={**TINY, "eval.n_select": 1, "eval.n_report": 1})
    assert again.returncode == 0, again.stderr
    started = [ln.strip().split(" (log")[0] for ln in again.stderr.splitlines()
               if ln.strip().startswith("started")]
    assert started == ["started nav2d-sac-s1 eval barrier_plus", "started nav2d-sac-s0",
                       "started nav2d-sac-s0 eval barrier_plus"], again.stderr


@pytest.mark.ray
def test_ray_backend_equals_local_backend(tmp_path, local_sweep):
    pytest.importorskip("ray")
    root = tmp_path / "ray"
    proc = run_sweep(root, "--seeds=0,1", "--backend=ray", "--parallel=2")
    assert proc.returncode == 0, proc.stderr
    data = sweep_json(root)
    assert data["backend"] == "ray"
    assert [r["status"] for r in data["runs"]] == ["trained", "trained"]
    local_root = local_sweep[0]
    for name in ("nav2d-sac-s0", "nav2d-sac-s1"):
        assert metrics(root / name) == metrics(local_root / name)
        assert final(root / name) == final(local_root / name)


def test_reproduce_runs_keep_their_names_in_the_one_scheme():
    """reproduce's runs sit at the preset's point: ``<method>-s<seed>``, the directories of the
    committed reproduce roots; a sweep's names add the task and the grid point."""
    from launchers import reproduce

    assert grid.run_name("sac", 0) == "sac-s0"
    assert grid.run_name("sac", 0, task="nav2d") == "nav2d-sac-s0"
    assert grid.run_name("smerl", 2, {"agent.alpha": 1.0}, task="nav2d") == \
        "nav2d-smerl-agent.alpha=1.0-s2"
    root = os.path.join(ROOT, "results", "nav2d_paper")
    p = reproduce.plan("nav2d", "paper")
    overrides = reproduce.training_overrides("nav2d", ("sac", "smerl") + p["methods"],
                                             p["overrides"], {})
    pairs = [(m, s) for m in p["methods"] for s in p["seeds"]]
    planned = reproduce.grid_runs(root, "nav2d", pairs, overrides, r_sac=-7.0,
                                  conditions=p["conditions"])
    assert sorted(r.name for r in planned) == sorted(
        d for d in os.listdir(root) if os.path.exists(os.path.join(root, d, "config.json")))
    assert planned[0].log() == os.path.join(root, "logs", "sac-s0.log")
    assert all(os.path.exists(r.log()) for r in planned)
    grid.check_existing(reproduce.grid_runs(root, "nav2d", pairs, overrides))


def test_one_sweep_or_reproduce_at_a_time_per_root(tmp_path):
    with sweep.holding(str(tmp_path)):
        with pytest.raises(common.UserError, match="another sweep or reproduce is running"):
            with sweep.holding(str(tmp_path)):
                pass
    with sweep.holding(str(tmp_path)):  # released at the end of the block
        pass
