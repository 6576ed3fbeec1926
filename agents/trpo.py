"""TRPO: trust-region policy optimisation (Schulman et al. 2015) with GAE (Schulman et al. 2016).

One ``TrpoLearner`` owns a Gaussian policy, a value function and the value function's optimiser;
``update(rollout)`` is one TRPO iteration on an on-policy batch (read it top to bottom):

1. advantages: GAE(λ) with the current value function, ``δ_t = r_t + γ d_t V(s'_t) − V(s_t)``,
   ``A_t = δ_t + γ λ d_t (1 − end_t) A_{t+1}`` (``d_t`` = 0 on a true termination, 1 otherwise;
   ``end_t`` = the episode ended at t or the batch cut it there, bootstrapping from ``V(s'_t)``);
   then normalised to mean 0, std 1. Value targets: the λ-returns ``A_t + V(s_t)``.
2. surrogate ``L(θ) = mean_t[π_θ(a_t|s_t) / π_old(a_t|s_t) · A_t]`` and its gradient g;
3. natural gradient: conjugate gradient solves ``(F + damping I) x = g`` using Fisher-vector
   products ``F v = ∇_θ((∇_θ KL̄(π_old ‖ π_θ)) · v)`` (double back-propagation, never forming F);
4. the largest step along x within the trust region: ``β = sqrt(2 δ / xᵀ(F + damping I)x)``;
5. backtracking line search on ``θ_old + ratio^k β x`` (k = 0, 1, ...): the first step whose
   **measured** mean KL(π_old ‖ π_θ) over the batch is ``<= max_kl`` and whose surrogate improves
   on ``L(θ_old)`` is accepted; if none is, the policy is left unchanged;
6. value function: regression on the λ-returns (Adam, a few epochs of shuffled minibatches), in
   normalised units: the network predicts ``(V − μ) / σ``, and (μ, σ) are set to each batch's
   return statistics while the output layer is rescaled so predictions are unchanged (PopArt's
   "preserving outputs" step), so returns of any scale are fitted at the same speed.

The policy is a diagonal Gaussian: mean = tanh MLP of the observation, log-std = a
state-independent parameter (rllab's GaussianMLPPolicy, the authors' policy). Actions are
sampled unbounded; the caller clips them to the action bounds when acting (the likelihoods use
the unclipped samples).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import nn

LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)

#: keys of the statistics ``TrpoLearner.update`` returns
TRPO_STAT_KEYS = ("kl", "accepted", "backtracks", "step_fraction", "surrogate_gain",
                  "expected_gain", "value_loss", "explained_variance", "entropy", "std",
                  "return_mean")


def tanh_mlp(in_dim: int, hidden_sizes: Sequence[int], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    dim = in_dim
    for width in hidden_sizes:
        layers += [nn.Linear(dim, int(width)), nn.Tanh()]
        dim = int(width)
    layers.append(nn.Linear(dim, out_dim))
    return nn.Sequential(*layers)


class GaussianPolicy(nn.Module):
    """π(a|s) = N(μ(s), diag(σ²)), μ a tanh MLP, log σ a free parameter vector."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int],
                 init_log_std: float = 0.0):
        super().__init__()
        self.mean_net = tanh_mlp(obs_dim, hidden_sizes, act_dim)
        with torch.no_grad():  # start near mean 0, so the first actions are the noise's
            self.mean_net[-1].weight.mul_(0.01)
            self.mean_net[-1].bias.zero_()
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.mean_net(obs)
        return mean, self.log_std.expand_as(mean)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        mean, log_std = self(obs)
        z = (actions - mean) * torch.exp(-log_std)
        return (-0.5 * z.square() - log_std - LOG_SQRT_2PI).sum(-1)

    def entropy(self) -> torch.Tensor:
        return (self.log_std + 0.5 + LOG_SQRT_2PI).sum()


def gaussian_kl(mean0, log_std0, mean1, log_std1) -> torch.Tensor:
    """KL(N0 ‖ N1) of diagonal Gaussians, summed over the last dimension."""
    var0, var1 = torch.exp(2 * log_std0), torch.exp(2 * log_std1)
    return (log_std1 - log_std0 + (var0 + (mean0 - mean1).square()) / (2 * var1) - 0.5).sum(-1)


