"""The agent family: the one latent-conditioned SAC learner serving SAC, SAC-K, DIAYN,
SAC+DIAYN, SMERL and the methods beyond them, each a Diversity and a Constraint passed in.

A method is a configuration of the one agent class naming its two parts (agents/config.py,
agents/parts.py, docs/agents.md)::

    config = agents.method_config("smerl", r_sac=-7.0, **agents.PAPER_NAV2D)
    agent = agents.DiversityAgent(env.observation_spec(), env.action_spec(), config, seed=0)

RARL (agents/rarl.py, docs/rarl.md) is its own agent: a TRPO protagonist and a TRPO adversary
that pushes the robot through the environment's adversary hook::

    env = tasks.load("walker_velocity", seed=0, adversary=6.0)
    config = agents.rarl_config("walker_velocity", adversary_bound=6.0, max_episode_steps=200)
    agent = agents.RarlAgent(env, config, seed=0)

Either agent is built from a run config by the one factory, ``agents.make_agent(config, env)``
(agents/factory.py), which asks the method's family (``agents.family``), never its name.
"""

from agents import domino, parts  # noqa: F401 (domino registers its parts in parts' tables)
from agents.config import METHODS, PAPER_NAV2D, DiversityConfig, method_config
from agents.diversity import STAT_KEYS, DiversityAgent, LatentPolicy
from agents.factory import (
    ALL_METHODS,
    DIVERSITY,
    FAMILIES,
    RARL,
    config_class,
    family,
    make_agent,
    memory_estimate,
    method_mismatches,
    parse_agent_config,
)
from agents.rarl import RarlAgent, RarlConfig, rarl_config

__all__ = ["ALL_METHODS", "DIVERSITY", "FAMILIES", "METHODS", "PAPER_NAV2D", "RARL", "STAT_KEYS",
           "DiversityAgent", "DiversityConfig", "LatentPolicy", "RarlAgent", "RarlConfig",
           "config_class", "family", "make_agent", "memory_estimate", "method_config",
           "method_mismatches", "parse_agent_config", "rarl_config"]
