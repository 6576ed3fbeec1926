"""agents.Population: members updated as one batch equal standalone DiversityAgents.

Twins: every member has a standalone twin built with the same seed and run through the same
steps (CPU runs are deterministic), so both start from the same parameters, Adam history and
buffer. Given the same minibatch and noise, a member's update must give its twin's losses,
gradients and parameters to float32 tolerance, for every method; and a member's numbers must
not depend on what the other members hold.
"""

import numpy as np
import pytest
import torch
from test_agents_helpers import PointEnv

from agents import STAT_KEYS, DiversityAgent, method_config
from agents.population import Population
from smerl_dmc.loop import EnvironmentLoop
from smerl_dmc.replay import Batch

TOL = dict(rtol=2e-4, atol=2e-6)
K5_METHODS = ("sac_k", "diayn", "sac_diayn", "smerl")


def _agent(method: str, seed: int, steps: int = 450, **overrides) -> DiversityAgent:
    values = dict(hidden_sizes=(32, 32), batch_size=64, max_episode_steps=100,
                  buffer_episodes=20, learning_starts=100, threshold=-250.0)
    cfg = method_config(method, **{**values, **overrides})
    env = PointEnv()
    agent = DiversityAgent(env.observation_spec(), env.action_spec(), cfg, seed=seed)
    if steps:
        EnvironmentLoop(env, agent).run(steps)  # some Adam history first
    return agent


def _twins(methods, steps=450):
    members = [_agent(m, seed=3 + i, steps=steps) for i, m in enumerate(methods)]
    twins = [_agent(m, seed=3 + i, steps=steps) for i, m in enumerate(methods)]
    return members, twins


def _batches(agents, seed=11):
    g = torch.Generator().manual_seed(seed)
    batches = [a.buffer.sample(a.config.batch_size, g) for a in agents]
    noise = [torch.randn((2, a.config.batch_size, a.action_size), generator=g) for a in agents]
    return batches, noise


def _stack(batches, noise):
    return Batch(*(torch.stack(f) for f in zip(*batches, strict=True))), torch.stack(noise)


def _trained(agent):
    return [p for p in agent.nets.parameters() if p.requires_grad]


