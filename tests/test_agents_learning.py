"""Learning checks on nav2d (tasks.load("nav2d"); the PointEnv stand-in if the suite is absent).

Budgets were chosen from learning curves over several seeds (docs/agents.md, "Measured").
"""

import numpy as np
import pytest
from test_agents_helpers import make_nav2d

from agents import PAPER_NAV2D, DiversityAgent, method_config
from smerl_dmc.loop import EnvironmentLoop

GOAL = np.array([3.5, 3.5])


def rollout(actor, env):
    """One deterministic episode: (return, length, terminated, positions)."""
    ts = env.reset()
    total, positions = 0.0, []
    while not ts.last():
        ts = env.step(actor.select_action(ts.observation))
        total += ts.reward
        positions.append(np.array(ts.observation["point/position"]))
    return total, len(positions), ts.discount == 0.0, np.array(positions)


def train(method, steps, seed, **overrides):
    env = make_nav2d(seed)
    config = method_config(method, **{**PAPER_NAV2D, **overrides})
    agent = DiversityAgent(env.observation_spec(), env.action_spec(), config, seed=seed)
    episodes = EnvironmentLoop(env, agent).run(steps)
    return agent, episodes


@pytest.mark.parametrize("seed", [0, 1])
def test_sac_reaches_the_goal_region(seed):
    agent, episodes = train("sac", 3000, seed)
    ret, length, terminated, positions = rollout(agent.policy(0), make_nav2d(seed + 100))
    assert terminated and np.linalg.norm(positions[-1] - GOAL) <= 0.5
    assert length <= 8 and ret > -12.0, (ret, length)
    assert np.mean([e["task_return"] for e in episodes[-10:]]) > -20.0


# R_SAC for nav2d: the return of SAC's training episodes at the end of a 10k-step SAC run
# (seed 0, same hyper-parameters): -7.5. It is the same kind of return the gate tests (stochastic
# training episodes); SAC's deterministic return is about -6.9. epsilon = 0.05 |R_SAC| (Table 2).
R_SAC = -7.5
EPS = 0.05 * abs(R_SAC)


@pytest.mark.slow
def test_smerl_latents_are_distinct_and_near_optimal():
    """SMERL on nav2d, 20k steps: the discriminator tells the latents apart well above chance
    (1/5) and every latent still solves the task near-optimally.

    SMERL's gate is a soft constraint on the *stochastic* training episodes: latents whose
    diversity bonus outweighs the task settle where only part of their episodes clear
    R_SAC - epsilon, so a deterministic return can sit slightly below it (by < 0.1 in 2 of 5
    seeds at this budget, docs/agents.md). Hence: most latents within epsilon, all within 2 eps.
    """
    agent, episodes = train("smerl", 20_000, seed=0, r_sac=R_SAC)
    check_smerl_learned(agent, episodes)


@pytest.mark.slow
def test_smerl_in_a_population_learns_as_standalone():
    """The same check on SMERL seed 0 trained as a member of an agents.Population (beside a
    SMERL seed 1 and a SAC+DIAYN member): the population is an execution strategy, so the
    member learns as a standalone run does."""
    from agents.population import Population

    config = {**PAPER_NAV2D}
    members, loops, rows = [], [], []
    for method, seed in (("smerl", 0), ("smerl", 1), ("sac_diayn", 2)):
        env = make_nav2d(seed)
        cfg = method_config(method, **config, **({"r_sac": R_SAC} if method == "smerl" else {}))
        members.append(DiversityAgent(env.observation_spec(), env.action_spec(), cfg,
                                      seed=seed))
        loops.append(EnvironmentLoop(env, members[-1]))
    population = Population(members)
    for _ in range(20_000):
        out = population.step(loops)
        if out[0] is not None:
            rows.append(out[0])
    check_smerl_learned(members[0], rows)


def check_smerl_learned(agent, episodes):
    assert agent.threshold == pytest.approx(R_SAC - EPS)
    recent = episodes[-100:]
    accuracy = np.mean([e["discriminator_accuracy"] for e in recent])
    assert accuracy >= 0.4, accuracy
    assert np.mean([e["gate_open"] for e in recent]) >= 0.3  # the bonus is really in play

    env = make_nav2d(100)
    returns, correct = [], []
    for z in range(agent.num_latents):
        ret, length, terminated, positions = rollout(agent.policy(z), env)
        assert terminated and length <= 6, (z, ret, length)
        returns.append(ret)
        # classify the states of latent z's deterministic path by argmax_k q(k|s)
        log_q = np.stack([agent.discriminator_log_prob(positions, np.full(len(positions), k))
                          for k in range(agent.num_latents)], axis=1)
        correct.extend(log_q.argmax(1) == z)
    returns = np.array(returns)
    assert (returns >= R_SAC - 2 * EPS).all(), returns
    assert (returns >= R_SAC - EPS).sum() >= 3, returns
    assert np.mean(correct) >= 0.4, np.mean(correct)  # deterministic paths are distinguishable
