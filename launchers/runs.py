"""Run directories: building the env and agent of a run, checkpoints, the trained policy.

A run directory holds ``config.json`` (the full config, ``format: smerl_dmc.run/1``),
``metrics.csv``, ``checkpoints/latest.pt`` (the whole training state, resumable),
``checkpoints/policy.pt`` (the trained networks, for evaluation), ``final.json`` (written last:
the run is finished), ``eval/<perturbation>.json``, ``recordings/``, and ``run.json`` (the run's
random identity, which each of its checkpoints records: a resume from another run's checkpoint
is refused, docs/errors.md).

Every load of a run checks its config.json (``read_run_config``: task, method and the agent
section's defining fields against the method's preset) and, for the policy, that config.json
is the task and method the policy was trained on (``Run.policy``). ``Run.open(workdir)`` does
the first once and is what evaluation, recording and their worker processes receive.
"""

from __future__ import annotations

import functools
import json
import os
import uuid
from collections.abc import Mapping

import ml_collections
import numpy as np

import agents
import tasks
from launchers import common, configs, locks
from smerl_dmc import checkpoint, cpu, memory

RUN_FORMAT = "smerl_dmc.run/1"


def config_path(workdir: str) -> str:
    return os.path.join(workdir, "config.json")


def latest_checkpoint(workdir: str) -> str:
    return os.path.join(workdir, "checkpoints", "latest.pt")


def policy_checkpoint(workdir: str) -> str:
    return os.path.join(workdir, "checkpoints", "policy.pt")


def final_path(workdir: str) -> str:
    return os.path.join(workdir, "final.json")


def diverged_path(workdir: str) -> str:
    return os.path.join(workdir, "diverged.json")


def run_id_path(workdir: str) -> str:
    return os.path.join(workdir, "run.json")


RUN_ID_FORMAT = "smerl_dmc.run-id/1"


def read_run_id(workdir: str) -> str | None:
    """The run's identity (``run.json``: a random id written when the run starts from step 0,
    stored in each of its checkpoints); None for a run directory written before run ids
    existed."""
    path = run_id_path(workdir)
    if not os.path.exists(path):
        return None
    data = common.read_json(path, "the run's identity",
                            f"delete it (the next checkpoint of {workdir} is then trusted as "
                            "the run's own)")
    if not isinstance(data, dict) or not isinstance(data.get("run_id"), str):
        raise common.UserError(f"{path} is not a smerl_dmc run.json (a JSON object with a "
                               f"run_id); delete it (the next checkpoint of {workdir} is then "
                               "trusted as the run's own)")
    return data["run_id"]


def write_run_id(workdir: str, run_id: str | None = None) -> str:
    """Writes ``run.json`` with ``run_id`` (default: a new random id); returns the id."""
    run_id = run_id or uuid.uuid4().hex
    common.atomic_write_json(run_id_path(workdir), {"format": RUN_ID_FORMAT, "run_id": run_id})
    return run_id


def is_finished(workdir: str) -> bool:
    return os.path.exists(final_path(workdir))


def read_final(workdir: str) -> dict:
    """final.json of a finished run; a missing, corrupt or malformed one raises UserError
    saying what to do (a run's last checkpoint rewrites it: ``--resume``)."""
    if not is_finished(workdir):
        raise common.UserError(f"{workdir} has not finished training (no final.json); "
                               f"run launchers.train --workdir={workdir} --resume")
    path = final_path(workdir)
    redo = (f"delete it and run launchers.train --workdir={workdir} --resume to write it again "
            "from the run's last checkpoint")
    final = common.read_json(path, "a finished run's summary", redo)
    if not isinstance(final, dict) or not isinstance(final.get("latent_returns"), list):
        raise common.UserError(f"{path} is not a smerl_dmc final.json (a JSON object with "
                               f"env_steps and latent_returns); {redo}")
    steps = final.get("env_steps")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise common.UserError(f"{path} records no training (env_steps={steps!r}); this run "
                               "was never trained: train it again in a new workdir")
    return final


