"""Run directories: building the env and agent of a run, checkpoints, the trained policy.

A run directory holds ``config.json`` (the full config, ``format: smerl_dmc.run/1``),
``metrics.csv``, ``checkpoints/latest.pt`` (the whole training state, resumable),
``checkpoints/policy.pt`` (the trained networks, for evaluation), ``final.json`` (written last:
the run is finished), ``eval/<perturbation>.json`` and ``recordings/``.
"""

from __future__ import annotations

import functools
import json
import os

import ml_collections
import numpy as np

import agents
import tasks
from launchers import common, configs
from smerl_dmc import checkpoint

RUN_FORMAT = "smerl_dmc.run/1"


def config_path(workdir: str) -> str:
    return os.path.join(workdir, "config.json")


def latest_checkpoint(workdir: str) -> str:
    return os.path.join(workdir, "checkpoints", "latest.pt")


def policy_checkpoint(workdir: str) -> str:
    return os.path.join(workdir, "checkpoints", "policy.pt")


def final_path(workdir: str) -> str:
    return os.path.join(workdir, "final.json")


def is_finished(workdir: str) -> bool:
    return os.path.exists(final_path(workdir))


def read_final(workdir: str) -> dict:
    if not is_finished(workdir):
        raise common.UserError(f"{workdir} has not finished training (no final.json); "
                               f"run launchers.train --workdir={workdir} --resume")
    with open(final_path(workdir)) as f:
        return json.load(f)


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


def config_to_json(config: ml_collections.ConfigDict) -> dict:
    data = json.loads(config.to_json())
    data["format"] = RUN_FORMAT
    return data


def config_from_json(data: dict) -> ml_collections.ConfigDict:
    data = {k: v for k, v in data.items() if k != "format"}
    base = configs.get_config(data["task"], data["method"])
    merged = json.loads(base.to_json())
    for key, value in data.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key].update(value)
        else:
            merged[key] = value
    return ml_collections.ConfigDict(merged)


def load_run_config(workdir: str) -> ml_collections.ConfigDict:
    return config_from_json(common.read_run_config(workdir))


def make_env(config, *, perturbation=None, level=0.0, seed=None, **extra):
    options = dict(config.env.to_dict()) if len(config.env) else {}
    options.update(extra)
    return tasks.load(config.task, perturbation=perturbation, level=level, seed=seed, **options)


def make_agent(config, env):
    if config.method == "rarl":
        rarl = agents.RarlConfig.from_dict(config.agent.to_dict())
        # The adversary pushes the robot of the training env only, through its hook
        # (tasks/adversary.py); evaluation envs come from make_env and never have one.
        if rarl.adversary_enabled and getattr(env, "adversary", None) is None:
            tasks.attach_adversary(env, rarl.adversary_bound)
        return agents.RarlAgent(env, rarl, seed=int(config.seed))
    agent_cfg = agents.DiversityConfig.from_dict(config.agent.to_dict())
    return agents.DiversityAgent(env.observation_spec(), env.action_spec(), agent_cfg,
                                 seed=int(config.seed))


def policy_state(agent) -> dict:
    """The trained networks only (no replay buffer, no optimizers): what evaluation needs."""
    return agent.policy_state_dict()


def load_policy_state(agent, state: dict) -> None:
    agent.load_policy_state_dict(state)


def load_policy(workdir: str):
    """The trained agent of a finished run (networks only), ready for ``act``."""
    config = load_run_config(workdir)
    path = policy_checkpoint(workdir)
    if not os.path.exists(path):
        raise common.UserError(f"{workdir} has no trained policy ({path}); train it first")
    env = make_env(config, seed=0)
    agent = make_agent(config, env)
    try:
        load_policy_state(agent, checkpoint.load(path))
    except checkpoint.CheckpointError as e:
        raise common.UserError(f"{path}: {e}") from None
    return agent


def _eval_env(task_config_json: str, perturbation, options: dict, level: float, seed: int):
    config = config_from_json(json.loads(task_config_json))
    return make_env(config, perturbation=perturbation, level=level, seed=seed, **options)


def eval_env_factory(config, perturbation, **options):
    """A picklable ``make_env(level, seed)`` for smerl_dmc.evaluation's worker processes."""
    return functools.partial(_eval_env, json.dumps(config_to_json(config)), perturbation, options)


def perturbation_options(config, perturbation) -> dict:
    if perturbation == "force":
        return {"mode": config.eval.force_mode}
    return {}
