"""DOMiNO (agents/domino.py): successor-feature diversity and its Lagrangian reward mixing, a
Diversity and a Constraint of the one DiversityAgent, alone and in a population."""

import math

import numpy as np
import pytest
import torch
from test_agents_helpers import PointEnv

import agents
from agents import DiversityAgent, domino, method_config
from agents.population import Population, compatibility_key
from smerl_dmc.loop import EnvironmentLoop
from smerl_dmc.replay import Batch

BASE = dict(hidden_sizes=(32, 32), batch_size=64, max_episode_steps=100, buffer_episodes=20,
            learning_starts=100, eps_fraction=0.05, r_sac=-10.0)


def _agent(method="domino", seed=0, steps=0, **overrides):
    env = PointEnv()
    agent = DiversityAgent(env.observation_spec(), env.action_spec(),
                           method_config(method, **{**BASE, **overrides}), seed=seed)
    if steps:
        EnvironmentLoop(env, agent).run(steps)
    return agent


def test_successor_features_are_each_latents_average_features_and_push_from_the_nearest():
    sf = domino.SuccessorFeatureDiversity(rate=0.5)
    state = sf.init_state(3, 2)
    coef = sf.coefficients(state, torch.device("cpu"))
    assert not coef["sf_gap"].any() and not coef["sf_center"].any()  # nothing seen yet

    class Terms:
        disc_cols = None

    def episode(state, latent, points):
        coef = sf.coefficients(state, torch.device("cpu"))
        next_obs = torch.tensor(points, dtype=torch.float32)
        return sf.end_episode(None, next_obs, latent, {**coef, "alpha": 1.0}, Terms, state)

    state, fields = episode(state, 0, [[0.0, 0.0], [2.0, 0.0]])  # a first episode sets ψ
    assert state["psi"][0] == [1.0, 0.0] and state["seen"] == [True, False, False]
    assert fields["intrinsic_return"] == 0.0                        # no other latent yet
    state, _ = episode(state, 1, [[0.0, 4.0]])
    state, _ = episode(state, 2, [[3.0, 0.0]])
    state, _ = episode(state, 0, [[3.0, 0.0]])                   # ψ_0 <- ψ_0 + 0.5 (3 - ψ_0)
    assert state["psi"] == [[2.0, 0.0], [0.0, 4.0], [3.0, 0.0]]
    coef = sf.coefficients(state, torch.device("cpu"))
    # nearest: 0 <-> 2 (distance 1), 1's nearest is 0 (sqrt 20 < 5)
    np.testing.assert_allclose(coef["sf_gap"].numpy(), [[-1.0, 0.0], [-2.0, 4.0], [1.0, 0.0]])
    np.testing.assert_allclose(coef["sf_center"].numpy(), [5 / 3, 4 / 3], rtol=1e-6)
    # the reward of a transition of z: alpha (φ(s') - ψ̄) · (ψ_z - ψ_j*)
    batch = Batch(obs=torch.zeros(3, 2), action=torch.zeros(3, 1), reward=torch.zeros(3),
                  next_obs=torch.tensor([[1.0, 1.0], [0.0, 5.0], [4.0, 0.0]]),
                  discount=torch.ones(3), latent=torch.tensor([0, 1, 2]),
                  episode=torch.zeros(3, dtype=torch.int64),
                  episode_return=torch.zeros(3, dtype=torch.float64),
                  episode_complete=torch.ones(3, dtype=torch.bool))
    got = sf.intrinsic(None, batch, {**coef, "alpha": 2.0}, Terms)
    center = np.array([5 / 3, 4 / 3])
    want = [2.0 * np.dot(np.array(p) - center, g) for p, g in
            zip([[1, 1], [0, 5], [4, 0]], [[-1, 0], [-2, 4], [1, 0]], strict=True)]
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-6)


def test_the_multiplier_mixes_task_and_diversity_and_rises_below_the_threshold():
    agent = _agent(dual_lr=0.5, dual_window=1)
    thr, eps = agent.threshold, 0.05 * 10.0
    assert thr == pytest.approx(-10.5) and agent.multipliers == [0.0] * 5
    coef = agent.coefficients
    assert coef["latent_task_weight"].tolist() == [0.5] * 5   # σ(0): equal weights
    assert coef["latent_weight"].tolist() == [0.5] * 5
    for _ in range(3):                                       # far below: +0.5 each (clipped)
        agent.constraint_state, fields = agent.constraint.end_episode(
            agent.constraint_state, 1, thr - 10 * eps)
    assert agent.multipliers[1] == pytest.approx(1.5) and fields["multiplier"] == 1.5
    for _ in range(20):                                      # bounded
        agent.constraint_state, _ = agent.constraint.end_episode(
            agent.constraint_state, 1, thr - 10 * eps)
    assert agent.multipliers[1] == domino.MU_MAX
    agent.constraint_state, _ = agent.constraint.end_episode(agent.constraint_state, 3,
                                                              thr + 0.5 * eps)  # above: falls
    assert agent.multipliers[3] == pytest.approx(-0.25)
    agent.refresh_coefficients()
    sigma = 1 / (1 + math.exp(-domino.MU_MAX))
    assert float(agent.coefficients["latent_task_weight"][1]) == pytest.approx(sigma)
    assert float(agent.coefficients["latent_weight"][1]) == pytest.approx(1 - sigma)