MAX_SEED = 2 ** 32 - 1
# Top-level counts and intervals of a run's config: key -> smallest valid value.
_COUNTS = {"total_steps": 1, "checkpoint_every": 1, "log_every": 1, "final_episodes": 1,
           "r_sac_episodes": 1, "eval.n_select": 1, "eval.n_report": 1, "eval.workers": 0,
           "eval.seed": 0}


def _check_int(key: str, value, low: int, high: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise common.UserError(f"config.{key} must be an integer; got {value!r}")
    if value < low or (high is not None and value > high):
        valid = f"{low}..{high}" if high is not None else f">= {low}"
        raise common.UserError(f"config.{key}={value} is out of range; valid: {valid}")


def check_config(config) -> None:
    """Refuses, in one UserError naming the key and its valid range, a config that could not
    train: every count, interval and size is range-checked (a zero or negative interval would
    never advance; a zero budget would "finish" untrained), the agent's section is checked by
    its config class, and the evaluation settings name real conditions. Builds nothing, writes
    nothing."""
    _check_int("seed", config.seed, 0, MAX_SEED)
    for key, low in _COUNTS.items():
        _check_int(key, common.lookup(config, key), low)
    mode = config.eval.force_mode
    if mode not in tasks.FORCE_MODES:
        raise common.UserError(f"config.eval.force_mode={mode!r}; valid: "
                               + ", ".join(tasks.FORCE_MODES))
    for name in config.eval.perturbations:
        try:
            configs.resolve_condition(config.task, name, mode)
        except ValueError as e:
            raise common.UserError(f"config.eval.perturbations: {e}") from None
    try:
        agents.parse_agent_config(config.method, config.agent.to_dict())
    except (ValueError, TypeError) as e:
        raise common.UserError(f"config.agent: {e}") from None


def replay_capacity(config) -> int | None:
    """The transitions the run's replay buffer holds: its agent's ``buffer_size`` (or
    ``buffer_episodes`` × ``max_episode_steps``), at most ``total_steps``, the transitions the
    run can ever store (a larger buffer would never fill: clipping it changes no number,
    smerl_dmc/replay.py); None for an agent without a replay buffer (RARL)."""
    if agents.family(config.method) != agents.DIVERSITY:
        return None
    section = agents.parse_agent_config(config.method, config.agent.to_dict())
    return max(1, min(section.buffer_capacity(), int(config.total_steps)))


def _agent_run_config(config, buffer_size: int | None) -> dict:
    """What ``agents.make_agent`` reads of a run config (method, seed, agent section), with the
    agent's replay buffer sized ``buffer_size`` transitions (None: as the config says)."""
    section = config.agent.to_dict()
    if buffer_size is not None:
        section["buffer_size"] = int(buffer_size)
    return {"method": config.method, "seed": config.seed, "agent": section}


_PART_NAMES = {"replay": "replay buffer", "checkpoint": "its copy in each checkpoint",
               "networks": "networks and optimiser", "activations": "update activations",
               "batch": "on-policy batch"}


def memory_estimate(config, env) -> dict[str, int]:
    """Bytes, by part, the run's agent needs on ``env`` (``agents.memory_estimate``), with its
    replay buffer as ``make_agent`` sizes it (``replay_capacity``); nothing is built."""
    return agents.memory_estimate(_agent_run_config(config, replay_capacity(config)), env)


def _device(config):
    import torch

    if agents.family(config.method) != agents.DIVERSITY:
        return torch.device("cpu")
    return agents.parse_agent_config(config.method, config.agent.to_dict()).resolved_device()


def _describe_parts(parts: dict[str, int], capacity: int | None) -> str:
    out = []
    for name, n in parts.items():
        label = _PART_NAMES.get(name, name)
        if name == "replay" and capacity is not None:
            label += f" of {capacity:,} transitions"
        out.append(f"{label} {memory.format_bytes(n)}")
    return ", ".join(out)


def check_memory(config, env, *, claimed: int = 0) -> int:
    """Refuses (UserError, one line) a run whose estimated memory (``memory_estimate``), with
    ``claimed`` bytes of other runs of this process, is more than ``memory.max_fraction()``
    (50%) of this machine's physical memory; on a CUDA device the replay buffer and the
    networks are compared with the GPU's memory instead. Returns the host bytes."""
    parts = memory_estimate(config, env)
    total = sum(parts.values())
    try:
        fraction = memory.max_fraction()
    except ValueError as e:
        raise common.UserError(str(e)) from None
    device = _device(config)
    capacity = replay_capacity(config)
    host, host_parts = total, parts
    if device.type == "cuda":
        import torch

        # the buffer's copy in a checkpoint is on the host, the rest on the GPU
        host_parts = {k: v for k, v in parts.items() if k == "checkpoint"}
        host = sum(host_parts.values())
        on_gpu = {k: v for k, v in parts.items() if k != "checkpoint"}
        gpu = torch.cuda.get_device_properties(device).total_memory
        if total - host > fraction * gpu:
            raise common.UserError(
                f"config.agent needs about {memory.format_bytes(total - host)} of {device} "
                f"memory ({_describe_parts(on_gpu, capacity)}): more than {fraction:.0%} of "
                f"its {memory.format_bytes(gpu)}; " + _what_to_lower(parts))
    physical = memory.physical_memory()
    if physical and claimed + host > fraction * physical:
        others = (f", beside {memory.format_bytes(claimed)} for the other runs of this process"
                  if claimed else "")
        raise common.UserError(
            f"config.agent needs about {memory.format_bytes(host)} of memory "
            f"({_describe_parts(host_parts, capacity)}){others}: more than {fraction:.0%} of this "
            f"machine's {memory.format_bytes(physical)}; " + _what_to_lower(parts))
    return host


def _what_to_lower(parts: dict[str, int]) -> str:
    big = max(parts, key=parts.get)
    what = {"replay": "config.agent.buffer_size or buffer_episodes (the buffer holds at most "
                      "config.total_steps transitions)",
            "checkpoint": "config.agent.buffer_size or buffer_episodes (the buffer holds at "
                          "most config.total_steps transitions)",
            "batch": "config.agent.batch_size"}.get(big, "config.agent.hidden_sizes")
    return (f"lower {what}, or allow a larger share with ${memory.FRACTION_ENV} (now "
            f"{memory.max_fraction():g})")


def bf16_warning(config) -> str | None:
    """One warning line for a run that asks for bf16 on a CPU device without native bf16
    (``smerl_dmc.cpu.has_native_bf16``): torch emulates it there, and training is much slower
    than in fp32; None otherwise."""
    if agents.family(config.method) != agents.DIVERSITY or not config.agent.get("bf16"):
        return None
    if _device(config).type != "cpu" or cpu.has_native_bf16():
        return None
    return (f"warning: config.agent.bf16=true, but this CPU, {cpu.describe()}, has no native "
            "bf16 (AVX-512 BF16 or AMX): torch emulates bf16 here and training is much slower "
            "than in fp32 (about 16x on an AVX2-only AMD EPYC, benchmarks/train_throughput.py);"
            " --config.agent.bf16=false trains in fp32")


class RunLock(locks.DirLock):
    """The one writer of a run directory: an exclusive ``flock`` on ``DIR/.lock``, held for the
    run's life (``with RunLock(workdir): ...``; ``launchers.locks.DirLock``).

    The kernel releases it on any exit of the holder, SIGKILL and crashes included, so a lock is
    never stuck. The file records the holder's pid while it runs and is emptied on a clean
    release: a free lock whose file still names a pid was left by a process that was killed or
    crashed (or was copied with the directory); it is taken over with a note saying which
    (``locks.takeover_note``). A lock held by a live process refuses the second writer in one
    line, naming that pid."""

    NAME = ".lock"

    def __init__(self, workdir: str):
        self.workdir = workdir
        super().__init__(
            workdir, self.NAME, holder="training process", what="the run",
            busy=lambda pid: (f"{workdir} is in use by another training process (pid {pid}): "
                              "one run directory has one writer; wait for it to end, or stop "
                              "it and --resume"))


R_SAC_DEFINITION = ("mean return of the final SAC seed-0 policy in fresh stochastic episodes on "
                    "the training task (final.json stochastic_episode_returns[0])")
R_SAC_MIN_EPISODES = 20


def r_sac_record(final: dict, task: str, eps_fraction: float, source: str) -> dict:
    """R_SAC and what stands beside it in ``r_sac.json``, from a finished SAC run's final.json.

    R_SAC is the mean return of the SAC policy's fresh *stochastic* episodes: SMERL's gate
    compares the returns of stochastic training episodes with R_SAC − ε, so R_SAC is measured on
    the same kind of episode (docs/protocol.md). The deterministic mean, the stochastic median
    and the spread are recorded beside it."""
    episodes = final.get("stochastic_episode_returns")
    if not episodes:
        raise common.UserError(
            f"{source}: final.json has no stochastic_episode_returns (trained before R_SAC was "
            "measured on stochastic episodes); retrain it, or pass R_SAC explicitly")
    returns = np.asarray(episodes[0], dtype=float)
    r_sac = float(returns.mean())
    return {
        "task": task, "r_sac": r_sac, "eps_fraction": float(eps_fraction),
        "threshold": r_sac - float(eps_fraction) * abs(r_sac),
        "definition": R_SAC_DEFINITION, "source": source,
        "episodes": int(len(returns)),
        "stochastic_median": float(np.median(returns)),
        "stochastic_std": float(returns.std()),
        "stochastic_min": float(returns.min()), "stochastic_max": float(returns.max()),
        "stochastic_q25_q75": [float(q) for q in np.quantile(returns, [0.25, 0.75])],
        "deterministic_return": float(final["latent_returns"][0]),
        "training_return": final.get("training_return"),
        "stochastic_returns": [float(r) for r in returns],
    }


def code_version() -> dict:
    """The git commit of the code that runs (``dirty``: tracked files differ from it), or
    nulls outside a git checkout."""
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        commit = subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", root, "status", "--porcelain",
                                 "--untracked-files=no"], capture_output=True, text=True,
                                timeout=10, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": bool(status.strip())}


