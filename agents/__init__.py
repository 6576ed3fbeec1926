"""The agent family: latent-conditioned SAC serving SAC, SAC-K, DIAYN, SAC+DIAYN and SMERL.

A method is a configuration of the one agent class (see agents/config.py and docs/agents.md)::

    config = agents.method_config("smerl", r_sac=-7.0, **agents.PAPER_NAV2D)
    agent = agents.DiversityAgent(env.observation_spec(), env.action_spec(), config, seed=0)
"""

from agents.config import METHODS, PAPER_NAV2D, DiversityConfig, method_config
from agents.diversity import STAT_KEYS, DiversityAgent, LatentPolicy

__all__ = ["METHODS", "PAPER_NAV2D", "STAT_KEYS", "DiversityAgent", "DiversityConfig",
           "LatentPolicy", "method_config"]
