"""DOMiNO: successor-feature diversity under a Lagrangian near-optimality constraint, as a
Diversity and a Constraint of the one SAC learner (agents/parts.py).

Zahavy, Schroecker, Behbahani, Baumli, Flennerhag, Hou and Singh, "Discovering Policies with
DOMiNO: Diversity Optimization Maintaining Near Optimality" (2022), maximise the diversity of a
set of policies' successor features, each policy kept near-optimal by a Lagrange multiplier
that mixes its task reward with its diversity reward. Here, with the choices that fit it to
this learner (fixed before any run):

- **features** φ(s): the diversity columns of the observation (``discriminator_keys``: nav2d's
  position), raw;
- **successor features** ψ_z, latent z's average features: an exponential moving average (rate
  ``sf_rate``) of the mean φ(s') of each of z's training episodes (DOMiNO estimates its
  average features by moving averages too); a latent's first episode sets it;
- **diversity reward** of a transition of z, DOMiNO's max-min objective's repulsive reward:
  ``alpha (φ(s') - ψ̄) · (ψ_z - ψ_j*)``, j* the latent whose ψ is nearest ψ_z: the gradient of
  ½ ||ψ_z - ψ_j*||² in ψ_z. φ is centred at the latents' mean ψ̄ so that an offset that is
  constant along z's episodes does not pay for longer episodes (nav2d ends at the goal). It
  is 0 until two latents have finished an episode;
- **constraint**: the reward of a transition of z is ``σ(μ_z) r + (1 - σ(μ_z)) diversity``
  (DOMiNO's mixing by a sigmoid multiplier); at each episode of z, dual ascent
  ``μ_z <- clip(μ_z + dual_lr clip((threshold - R̂_z) / ε, -1, 1), -MU_MAX, MU_MAX)``, R̂_z the
  mean of z's last ``dual_window`` episode returns, ε = eps_fraction |R_SAC| and the threshold
  SMERL's R_SAC - ε. μ_z starts at 0 (equal weights). With R_SAC given, no latent is set
  aside to measure the optimum (DOMiNO's first policy maximises the task alone): every latent
  is constrained against R_SAC, as SMERL's are.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from agents import parts

MU_MAX = 5.0  # |μ_z| bound: σ(5) = 0.993, and a multiplier never has far to come back


@dataclasses.dataclass(frozen=True)
class SuccessorFeatureDiversity(parts.Diversity):
    """DOMiNO's repulsive successor-feature reward (module docstring); nothing trained."""

    rate: float = 0.1
    name = "successor_features"

    def init_state(self, num_latents: int, feature_size: int) -> parts.State:
        return {"psi": [[0.0] * feature_size for _ in range(num_latents)],
                "seen": [False] * num_latents}

    def coefficients(self, state, device):
        psi = np.asarray(state["psi"], dtype=np.float64)  # [K, F]
        seen = np.flatnonzero(state["seen"])
        gap = np.zeros_like(psi)
        center = psi[seen].mean(0) if len(seen) else np.zeros(psi.shape[1])
        if len(seen) >= 2:
            for z in seen:
                others = seen[seen != z]
                nearest = others[np.argmin(np.linalg.norm(psi[others] - psi[z], axis=1))]
                gap[z] = psi[z] - psi[nearest]
        return {"sf_gap": torch.tensor(gap, dtype=torch.float32, device=device),
                "sf_center": torch.tensor(center, dtype=torch.float32, device=device)}

    def intrinsic(self, nets, batch, coef, terms) -> torch.Tensor:
        phi = parts.diversity_input(batch.next_obs, terms)
        return coef["alpha"] * ((phi - coef["sf_center"])
                                * coef["sf_gap"][batch.latent]).sum(-1)

    def end_episode(self, nets, next_obs, latent, coef, terms, state):
        phi = parts.diversity_input(next_obs, terms).float()
        intrinsic = float(((phi - coef["sf_center"]) * coef["sf_gap"][latent]).sum())
        mean = phi.double().mean(0).tolist()
        psi = [list(row) for row in state["psi"]]
        psi[latent] = ([p + self.rate * (m - p) for p, m in zip(psi[latent], mean, strict=True)]
                       if state["seen"][latent] else mean)
        seen = list(state["seen"])
        seen[latent] = True
        return {"psi": psi, "seen": seen}, {"intrinsic_return": intrinsic}


@dataclasses.dataclass(frozen=True)
class MixingConstraint(parts.LagrangianGate):
    """DOMiNO's Lagrangian reward mixing: task weight σ(μ_z), diversity weight 1 - σ(μ_z)
    (module docstring); the multipliers and return windows are a LagrangianGate's."""

    weights_task = True

    def coefficients(self, state, device):
        task = [1.0 / (1.0 + math.exp(-mu)) for mu in state["multipliers"]]
        return {"threshold": torch.tensor(-math.inf, dtype=torch.float64, device=device),
                "gate_always": torch.tensor(True, device=device),
                "latent_weight": torch.tensor([1.0 - w for w in task], device=device),
                "latent_task_weight": torch.tensor(task, device=device)}

    def step(self, multiplier: float, violation: float) -> float:
        return min(MU_MAX, max(-MU_MAX, multiplier + self.dual_lr * violation))


parts.DIVERSITIES["successor_features"] = lambda config: SuccessorFeatureDiversity(config.sf_rate)
parts.CONSTRAINTS["mixing"] = lambda config: MixingConstraint(
    int(config.num_latents), config.gate_threshold(), dual_lr=config.dual_lr,
    dual_window=config.dual_window, eps_fraction=config.eps_fraction, reference=config.r_sac)