def code_path(workdir: str) -> str:
    return os.path.join(workdir, "code.json")


def record_code_start(workdir: str, env_steps: int) -> list[dict]:
    """Appends the running code's version and the step it starts from to ``code.json`` (one
    entry per start or resume of the run; a fresh start replaces the file); returns the list."""
    starts = []
    if env_steps > 0 and os.path.exists(code_path(workdir)):
        try:
            with open(code_path(workdir)) as f:
                starts = list(json.load(f).get("starts", []))
        except (OSError, ValueError, AttributeError):
            starts = []
    starts.append({**code_version(), "env_steps": int(env_steps)})
    common.atomic_write_json(code_path(workdir), {"starts": starts})
    return starts


def config_to_json(config: ml_collections.ConfigDict) -> dict:
    data = json.loads(config.to_json())
    data["format"] = RUN_FORMAT
    return data


def config_from_json(data: dict) -> ml_collections.ConfigDict:
    data = {k: v for k, v in data.items() if k != "format"}
    base = configs.get_config(data["task"], data["method"])
    merged = json.loads(base.to_json())
    for key, value in data.items():
        # config.env is the run's tasks.load options as saved: an option it does not name took
        # the task's default when the run was made (a preset's env may have changed since)
        if isinstance(value, dict) and isinstance(merged.get(key), dict) and key != "env":
            merged[key].update(value)
        else:
            merged[key] = value
    env = merged.get("env")
    if (isinstance(env, dict) and "robot" not in env
            and tasks.spec(merged["task"]).robot_option):
        # a locomotion run saved without a robot was made when tasks.load's default robot
        # was dm_control's (it is the preset's, Gym's, since): it keeps the robot it had
        merged["env"] = {**env, "robot": "dm"}
    return ml_collections.ConfigDict(merged)