def test_member_update_equals_standalone_update_for_every_method():
    methods = K5_METHODS
    members, twins = _twins(methods)
    for m, t in zip(members, twins, strict=True):  # same start
        for a, b in zip(m.nets.parameters(), t.nets.parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    # put SMERL's threshold inside the batch: both gate values occur
    batches, noise = _batches(members)
    smerl = methods.index("smerl")
    threshold = float(batches[smerl].episode_return.median())
    members[smerl].threshold = twins[smerl].threshold = threshold
    pop = Population(members)
    batch, noise_stack = _stack(batches, noise)
    stats = pop.sgd_step(batch, noise_stack, torch.ones(len(members)))
    for i, twin in enumerate(twins):
        twin_stats = twin.sgd_step(batches[i], noise[i])
        np.testing.assert_allclose(stats[i].numpy(), twin_stats.numpy(), equal_nan=True, **TOL)
        grads = {n: p.grad[i] for n, p in pop.params.items() if p.requires_grad}
        for (name, p) in twin.nets.named_parameters():
            if p.requires_grad:
                torch.testing.assert_close(grads[name], p.grad, **TOL)
        for a, b in zip(members[i].nets.parameters(), twin.nets.parameters(), strict=True):
            torch.testing.assert_close(a, b, **TOL)  # after Adam and Polyak


def test_population_update_matches_standalone_over_many_steps():
    """Whole update() calls (each member sampling its own minibatch and noise with its own
    generator) over 20 steps: the members track their standalone twins."""
    members, twins = _twins(("smerl", "sac_diayn", "sac_k"))
    pop = Population(members)
    for _ in range(20):
        pop_stats = pop.update()
        for i, twin in enumerate(twins):
            twin_stats = twin.update()
            for key in STAT_KEYS:
                np.testing.assert_allclose(pop_stats[i][key], twin_stats[key], equal_nan=True,
                                           rtol=1e-3, atol=1e-5)
    for m, t in zip(members, twins, strict=True):
        assert m.num_updates == t.num_updates
        for a, b in zip(m.nets.parameters(), t.nets.parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5)


def test_sac_population_equals_standalone_sac():
    members, twins = _twins(("sac", "sac"))
    pop = Population(members)
    batches, noise = _batches(members)
    stats = pop.sgd_step(*_stack(batches, noise), torch.ones(2))
    for i, twin in enumerate(twins):
        np.testing.assert_allclose(stats[i].numpy(), twin.sgd_step(batches[i], noise[i]).numpy(),
                                   equal_nan=True, **TOL)
        for a, b in zip(members[i].nets.parameters(), twin.nets.parameters(), strict=True):
            torch.testing.assert_close(a, b, **TOL)


def test_members_exchange_nothing():
    """Changing one member's minibatch changes no other member's statistics or parameters."""
    results = []
    for poke in (False, True):
        members, _ = _twins(("smerl", "diayn", "sac_k"), steps=300)
        pop = Population(members)
        batches, noise = _batches(members)
        if poke:  # member 0 sees other data and other noise
            b0 = batches[0]
            batches[0] = b0._replace(obs=b0.obs + 1.0, reward=b0.reward * 3.0)
            noise[0] = noise[0] * -2.0
        stats = pop.sgd_step(*_stack(batches, noise), torch.ones(3))
        results.append((stats, [p.detach().clone() for p in members[1].nets.parameters()]
                        + [p.detach().clone() for p in members[2].nets.parameters()]))
    (s0, p0), (s1, p1) = results
    assert not torch.equal(s0[0], s1[0])
    torch.testing.assert_close(s0[1:], s1[1:], rtol=0, atol=0, equal_nan=True)
    for a, b in zip(p0, p1, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_masked_member_is_left_exactly_as_it_was():
    members, _ = _twins(("smerl", "sac_k"), steps=300)
    pop = Population(members)
    before = [p.detach().clone() for p in members[1].nets.parameters()]
    moments = {n: v[1].clone() for n, v in pop._exp_avg.items()}
    pop.sgd_step(*_stack(*_batches(members)), torch.tensor([1.0, 0.0]))
    for a, b in zip(members[1].nets.parameters(), before, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for n, v in pop._exp_avg.items():
        torch.testing.assert_close(v[1], moments[n], rtol=0, atol=0)
    assert pop.adam_steps.tolist()[1] == float(members[1].optimizer.state[
        next(iter(_trained(members[1])))]["step"])


def test_members_start_learning_when_their_own_buffer_is_ready():
    """learning_starts is per member: a member with an empty buffer is not updated, draws no
    minibatch, and its Adam step count stays 0."""
    ready = _agent("smerl", seed=1, steps=300)
    fresh = _agent("smerl", seed=2, steps=0)
    pop = Population([ready, fresh])
    state = fresh._gen.get_state()
    out = pop.update()
    assert out[0] is not None and out[1] is None
    assert torch.equal(fresh._gen.get_state(), state)
    assert pop.adam_steps.tolist() == [float(ready.num_updates), 0.0]
    assert fresh.num_updates == 0


def test_sync_members_gives_a_standalone_training_state():
    """After population updates, a member's state_dict() loaded into a fresh standalone agent
    continues exactly as the member does in the population."""
    members, _ = _twins(("smerl", "sac_diayn"), steps=300)
    pop = Population(members)
    for _ in range(5):
        pop.update()
    pop.sync_members()
    standalone = _agent("sac_diayn", seed=4, steps=0)
    standalone.load_state_dict(members[1].state_dict())
    for _ in range(5):
        a = pop.update()[1]
        b = standalone.update()
        for key in STAT_KEYS:
            np.testing.assert_allclose(a[key], b[key], equal_nan=True, rtol=1e-3, atol=1e-5)
    # and a population rebuilt from saved members picks up their Adam state
    pop.sync_members()
    copies = [_agent(m, seed=3 + i, steps=0) for i, m in enumerate(("smerl", "sac_diayn"))]
    for c, m in zip(copies, members, strict=True):
        c.load_state_dict(m.state_dict())
    again = Population(copies)
    torch.testing.assert_close(again.adam_steps, pop.adam_steps, rtol=0, atol=0)
    for n in pop._exp_avg:
        torch.testing.assert_close(again._exp_avg[n], pop._exp_avg[n], rtol=0, atol=0)


def test_batched_actions_equal_each_members_own():
    members, twins = _twins(("smerl", "diayn"), steps=150)
    pop = Population(members)
    env = PointEnv()
    ts = env.reset()
    for m, t in zip(members, twins, strict=True):
        m.observe_first(ts)
        t.observe_first(ts)
    actions = pop.select_actions([ts.observation, ts.observation])
    for a, twin in zip(actions, twins, strict=True):
        np.testing.assert_allclose(a, twin.select_action(ts.observation), rtol=1e-5, atol=1e-6)


def test_incompatible_members_are_refused():
    with pytest.raises(ValueError, match="num_latents"):
        Population([_agent("sac", 0, steps=0), _agent("smerl", 1, steps=0)])
    with pytest.raises(ValueError, match="batch_size"):
        Population([_agent("smerl", 0, steps=0), _agent("smerl", 1, steps=0, batch_size=32)])
    with pytest.raises(ValueError, match="twice"):
        a = _agent("smerl", 0, steps=0)
        Population([a, a])


def test_a_members_checkpoint_holds_its_own_numbers_only(tmp_path):
    """Members' parameters are views of the stacked tensors; their saved policy is the size of
    a standalone agent's (torch.save would write the whole stack of a view)."""
    import os

    from smerl_dmc import checkpoint

    members, twins = _twins(("smerl", "sac_k", "diayn", "sac_diayn"), steps=0)
    Population(members)
    checkpoint.save(tmp_path / "member.pt", members[1].policy_state_dict())
    checkpoint.save(tmp_path / "twin.pt", twins[1].policy_state_dict())
    member, twin = (os.path.getsize(tmp_path / n) for n in ("member.pt", "twin.pt"))
    assert abs(member - twin) < 0.02 * twin, (member, twin)
    state = checkpoint.load(tmp_path / "member.pt")
    for k, v in state["policy"].items():
        torch.testing.assert_close(v, twins[1].policy_net.state_dict()[k], rtol=0, atol=0)
