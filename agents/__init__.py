"""The agent family: latent-conditioned SAC serving SAC, SAC-K, DIAYN, SAC+DIAYN and SMERL.

A method is a configuration of the one agent class (see agents/config.py and docs/agents.md)::

    config = agents.method_config("smerl", r_sac=-7.0, **agents.PAPER_NAV2D)
    agent = agents.DiversityAgent(env.observation_spec(), env.action_spec(), config, seed=0)

RARL (agents/rarl.py, docs/rarl.md) is its own agent: a TRPO protagonist and a TRPO adversary
that pushes the robot through the environment's adversary hook::

    env = tasks.load("walker_velocity", seed=0, adversary=6.0)
    agent = agents.RarlAgent(env, agents.rarl_config("walker_velocity"), seed=0)
"""

from agents.config import METHODS, PAPER_NAV2D, DiversityConfig, method_config
from agents.diversity import STAT_KEYS, DiversityAgent, LatentPolicy
from agents.rarl import RarlAgent, RarlConfig, rarl_config

__all__ = ["METHODS", "PAPER_NAV2D", "STAT_KEYS", "DiversityAgent", "DiversityConfig",
           "LatentPolicy", "RarlAgent", "RarlConfig", "method_config", "rarl_config"]