def completed(saved: dict) -> dict:
    """A saved config.json as today's code writes it: the fields added since it was saved at
    their preset values (what ``config_from_json`` gives them), so that a run saved before a
    new config field existed still matches a command that asks for what it was trained with."""
    return config_to_json(config_from_json(saved))


def check_saved_config(saved: dict, path: str) -> None:
    """Refuses (UserError naming ``path``) a saved config.json that cannot be the run's: no
    task or method, or unknown ones, a seed that is not one, an agent section that is not one
    of its method (``agents.method_mismatches``: e.g. ``method: "sac"`` beside a 5-latent gated
    agent, a run relabelled by an edit) or that its method's config class refuses. Fields a
    config.json written by earlier code lacks take their preset values (``config_from_json``)
    and are never refused for being absent."""
    restore = ("restore the run's own config.json (an edited config.json relabels the run "
               "and everything computed from it)")
    for key, valid in (("task", tasks.TASKS), ("method", configs.ALL_METHODS)):
        if key not in saved:
            raise common.UserError(f"{path} names no {key}; valid: {', '.join(valid)}; "
                                   + restore)
        if not isinstance(saved[key], str) or saved[key] not in valid:
            raise common.UserError(f"{path}: unknown {key} {saved[key]!r}; valid: "
                                   f"{', '.join(valid)}; " + restore)
    seed = saved.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise common.UserError(f"{path}: seed {seed!r} is not a run seed (an integer in "
                               f"0..{MAX_SEED}); " + restore)
    if not isinstance(saved.get("agent", {}), Mapping):
        raise common.UserError(f"{path}: agent is {saved['agent']!r}, not a section of "
                               "settings; " + restore)
    method = saved["method"]
    agent = config_from_json(saved).agent.to_dict()
    wrong = agents.method_mismatches(method, agent)
    if wrong:
        raise common.UserError(f"{path}: its agent section is not a {method} agent ("
                               + ", ".join(wrong) + "); " + restore)
    try:
        agents.parse_agent_config(method, agent)
    except (ValueError, TypeError) as e:
        raise common.UserError(f"{path}: agent: {e}; " + restore) from None