def test_a_domino_agent_learns_with_its_reward_mixed_per_latent():
    agent = _agent(steps=600)
    assert sum(agent.diversity_state["seen"]) >= 2           # latents with features
    assert agent.coefficients["sf_gap"].abs().sum() > 0
    batch = agent.buffer.sample(64, torch.Generator().manual_seed(0))
    reward, intrinsic, gate = agent.training_reward(batch)
    assert torch.all(gate == 1.0)                             # mixing, not a gate
    task = agent.coefficients["latent_task_weight"][batch.latent]
    weight = agent.coefficients["latent_weight"][batch.latent]
    torch.testing.assert_close(reward, task * batch.reward + intrinsic)
    torch.testing.assert_close(intrinsic, weight * agent.diversity.intrinsic(
        agent.nets, batch, agent.coefficients, agent.terms))
    stats = agent.update()
    assert stats is not None and math.isnan(stats["discriminator_loss"])  # nothing to train
    assert all(math.isfinite(stats[k]) for k in agent.finite_stat_keys)
    summary = agent.last_episode
    assert math.isfinite(summary["intrinsic_return"]) and "multiplier" in summary


def test_domino_state_survives_a_checkpoint():
    agent = _agent(steps=400)
    copy = _agent()
    copy.load_state_dict(agent.state_dict())
    assert copy.diversity_state == agent.diversity_state
    assert copy.constraint_state == agent.constraint_state
    for key, value in agent.coefficients.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(copy.coefficients[key], value), key


def test_domino_members_form_their_own_population_and_equal_their_twins():
    assert compatibility_key(method_config("domino", **BASE)) != compatibility_key(
        method_config("smerl", **BASE))
    with pytest.raises(ValueError, match="differ in diversity"):
        Population([_agent(), _agent("smerl", seed=1)])
    members = [_agent(seed=s, steps=400) for s in (0, 1)]
    twins = [_agent(seed=s, steps=400) for s in (0, 1)]
    pop = Population(members)
    g = torch.Generator().manual_seed(5)
    batches = [a.buffer.sample(64, g) for a in members]
    noise = [torch.randn((2, 64, 2), generator=g) for _ in members]
    stacked = Batch(*(torch.stack(f) for f in zip(*batches, strict=True)))
    stats = pop.sgd_step(stacked, torch.stack(noise), torch.ones(2))
    for i, twin in enumerate(twins):
        np.testing.assert_allclose(stats[i].numpy(), twin.sgd_step(batches[i], noise[i]).numpy(),
                                   equal_nan=True, rtol=2e-4, atol=2e-6)
        for a, b in zip(members[i].nets.parameters(), twin.nets.parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=2e-4, atol=2e-6)


def test_the_parts_are_checked_by_name_and_belong_to_their_method():
    with pytest.raises(ValueError, match="constraint has its own"):
        method_config("domino", lagrange=True)
    with pytest.raises(ValueError, match="num_latents >= 2"):
        method_config("domino", num_latents=1)
    with pytest.raises(ValueError, match="unknown constraint 'lagrangian'; valid: gate, mixing"):
        method_config("smerl", constraint="lagrangian")
    # a run of one method that names another's parts is not that method
    assert agents.config.method_mismatches("smerl", {"intrinsic": "successor_features"}) == [
        "agent.intrinsic='successor_features' (the preset's 'discriminator')"]


def test_a_domino_run_below_the_threshold_is_not_marked_as_trained_without_diversity():
    from smerl_dmc import report

    health = {"episodes": 10, "opened": 0, "over_last": 0.0, "over_all": 0.0}
    smerl = {"config": {"agent": {"gate": True}}, "training": {"gate": health}}
    mixing = {"config": {"agent": {"gate": True, "constraint": "mixing"}},
              "training": {"gate": health}}
    assert report.gate_never_opened(smerl)       # SMERL's hard gate: it trained as SAC-K
    assert not report.gate_never_opened(mixing)  # DOMiNO's mixing still paid its diversity
    assert report.gate_health(mixing) == health  # its share of near-optimal episodes
