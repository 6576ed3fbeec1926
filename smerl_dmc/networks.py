"""Networks for the agents: MLP, tanh-Gaussian policy, twin-Q ensemble, discriminator.

All layers use PyTorch's default ``nn.Linear`` initialisation (uniform ±1/sqrt(fan_in) for weights
and biases). The ensemble (twin critics) stores its members' weights stacked, ``[E, in, out]``, and
evaluates all members with one batched matmul per layer; ``EnsembleMLP.member(i)`` gives the
equivalent plain ``nn.Sequential`` (used by the reference implementation in the tests).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

LOG_2 = math.log(2.0)
LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def mlp(in_dim: int, hidden_sizes: Sequence[int], out_dim: int) -> nn.Sequential:
    """ReLU MLP ``in_dim -> hidden... -> out_dim`` (no output activation)."""
    layers: list[nn.Module] = []
    dim = in_dim
    for width in hidden_sizes:
        layers += [nn.Linear(dim, width), nn.ReLU()]
        dim = width
    layers.append(nn.Linear(dim, out_dim))
    return nn.Sequential(*layers)


class EnsembleMLP(nn.Module):
    """``num_members`` independent ReLU MLPs evaluated together with batched matmuls.

    ``forward(x)`` takes ``x`` of shape ``[B, in]`` (the same input for every member) or
    ``[E, B, in]`` and returns ``[E, B, out]``. ``detach_params=True`` evaluates with detached
    weights: gradients then flow to the input only (the actor loss needs dQ/da, never dQ/dθ).
    """

    def __init__(self, num_members: int, in_dim: int, hidden_sizes: Sequence[int], out_dim: int):
        super().__init__()
        self.num_members = num_members
        dims = [in_dim, *hidden_sizes, out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(dims[:-1], dims[1:], strict=True):
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(torch.empty(num_members, fan_in, fan_out)))
            self.biases.append(nn.Parameter(torch.empty(num_members, 1, fan_out)))
            nn.init.uniform_(self.weights[-1], -bound, bound)
            nn.init.uniform_(self.biases[-1], -bound, bound)

    def forward(self, x: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.num_members, -1, -1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if detach_params:
                w, b = w.detach(), b.detach()
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = F.relu(x)
        return x

    @torch.no_grad()
    def member(self, index: int) -> nn.Sequential:
        """A plain ``nn.Sequential`` copy of member ``index`` (same numbers, separate tensors)."""
        dims = [self.weights[0].shape[1]] + [w.shape[2] for w in self.weights]
        net = mlp(dims[0], dims[1:-1], dims[-1])
        linears = [m for m in net if isinstance(m, nn.Linear)]
        for lin, w, b in zip(linears, self.weights, self.biases, strict=True):
            lin.weight.copy_(w[index].T)
            lin.bias.copy_(b[index, 0])
        return net.to(self.weights[0].device)


class TanhGaussianPolicy(nn.Module):
    """π(a|x) = tanh(N(μ(x), σ(x)²)), actions in [-1, 1]^A; log σ clamped to [min, max]."""

    def __init__(self, in_dim: int, action_dim: int, hidden_sizes: Sequence[int],
                 log_std_min: float = -20.0, log_std_max: float = 2.0):
        super().__init__()
        self.action_dim = action_dim
        self.log_std_min = float(log_std_min)
        self.log_std_max = float(log_std_max)
        self.net = mlp(in_dim, hidden_sizes, 2 * action_dim)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (mean, log_std) of the pre-tanh Gaussian, in float32."""
        out = self.net(x).float()
        mean, log_std = out.split(self.action_dim, dim=-1)
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def sample(self, x: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised sample a = tanh(μ + σ·noise) and its log-probability ``[B]``."""
        mean, log_std = self(x)
        u = mean + log_std.exp() * noise
        action = torch.tanh(u)
        # log N(u; μ, σ) - Σ log(1 - tanh(u)²), the latter as 2(log 2 - u - softplus(-2u)).
        log_prob = (-0.5 * noise.square() - log_std - LOG_SQRT_2PI).sum(-1)
        log_prob = log_prob - (2.0 * (LOG_2 - u - F.softplus(-2.0 * u))).sum(-1)
        return action, log_prob

    def mode(self, x: torch.Tensor) -> torch.Tensor:
        """The deterministic action tanh(μ)."""
        mean, _ = self(x)
        return torch.tanh(mean)


class Discriminator(nn.Module):
    """q(z|s): an MLP classifier from (part of) the observation to ``num_latents`` logits."""

    def __init__(self, in_dim: int, num_latents: int, hidden_sizes: Sequence[int]):
        super().__init__()
        self.num_latents = num_latents
        self.net = mlp(in_dim, hidden_sizes, num_latents)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).float()

    def log_prob(self, x: torch.Tensor, latents: torch.Tensor) -> torch.Tensor:
        """log q(z|s) for each row, ``[B]``."""
        return F.log_softmax(self(x), dim=-1).gather(-1, latents.unsqueeze(-1)).squeeze(-1)
