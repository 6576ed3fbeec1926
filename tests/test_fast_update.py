"""The opt-in bf16 path against the plain fp32 reference update, and the device choice.

bf16 autocast changes the rounding of the forward passes' GEMMs (8-bit mantissa), so the bf16
update cannot equal the fp32 reference to float32 tolerance; it must compute the same losses to
bf16 accuracy and gradients pointing the same way (cosine similarity), for every method.
"""

import numpy as np
import pytest
import torch
from test_agents_helpers import PointEnv
from test_agents_reference import ReferenceSMERL, _ensemble_member_grads

from agents import STAT_KEYS, DiversityAgent, DiversityConfig, method_config
from smerl_dmc.loop import EnvironmentLoop


def _cosine(fast, slow):
    f = torch.cat([t.reshape(-1) for t in fast]).double()
    s = torch.cat([t.reshape(-1) for t in slow]).double()
    return float(f @ s / (f.norm() * s.norm()))


@pytest.mark.parametrize("method", ["smerl", "sac", "diayn"])
def test_bf16_update_matches_fp32_reference(method):
    env = PointEnv()
    cfg = method_config(method, hidden_sizes=(64, 64), batch_size=128, max_episode_steps=100,
                        buffer_episodes=20, learning_starts=100, threshold=-250.0, bf16=True)
    agent = DiversityAgent(env.observation_spec(), env.action_spec(), cfg, seed=3)
    EnvironmentLoop(env, agent).run(450)
    g = torch.Generator().manual_seed(11)
    batch = agent.buffer.sample(cfg.batch_size, g)
    ref = ReferenceSMERL(agent)  # plain fp32 update from the same state
    noise = torch.randn((2, cfg.batch_size, 2), generator=g)
    stats = dict(zip(STAT_KEYS, agent.sgd_step(batch, noise).tolist(), strict=True))
    ref_losses, ref_grads = ref.step(batch, noise)
    np.testing.assert_allclose(stats["critic_loss"], ref_losses["q0"] + ref_losses["q1"],
                               rtol=5e-2)
    np.testing.assert_allclose(stats["actor_loss"], ref_losses["policy"], rtol=5e-2, atol=1e-2)
    if agent.num_latents > 1:
        np.testing.assert_allclose(stats["discriminator_loss"], ref_losses["disc"], rtol=2e-2)
        assert _cosine([p.grad for p in agent.discriminator.net.parameters()],
                       ref_grads["disc"]) > 0.99
    assert _cosine([p.grad for p in agent.policy_net.net.parameters()],
                   ref_grads["policy"]) > 0.98
    for i in range(2):
        assert _cosine(_ensemble_member_grads(agent.critic, i), ref_grads[f"q{i}"]) > 0.99
    for value in stats.values():
        assert np.isnan(value) or np.isfinite(value)


def test_device_auto_picks_cuda_when_present(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert DiversityConfig(device="auto").resolved_device() == torch.device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert DiversityConfig(device="auto").resolved_device() == torch.device("cpu")
    assert DiversityConfig(device="cpu").resolved_device() == torch.device("cpu")