def read_run_config(workdir: str) -> dict:
    """A run's saved config.json, checked (``check_saved_config``): what every launcher that
    loads a run reads."""
    saved = common.read_run_config(workdir)
    check_saved_config(saved, config_path(workdir))
    return saved


def load_run_config(workdir: str) -> ml_collections.ConfigDict:
    return config_from_json(read_run_config(workdir))


def make_env(config, *, perturbation=None, level=0.0, seed=None, **extra):
    options = dict(config.env.to_dict()) if len(config.env) else {}
    options.update(extra)
    return tasks.load(config.task, perturbation=perturbation, level=level, seed=seed, **options)


def make_agent(config, env, *, policy_only: bool = False):
    """The run's agent (``agents.make_agent``), its replay buffer sized ``replay_capacity``
    (at most ``total_steps``; with ``policy_only``, one transition: an agent built to act,
    never to learn, needs none). A RARL agent's adversary pushes the robot of the training env
    only, through its hook (tasks/adversary.py); evaluation envs come from make_env and never
    have one."""
    capacity = replay_capacity(config)
    if capacity is not None and policy_only:
        capacity = 1
    return agents.make_agent(_agent_run_config(config, capacity), env,
                             attach_adversary=tasks.attach_adversary)


def policy_state(agent) -> dict:
    """The trained networks only (no replay buffer, no optimizers): what evaluation needs."""
    return agent.policy_state_dict()


def load_policy_state(agent, state: dict) -> None:
    agent.load_policy_state_dict(state)


