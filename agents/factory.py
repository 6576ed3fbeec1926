"""The one place that turns a method's configuration into its agent.

Two agent families serve the methods: the diversity agent (``agents.METHODS``, the presets of
agents/config.py) and RARL (agents/rarl.py). ``family(method)`` names a method's family,
``parse_agent_config(method, values)`` builds and checks its config class, and
``make_agent(run_config, env)`` builds the agent of a run config (``method``, ``seed`` and the
``agent`` section, as launchers.configs writes it) on an environment::

    agent = agents.make_agent(config, env, attach_adversary=tasks.attach_adversary)

RARL trains against an adversary that pushes the robot through the training environment's hook;
``attach_adversary(env, bound)`` gives an environment without one its hook (the agents do not
build environments themselves).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from agents.config import METHODS, DiversityConfig
from agents.config import method_mismatches as diversity_method_mismatches
from agents.diversity import DiversityAgent
from agents.diversity import memory_estimate as diversity_memory_estimate
from agents.rarl import RarlAgent, RarlConfig
from agents.rarl import memory_estimate as rarl_memory_estimate

DIVERSITY = "diversity"
RARL = "rarl"
# family -> its methods: the diversity presets, and RARL's one method (RarlConfig.method)
FAMILIES: dict[str, tuple[str, ...]] = {
    DIVERSITY: METHODS,
    RARL: (RarlConfig.method,),
}
ALL_METHODS: tuple[str, ...] = tuple(m for methods in FAMILIES.values() for m in methods)


def family(method: str) -> str:
    """The agent family of ``method`` (``"diversity"`` or ``"rarl"``); ValueError if unknown."""
    for name, methods in FAMILIES.items():
        if method in methods:
            return name
    raise ValueError(f"unknown method {method!r}; valid methods: {', '.join(ALL_METHODS)}")


def config_class(method: str) -> type[DiversityConfig] | type[RarlConfig]:
    """The config dataclass of ``method``'s family: its fields' annotations say what each of
    a run's ``agent.X`` settings holds (smerl_dmc/fields.py)."""
    return RarlConfig if family(method) == RARL else DiversityConfig


def parse_agent_config(method: str, values: Mapping[str, Any]) -> DiversityConfig | RarlConfig:
    """``values`` (an agent section, e.g. a run config's ``agent``) as the config class of
    ``method``'s family, checked (ValueError or TypeError naming the bad field)."""
    return config_class(method).from_dict(values)


def _values(section) -> dict[str, Any]:
    return section.to_dict() if hasattr(section, "to_dict") else dict(section)


def method_mismatches(method: str, values: Mapping[str, Any]) -> list[str]:
    """How an agent section contradicts what defines ``method`` (``agents.config``'s
    ``method_mismatches`` for a diversity method; a RARL section is RarlConfig's to check:
    another family's fields are unknown to it); ValueError for an unknown method."""
    if family(method) == RARL:
        return ([f"agent.method={values['method']!r}"]
                if values.get("method", method) != method else [])
    return diversity_method_mismatches(method, values)


def memory_estimate(run_config, env) -> dict[str, int]:
    """Bytes, by part, the agent of ``run_config`` on ``env`` would allocate (see
    ``agents.diversity.memory_estimate`` and ``agents.rarl.memory_estimate``), computed from the
    shapes without building anything; ValueError or TypeError for a config that cannot be
    built."""
    config = parse_agent_config(run_config["method"], _values(run_config["agent"]))
    if isinstance(config, RarlConfig):
        return rarl_memory_estimate(env.observation_spec(), env.action_spec(), config)
    return diversity_memory_estimate(env.observation_spec(), env.action_spec(), config)


def make_agent(run_config, env, *,
               attach_adversary: Callable[[Any, float], Any] | None = None):
    """The agent of ``run_config`` (its ``method``, ``seed`` and ``agent`` section) on ``env``.

    A RARL agent with its adversary enabled needs the environment's adversary hook: an
    environment without one gets it from ``attach_adversary(env, bound)`` (only the training
    environment should; evaluation environments never have one)."""
    method, seed = run_config["method"], int(run_config["seed"])
    config = parse_agent_config(method, _values(run_config["agent"]))
    if isinstance(config, RarlConfig):
        if (config.adversary_enabled and getattr(env, "adversary", None) is None
                and attach_adversary is not None):
            attach_adversary(env, config.adversary_bound)
        return RarlAgent(env, config, seed=seed)
    return DiversityAgent(env.observation_spec(), env.action_spec(), config, seed=seed)