class ValueFunction(nn.Module):
    """V(s) = μ + σ · net(s): a tanh MLP in normalised units (see the module doc, step 6)."""

    def __init__(self, obs_dim: int, hidden_sizes: Sequence[int]):
        super().__init__()
        self.net = tanh_mlp(obs_dim, hidden_sizes, 1)
        self.register_buffer("mu", torch.zeros(()))
        self.register_buffer("sigma", torch.ones(()))

    def normalized(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mu + self.sigma * self.normalized(obs)

    @torch.no_grad()
    def set_statistics(self, mu: float, sigma: float) -> None:
        """New (μ, σ), with the output layer rescaled so that V(s) is unchanged."""
        last = self.net[-1]
        old_mu, old_sigma = float(self.mu), float(self.sigma)
        last.weight.mul_(old_sigma / sigma)
        last.bias.mul_(old_sigma).add_(old_mu - mu).div_(sigma)
        self.mu.fill_(mu)
        self.sigma.fill_(sigma)


@dataclasses.dataclass(frozen=True)
class TrpoConfig:
    max_kl: float = 0.01            # δ: the trust region, mean KL(π_old ‖ π_new) per update
    gamma: float = 0.99
    gae_lambda: float = 0.97
    cg_iters: int = 10
    cg_damping: float = 0.1         # F + damping I in the conjugate gradient and the step size
    backtrack_ratio: float = 0.8    # line search: step fractions 1, r, r², ...
    max_backtracks: int = 15
    value_learning_rate: float = 1e-3
    value_epochs: int = 10
    value_batch_size: int = 128
    normalize_advantages: bool = True


@dataclasses.dataclass
class Rollout:
    """An on-policy batch, ``[T]`` rows in time order (episodes back to back)."""

    obs: torch.Tensor        # [T, D]
    actions: torch.Tensor    # [T, A], the sampled (unclipped) actions
    rewards: torch.Tensor    # [T]
    discounts: torch.Tensor  # [T], 0 on a true termination, 1 otherwise
    next_obs: torch.Tensor   # [T, D]
    ends: torch.Tensor       # [T] bool, the episode ended at t or the batch was cut there


def gae(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray, discounts: np.ndarray,
        ends: np.ndarray, gamma: float, lam: float) -> np.ndarray:
    """GAE(λ) advantages ``[T]`` (float64); see the module doc, step 1."""
    adv = np.zeros(len(rewards), np.float64)
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        d = float(discounts[t])
        delta = float(rewards[t]) + gamma * d * float(next_values[t]) - float(values[t])
        running = delta + (0.0 if ends[t] else gamma * lam * d * running)
        adv[t] = running
    return adv


def conjugate_gradient(matvec: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor,
                       iters: int, residual_tol: float = 1e-10) -> torch.Tensor:
    """Approximately solves ``A x = b`` for symmetric positive definite A given ``v -> A v``."""
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rr = torch.dot(r, r)
    for _ in range(iters):
        if rr <= residual_tol:
            break
        ap = matvec(p)
        alpha = rr / torch.dot(p, ap)
        x += alpha * p
        r -= alpha * ap
        rr_new = torch.dot(r, r)
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def line_search(evaluate: Callable[[float], tuple[float, float]], surrogate_before: float,
                max_kl: float, ratio: float, max_backtracks: int):
    """Backtracking on step fractions ``1, ratio, ratio², ...`` (``max_backtracks`` of them).

    ``evaluate(fraction) -> (surrogate, kl)`` measures a candidate step. Returns
    ``(k, fraction, surrogate, kl)`` of the first candidate with ``kl <= max_kl`` and
    ``surrogate > surrogate_before`` (both finite), or None when no candidate satisfies both.
    """
    for k in range(max_backtracks):
        fraction = ratio ** k
        surr, kl = evaluate(fraction)
        if math.isfinite(surr) and math.isfinite(kl) and kl <= max_kl and surr > surrogate_before:
            return k, fraction, surr, kl
    return None


def _flat(tensors) -> torch.Tensor:
    return torch.cat([t.reshape(-1) for t in tensors])


class TrpoLearner:
    """A Gaussian policy and a value function, improved by ``update(rollout)`` (one iteration)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int],
                 config: TrpoConfig, *, value_hidden_sizes: Sequence[int] | None = None,
                 init_log_std: float = 0.0, generator: torch.Generator | None = None):
        self.config = config
        self.policy = GaussianPolicy(obs_dim, act_dim, hidden_sizes, init_log_std)
        self.value = ValueFunction(obs_dim, value_hidden_sizes or hidden_sizes)
        self.value_optimizer = torch.optim.Adam(self.value.parameters(),
                                                lr=config.value_learning_rate)
        self.generator = generator if generator is not None else torch.Generator()
        self._params = list(self.policy.parameters())

    # ------------------------------------------------------------------------ parameters
    def flat_params(self) -> torch.Tensor:
        return _flat([p.detach() for p in self._params]).clone()

    @torch.no_grad()
    def set_flat_params(self, flat: torch.Tensor) -> None:
        start = 0
        for p in self._params:
            n = p.numel()
            p.copy_(flat[start:start + n].view_as(p))
            start += n

    # ------------------------------------------------------------------------ the update
    def advantages(self, rollout: Rollout) -> tuple[torch.Tensor, torch.Tensor]:
        """(advantages, λ-return targets) ``[T]`` with the current value function."""
        cfg = self.config
        with torch.no_grad():
            values = self.value(rollout.obs).double().numpy()
            next_values = self.value(rollout.next_obs).double().numpy()
        adv = gae(rollout.rewards.double().numpy(), values, next_values,
                  rollout.discounts.double().numpy(), rollout.ends.numpy(), cfg.gamma,
                  cfg.gae_lambda)
        returns = adv + values
        dtype = rollout.obs.dtype
        return torch.from_numpy(adv).to(dtype), torch.from_numpy(returns).to(dtype)

    def update(self, rollout: Rollout) -> dict[str, float]:
        """One TRPO iteration on ``rollout``; returns ``TRPO_STAT_KEYS`` as floats."""
        cfg = self.config
        obs, actions = rollout.obs, rollout.actions
        advantages, returns = self.advantages(rollout)
        if cfg.normalize_advantages:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)

        with torch.no_grad():
            old_mean, old_log_std = self.policy(obs)
            old_log_prob = self.policy.log_prob(obs, actions)

        def surrogate() -> torch.Tensor:
            ratio = torch.exp(self.policy.log_prob(obs, actions) - old_log_prob)
            return (ratio * advantages).mean()

        def mean_kl() -> torch.Tensor:
            mean, log_std = self.policy(obs)
            return gaussian_kl(old_mean, old_log_std, mean, log_std).mean()

        def fisher_vector_product(v: torch.Tensor) -> torch.Tensor:
            grads = torch.autograd.grad(mean_kl(), self._params, create_graph=True)
            grad_v = torch.dot(_flat(grads), v)
            hv = torch.autograd.grad(grad_v, self._params)
            return _flat(hv) + cfg.cg_damping * v

        # 2. surrogate gradient; 3. natural gradient direction; 4. the full trust-region step.
        surr_before = surrogate()
        g = _flat(torch.autograd.grad(surr_before, self._params))
        surr_before = float(surr_before.detach())
        direction = conjugate_gradient(fisher_vector_product, g, cfg.cg_iters)
        shs = float(torch.dot(direction, fisher_vector_product(direction)))
        stats = {"kl": 0.0, "accepted": 0.0, "backtracks": float(cfg.max_backtracks),
                 "step_fraction": 0.0, "surrogate_gain": 0.0, "expected_gain": 0.0}
        old_params = self.flat_params()
        if math.isfinite(shs) and shs > 0.0 and bool(torch.isfinite(direction).all()):
            full_step = math.sqrt(2.0 * cfg.max_kl / shs) * direction
            stats["expected_gain"] = float(torch.dot(g, full_step))

            def evaluate(fraction: float) -> tuple[float, float]:
                self.set_flat_params(old_params + fraction * full_step)
                with torch.no_grad():
                    return float(surrogate()), float(mean_kl())

            # 5. backtracking line search: the KL bound and an improvement, both measured.
            found = line_search(evaluate, surr_before, cfg.max_kl, cfg.backtrack_ratio,
                                cfg.max_backtracks)
            if found is None:
                self.set_flat_params(old_params)
            else:
                k, fraction, surr, kl = found
                self.set_flat_params(old_params + fraction * full_step)
                stats.update(kl=kl, accepted=1.0, backtracks=float(k), step_fraction=fraction,
                             surrogate_gain=surr - surr_before)

        # 6. value function regression on the λ-returns.
        value_loss, explained = self.fit_value(obs, returns)
        with torch.no_grad():
            std = float(self.policy.log_std.exp().mean())
            entropy = float(self.policy.entropy())
        stats.update(value_loss=value_loss, explained_variance=explained, entropy=entropy,
                     std=std, return_mean=float(returns.mean()))
        return stats

    def fit_value(self, obs: torch.Tensor, returns: torch.Tensor) -> tuple[float, float]:
        """Regression of V on ``returns``; (final mean squared error in return units,
        explained variance of the pre-fit predictions)."""
        cfg = self.config
        with torch.no_grad():
            before = self.value(obs)
            var = float(returns.var()) if len(returns) > 1 else 0.0
            explained = (1.0 - float((returns - before).var()) / var) if var > 0 else math.nan
        mu = float(returns.mean())
        sigma = max(float(returns.std()) if len(returns) > 1 else 1.0, 1e-6)
        self.value.set_statistics(mu, sigma)
        target = (returns - mu) / sigma
        n = len(obs)
        size = min(cfg.value_batch_size, n)
        for _ in range(cfg.value_epochs):
            perm = torch.randperm(n, generator=self.generator)
            for start in range(0, n - size + 1, size):
                idx = perm[start:start + size]
                loss = (self.value.normalized(obs[idx]) - target[idx]).square().mean()
                self.value_optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.value_optimizer.step()
        with torch.no_grad():
            mse = float((self.value(obs) - returns).square().mean())
        return mse, explained

    # ------------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        return {"policy": self.policy.state_dict(), "value": self.value.state_dict(),
                "value_optimizer": self.value_optimizer.state_dict(),
                "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.value.load_state_dict(state["value"])
        self.value_optimizer.load_state_dict(state["value_optimizer"])
        self.generator.set_state(state["generator"])