class Run:
    """One run directory with its config read and checked once (``Run.open``): what
    evaluation, recording, their environment factories and their worker processes receive.

    ``config`` is the run's full config (a ConfigDict); ``env`` builds one of its environments,
    ``env_factory`` a picklable ``make_env(level, seed)`` for evaluation's workers, ``policy``
    loads its trained policy. A Run pickles as its workdir and its checked config (JSON), so a
    worker process neither reads config.json nor rebuilds the config from its preset."""

    def __init__(self, workdir: str | None, config: ml_collections.ConfigDict):
        self.workdir = workdir
        self.config = config

    @classmethod
    def open(cls, workdir: str) -> Run:
        """The run in ``workdir``, its config.json read and checked (``read_run_config``):
        UserError naming what is wrong and how to recover."""
        return cls(workdir, load_run_config(workdir))

    def __getstate__(self) -> dict:
        return {"workdir": self.workdir, "config": json.dumps(config_to_json(self.config))}

    def __setstate__(self, state: dict) -> None:
        data = json.loads(state["config"])
        data.pop("format", None)
        self.workdir, self.config = state["workdir"], ml_collections.ConfigDict(data)

    def __repr__(self) -> str:
        c = self.config
        return f"Run({self.workdir!r}: {c.task}/{c.method}/s{c.seed})"

    def env(self, *, perturbation=None, level=0.0, seed=None, **extra):
        """One of the run's environments (``make_env``: its task with its config.env options,
        under ``perturbation`` at ``level``)."""
        return make_env(self.config, perturbation=perturbation, level=level, seed=seed, **extra)

    def env_factory(self, perturbation, **options):
        """A picklable ``make_env(level, seed)`` for smerl_dmc.evaluation's worker processes."""
        return functools.partial(_run_env, self, perturbation, options)

    def policy(self):
        """The trained agent of the finished run (networks only), ready for ``act``; refuses
        (UserError) a missing or unreadable policy.pt and a config.json that is not the one
        the policy was trained under."""
        workdir, config = self.workdir, self.config
        path = policy_checkpoint(workdir)
        if not os.path.exists(path):
            if is_finished(workdir) and os.path.exists(latest_checkpoint(workdir)):
                raise common.UserError(
                    f"{workdir} has no trained policy ({path}) although it finished training; "
                    f"launchers.train --workdir={workdir} --resume rebuilds it from "
                    f"{latest_checkpoint(workdir)}")
            raise common.UserError(f"{workdir} has no trained policy ({path}); train it first")
        env = self.env(seed=0)
        agent = make_agent(config, env, policy_only=True)
        try:
            state = checkpoint.load(path)
            _check_policy_matches(workdir, config, agent, state, path)
            load_policy_state(agent, state)
        except checkpoint.CheckpointError as e:
            raise common.UserError(f"{path}: {e}") from None
        return agent


def _run_env(run: Run, perturbation, options: dict, level: float, seed: int):
    return run.env(perturbation=perturbation, level=level, seed=seed, **options)


def load_policy(workdir: str):
    """The trained agent of a finished run (``Run.open(workdir).policy()``)."""
    return Run.open(workdir).policy()


def check_trained_method(workdir: str, config, state, path: str) -> None:
    """Refuses a config.json whose method is not the one the agent state at ``path`` (a policy,
    or a checkpoint's agent) was trained as (its agent config's ``method``)."""
    trained = (state.get("config") or {}).get("method") if isinstance(state, Mapping) else None
    if trained is not None and trained != config.method:
        raise common.UserError(f"{config_path(workdir)} says method {config.method!r}, but "
                               f"{path} holds a {trained!r} policy; config.json was edited or "
                               "belongs to another run: restore the run's own config.json")


def check_finished_policy(workdir: str, config) -> None:
    """``check_trained_method`` against a finished run's policy.pt (when there is one)."""
    path = policy_checkpoint(workdir)
    if os.path.exists(path):
        try:
            state = checkpoint.load(path)
        except checkpoint.CheckpointError as e:
            raise common.UserError(f"{path}: {e}") from None
        check_trained_method(workdir, config, state, path)


def _check_policy_matches(workdir: str, config, agent, state, path: str) -> None:
    """Refuses a config.json that disagrees with the policy trained under it: another method
    than the policy's, or a task whose observations or actions have other sizes."""
    if not isinstance(state, Mapping):
        return  # (load_policy_state refuses it)
    check_trained_method(workdir, config, state, path)
    restore = ("config.json was edited or belongs to another run: restore the run's own "
               "config.json")
    sizes = {"observation": (state.get("observation_size"), agent.observation_size),
             "action": (state.get("action_size"), agent.action_size)}
    wrong = [f"{k}s of size {have} (the policy's: {saved})"
             for k, (saved, have) in sizes.items() if saved is not None and saved != have]
    if wrong:
        raise common.UserError(f"{config_path(workdir)} says task {config.task!r}, with "
                               + " and ".join(wrong) + f", which is not the task {path} was "
                               "trained on; " + restore)


def eval_env_factory(config, perturbation, **options):
    """A picklable ``make_env(level, seed)`` of ``config``'s task, for a config in hand that
    is no run directory's yet (a training run's own evaluations): ``Run.env_factory``."""
    return Run(None, config).env_factory(perturbation, **options)


def perturbation_options(config, perturbation) -> dict:
    if perturbation == "force":
        return {"mode": config.eval.force_mode}
    return {}
