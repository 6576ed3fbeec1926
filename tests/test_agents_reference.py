"""The fast update (agents.DiversityAgent.sgd_step) against a plain reference implementation.

The reference below writes the same SMERL update the obvious way: two separate nn.Sequential
critics (and two target copies), torch.distributions for the Gaussian, a separate plain Adam
(no fused/foreach kernels) per network, one backward per loss. Given the same parameters,
minibatch and reparameterisation noise, both must give the same losses, the same gradients and
the same parameters after the step, to float32 tolerance, for every method.
"""

import copy
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from test_agents_helpers import PointEnv

from agents import STAT_KEYS, DiversityAgent, method_config
from smerl_dmc.loop import EnvironmentLoop

TOL = dict(rtol=2e-4, atol=2e-6)


class ReferenceSMERL:
    """The update of docs/agents.md, written plainly (copies the agent's current state)."""

    def __init__(self, agent: DiversityAgent):
        cfg = agent.config
        self.cfg = cfg
        self.k = cfg.num_latents
        self.d = agent._policy_dim
        self.threshold = agent.threshold
        self.target_entropy = -float(agent.action_size)
        self.policy = copy.deepcopy(agent.policy_net.net)  # nn.Sequential -> [mean, log_std]
        self.log_std_range = (cfg.log_std_min, cfg.log_std_max)
        self.q = [agent.critic.member(i) for i in range(2)]
        self.q_target = [agent.target_critic.member(i) for i in range(2)]
        self.disc = copy.deepcopy(agent.discriminator.net)
        self.log_temperature = agent.log_temperature.detach().clone().requires_grad_(True)
        # plain Adam per network, carrying over the agent's moments and step counts
        self.opts = {
            "policy": torch.optim.Adam(self.policy.parameters(), lr=cfg.learning_rate,
                                       foreach=False),
            "q0": torch.optim.Adam(self.q[0].parameters(), lr=cfg.learning_rate, foreach=False),
            "q1": torch.optim.Adam(self.q[1].parameters(), lr=cfg.learning_rate, foreach=False),
            "disc": torch.optim.Adam(self.disc.parameters(), lr=cfg.learning_rate,
                                     foreach=False),
            "temp": torch.optim.Adam([self.log_temperature], lr=cfg.learning_rate,
                                     foreach=False),
        }
        self._copy_adam_state(agent)

    def _copy_adam_state(self, agent):
        fast = agent.optimizer
        pairs = list(zip(agent.policy_net.net.parameters(), self.policy.parameters(),
                         strict=True))
        for i in range(2):  # ensemble [E, in, out] -> member weight [out, in]
            for j, p in enumerate(self.q[i].parameters()):
                src = (agent.critic.weights if j % 2 == 0 else agent.critic.biases)[j // 2]
                pairs.append((src, p, i, j % 2 == 0))
        pairs += list(zip(agent.discriminator.net.parameters(), self.disc.parameters(),
                          strict=True))
        pairs.append((agent.log_temperature, self.log_temperature))
        opt_of = {}
        for opt in self.opts.values():
            for p in opt.param_groups[0]["params"]:
                opt_of[p] = opt
        for pair in pairs:
            src, dst = pair[0], pair[1]
            st = fast.state.get(src)
            if not st:
                continue

            def view(t, pair=pair):
                if len(pair) == 2:
                    return t.clone()
                _, _, member, is_weight = pair
                t = t[member]
                return t.T.clone() if is_weight else t[0].clone()

            opt_of[dst].state[dst] = {"step": st["step"].clone(),
                                      "exp_avg": view(st["exp_avg"]),
                                      "exp_avg_sq": view(st["exp_avg_sq"])}

    def _pi(self, x, noise):
        out = self.policy(x)
        mean, log_std = out[:, :out.shape[1] // 2], out[:, out.shape[1] // 2:]
        log_std = log_std.clamp(*self.log_std_range)
        normal = torch.distributions.Normal(mean, log_std.exp())
        u = mean + log_std.exp() * noise
        a = torch.tanh(u)
        log_prob = normal.log_prob(u).sum(-1) - torch.log(1 - a.square()).sum(-1)
        return a, log_prob

    def step(self, batch, noise):
        cfg, d = self.cfg, self.d
        onehot = F.one_hot(batch.latent, self.k).float()
        s = torch.cat([batch.obs[:, :d], onehot], 1)
        s2 = torch.cat([batch.next_obs[:, :d], onehot], 1)
        temp = self.log_temperature.exp().item()

        reward = cfg.task_weight * batch.reward
        if cfg.alpha > 0 and self.k > 1:
            with torch.no_grad():
                log_q = torch.log_softmax(self.disc(batch.next_obs), 1)
                log_q = log_q[torch.arange(len(reward)), batch.latent]
                bonus = cfg.alpha * (log_q - math.log(1.0 / self.k))
            if self.threshold is not None:
                open_ = (batch.episode_return >= self.threshold) & batch.episode_complete
                bonus = torch.where(open_, bonus, torch.zeros_like(bonus))
            reward = reward + bonus

        losses = {}
        if self.k > 1:
            losses["disc"] = F.cross_entropy(self.disc(batch.obs), batch.latent)

        with torch.no_grad():
            a2, logp2 = self._pi(s2, noise[1])
            x2 = torch.cat([s2, a2], 1)
            q2 = torch.minimum(self.q_target[0](x2), self.q_target[1](x2)).squeeze(1)
            y = reward + cfg.gamma * batch.discount * (q2 - temp * logp2)
        x = torch.cat([s, batch.action], 1)
        losses["q0"] = F.mse_loss(self.q[0](x).squeeze(1), y)
        losses["q1"] = F.mse_loss(self.q[1](x).squeeze(1), y)

        a, logp = self._pi(s, noise[0])
        frozen = [copy.deepcopy(q).requires_grad_(False) for q in self.q]
        xa = torch.cat([s, a], 1)
        q_pi = torch.minimum(frozen[0](xa), frozen[1](xa)).squeeze(1)
        losses["policy"] = (temp * logp - q_pi).mean()
        losses["temp"] = (-self.log_temperature * (logp.detach() + self.target_entropy)).mean()

        grads = {}
        for name, loss in losses.items():
            opt = self.opts[name]
            opt.zero_grad()
            loss.backward()
            grads[name] = [p.grad.clone() for p in opt.param_groups[0]["params"]]
        for name in losses:
            self.opts[name].step()
        with torch.no_grad():
            for q, qt in zip(self.q, self.q_target, strict=True):
                for p, pt in zip(q.parameters(), qt.parameters(), strict=True):
                    pt.mul_(1 - cfg.tau).add_(cfg.tau * p)
        return {k: v.item() for k, v in losses.items()}, grads


def _ensemble_member_params(ens, i):
    out = []
    for w, b in zip(ens.weights, ens.biases, strict=True):
        out += [w[i].T, b[i, 0]]
    return out


def _ensemble_member_grads(ens, i):
    out = []
    for w, b in zip(ens.weights, ens.biases, strict=True):
        out += [w.grad[i].T, b.grad[i, 0]]
    return out


@pytest.mark.parametrize("method", ["smerl", "sac", "sac_k", "diayn", "sac_diayn"])
def test_fast_update_matches_plain_reference(method):
    env = PointEnv()
    cfg = method_config(method, hidden_sizes=(32, 32), batch_size=64, max_episode_steps=100,
                        buffer_episodes=20, learning_starts=100, threshold=-250.0)
    agent = DiversityAgent(env.observation_spec(), env.action_spec(), cfg, seed=3)
    EnvironmentLoop(env, agent).run(450)  # some Adam history first
    g = torch.Generator().manual_seed(11)
    batch = agent.buffer.sample(cfg.batch_size, g)
    if method == "smerl":  # put the threshold inside the batch: both gate values occur
        agent.threshold = float(batch.episode_return.median())
        opened = (batch.episode_return >= agent.threshold).float().mean()
        assert 0.2 < opened < 0.8
    ref = ReferenceSMERL(agent)
    noise = torch.randn((2, cfg.batch_size, 2), generator=g)
    stats = dict(zip(STAT_KEYS, agent.sgd_step(batch, noise).tolist(), strict=True))
    ref_losses, ref_grads = ref.step(batch, noise)

    # losses (the fast critic loss is the sum of the two members' MSEs)
    np.testing.assert_allclose(stats["critic_loss"], ref_losses["q0"] + ref_losses["q1"],
                               rtol=2e-5)
    np.testing.assert_allclose(stats["actor_loss"], ref_losses["policy"], rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(stats["temperature_loss"], ref_losses["temp"], rtol=2e-5,
                               atol=1e-7)
    if agent.num_latents > 1:
        np.testing.assert_allclose(stats["discriminator_loss"], ref_losses["disc"], rtol=2e-5)
    else:
        assert math.isnan(stats["discriminator_loss"])

    # gradients
    def close(fast, slow):
        for f, s in zip(fast, slow, strict=True):
            torch.testing.assert_close(f, s, **TOL)

    close([p.grad for p in agent.policy_net.net.parameters()], ref_grads["policy"])
    for i in range(2):
        close(_ensemble_member_grads(agent.critic, i), ref_grads[f"q{i}"])
    close([agent.log_temperature.grad], ref_grads["temp"])
    if agent.num_latents > 1:
        close([p.grad for p in agent.discriminator.net.parameters()], ref_grads["disc"])
    else:
        assert all(p.grad is None for p in agent.discriminator.parameters())

    # parameters after the Adam step and the Polyak update
    close(list(agent.policy_net.net.parameters()), list(ref.policy.parameters()))
    for i in range(2):
        close(_ensemble_member_params(agent.critic, i), list(ref.q[i].parameters()))
        close(_ensemble_member_params(agent.target_critic, i),
              list(ref.q_target[i].parameters()))
    close(list(agent.discriminator.net.parameters()), list(ref.disc.parameters()))
    close([agent.log_temperature], [ref.log_temperature])
