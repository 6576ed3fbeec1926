"""The two parts the one SAC learner (agents/diversity.py) takes: a Diversity and a Constraint.

The learner runs SAC on

    reward = task_weight_z · r  +  gate · weight_z · intrinsic

- a ``Diversity`` says what ``intrinsic`` is and trains what it needs (``DiscriminatorDiversity``:
  DIAYN's alpha (log q(z|s') - log p(z)) and its discriminator's cross-entropy; DOMiNO's
  successor features are agents/domino.py);
- a ``Constraint`` says which transitions get it and with what weight: ``Never`` (SAC, SAC-K),
  ``Always`` (DIAYN, SAC+DIAYN), ``ReturnGate`` (SMERL: the episode's own return against
  R_SAC - ε), ``LagrangianGate`` (a multiplier per latent instead of the gate),
  ``OnlineRStar`` (either gate with R* measured by latent 0) and DOMiNO's own.

A method is a preset naming one of each (agents/config.py's table; ``parts_for(config)``).

Both parts are frozen dataclasses of static settings with pure methods. What changes during
training (a multiplier, R*, successor features) is a plain ``state`` dict they take and
return, which the agent keeps and checkpoints; the numbers the update reads are the
``coefficients`` made from that state. Every constraint is a setting of one weighing function
(``weigh``: a per-latent weight and the gate 1[(episode complete or always) and R >= threshold]),
so population members with different constraints, and members with equal diversity settings,
share one update under ``torch.func.vmap`` (agents/population.py), whatever their states.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

State = dict[str, Any]


# ----------------------------------------------------------------------------- shared helpers
def autocast(terms, device: torch.device):
    """bf16 autocast of a forward pass when the update asks for it (``terms.bf16``)."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=terms.bf16)


def diversity_input(obs: torch.Tensor, terms) -> torch.Tensor:
    """The observation columns the diversity part sees (``discriminator_keys``)."""
    return obs if terms.disc_cols is None else obs.index_select(-1, terms.disc_cols)


# ----------------------------------------------------------------------------- diversity
@dataclasses.dataclass(frozen=True)
class Diversity:
    """What the intrinsic reward is. The update calls ``intrinsic`` (with no gradient: the
    reward is a target) and ``loss`` (the part's own training loss, or None); the agent calls
    ``end_episode`` at each episode's end for its summary (and the part's state)."""

    name = "diversity"

    def init_state(self, num_latents: int, feature_size: int) -> State:
        return {}

    def coefficients(self, state: State, device: torch.device) -> dict[str, Any]:
        return {}

    def intrinsic(self, nets, batch, coef, terms) -> torch.Tensor:
        raise NotImplementedError

    def loss(self, nets, batch, terms) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(loss, accuracy) of what the part trains, or None when it trains nothing."""
        return None

    def end_episode(self, nets, next_obs: torch.Tensor, latent: int, coef, terms,
                    state: State) -> tuple[State, dict[str, float]]:
        """At an episode's end, its ``next_obs`` ``[T, D]`` (every step's s'): the new state and
        the episode summary's ``intrinsic_return`` and ``episode_discriminator_accuracy``."""
        return state, {}


@dataclasses.dataclass(frozen=True)
class DiscriminatorDiversity(Diversity):
    """DIAYN's: intrinsic = alpha (log q(z|s') - log p(z)) from the current discriminator q
    (never stored), and one cross-entropy step of q(z|s_t) on every sampled transition."""

    name = "discriminator"

    def intrinsic(self, nets, batch, coef, terms) -> torch.Tensor:
        with torch.no_grad(), autocast(terms, batch.next_obs.device):
            log_q_next = nets.discriminator.log_prob(diversity_input(batch.next_obs, terms),
                                                     batch.latent)
        return coef["alpha"] * (log_q_next + coef["log_k"])

    def loss(self, nets, batch, terms) -> tuple[torch.Tensor, torch.Tensor]:
        with autocast(terms, batch.obs.device):
            logits = nets.discriminator(diversity_input(batch.obs, terms))
        return (F.cross_entropy(logits, batch.latent),
                (logits.detach().argmax(-1) == batch.latent).float().mean())

    def end_episode(self, nets, next_obs, latent, coef, terms, state):
        logits = nets.discriminator(diversity_input(next_obs, terms))
        log_q = F.log_softmax(logits, -1)[:, latent]
        z = torch.full((len(next_obs),), latent, dtype=torch.int64, device=next_obs.device)
        intrinsic, accuracy = torch.stack([(log_q + coef["log_k"]).sum(),
                                           (logits.argmax(-1) == z).float().mean()]).tolist()
        return state, {"intrinsic_return": intrinsic, "episode_discriminator_accuracy": accuracy}


# ----------------------------------------------------------------------------- constraints
def weigh(intrinsic: torch.Tensor, batch, coef, terms) -> tuple[torch.Tensor, torch.Tensor]:
    """Every constraint's effect on a minibatch: ``(weighted intrinsic, gate)`` ``[B]`` each.

    intrinsic * latent_weight[z] (when some constraint weighs latents: ``terms.latent_weights``)
    and gate = 1[(episode complete or gate_always) and its final task return >= threshold]."""
    if terms.latent_weights:
        intrinsic = intrinsic * coef["latent_weight"][batch.latent]
    gate = ((batch.episode_complete | coef["gate_always"])
            & (batch.episode_return >= coef["threshold"])).to(intrinsic.dtype)
    return intrinsic, gate


@dataclasses.dataclass(frozen=True)
class Constraint:
    """Which transitions get the intrinsic reward, with what weight (see ``weigh``).

    ``rewarded``: whether the intrinsic reward enters the reward at all (False: ``Never``).
    ``end_episode``'s fields go into the episode's summary (and the metrics' columns).
    ``weights_latents`` / ``weights_task``: whether the constraint weighs the intrinsic reward /
    the task reward per latent (``latent_weight`` / ``latent_task_weight`` coefficients)."""

    num_latents: int
    rewarded = True
    weights_latents = False
    weights_task = False

    def init_state(self) -> State:
        return {}

    def threshold(self, state: State) -> float | None:
        """The return threshold of the gate (None: no gate)."""
        return None

    def gate_open(self, state: State, task_return: float) -> bool:
        """Whether an episode with this task return gets the intrinsic reward."""
        if not self.rewarded:
            return False
        threshold = self.threshold(state)
        return threshold is None or task_return >= threshold

    def coefficients(self, state: State, device: torch.device) -> dict[str, Any]:
        threshold = self.threshold(state)
        return {"threshold": torch.tensor(-math.inf if threshold is None else threshold,
                                          dtype=torch.float64, device=device),
                "gate_always": torch.tensor(threshold is None, device=device),
                "latent_weight": torch.ones(self.num_latents, device=device)}

    def end_episode(self, state: State, latent: int, task_return: float
                    ) -> tuple[State, dict[str, Any]]:
        """At an episode's end of ``latent``: the new state and the summary's extra fields."""
        return state, {}


@dataclasses.dataclass(frozen=True)
class Never(Constraint):
    """No intrinsic reward (SAC, SAC-K: the discriminator is trained, its reward unused)."""

    rewarded = False


@dataclasses.dataclass(frozen=True)
class Always(Constraint):
    """Every transition gets the intrinsic reward (DIAYN, SAC+DIAYN)."""


@dataclasses.dataclass(frozen=True)
class ReturnGate(Constraint):
    """SMERL's gate: a transition gets the intrinsic reward when its episode is complete and its
    own final task return is >= ``value`` (R_SAC - eps_fraction |R_SAC|)."""

    value: float

    def init_state(self) -> State:
        return {"threshold": float(self.value)}

    def threshold(self, state: State) -> float | None:
        return state["threshold"]


@dataclasses.dataclass(frozen=True)
class LagrangianGate(ReturnGate):
    """A multiplier λ_z >= 0 per latent on R_z >= threshold instead of the gate: every
    transition gets the intrinsic reward weighted by 1 / (1 + λ_z). At each episode of z,
    projected dual ascent λ_z <- max(0, λ_z + dual_lr clip((threshold - R̂_z) / ε, -1, 1)), R̂_z
    the mean of z's last ``dual_window`` episode returns and ε = eps_fraction |``reference``|
    (R_SAC; without one, the threshold's size): the violation in units of the slack, clipped
    so that a latent far below the bar (an untrained one) does not pile up a multiplier it
    takes thousands of episodes to shed."""

    dual_lr: float = 0.5
    dual_window: int = 10
    eps_fraction: float = 0.1
    reference: float | None = None
    weights_latents = True

    def init_state(self) -> State:
        return {"threshold": float(self.value), "multipliers": [0.0] * self.num_latents,
                "latent_returns": [[] for _ in range(self.num_latents)]}

    def coefficients(self, state, device):
        weights = [1.0 / (1.0 + lam) for lam in state["multipliers"]]
        return {"threshold": torch.tensor(-math.inf, dtype=torch.float64, device=device),
                "gate_always": torch.tensor(True, device=device),
                "latent_weight": torch.tensor(weights, device=device)}

    def end_episode(self, state, latent, task_return):
        threshold = state["threshold"]
        if math.isfinite(threshold):
            window = (state["latent_returns"][latent] + [task_return])[-self.dual_window:]
            returns = [list(r) for r in state["latent_returns"]]
            returns[latent] = window
            reference = state.get("r_star", self.reference)
            slack = self.eps_fraction * abs(reference) if reference is not None else 0.0
            scale = slack if slack > 0 else max(abs(threshold), 1.0)
            violation = min(1.0, max(-1.0, (threshold - float(np.mean(window))) / scale))
            multipliers = list(state["multipliers"])
            multipliers[latent] = self.step(multipliers[latent], violation)
            state = {**state, "latent_returns": returns, "multipliers": multipliers}
        return state, {"multiplier": state["multipliers"][latent], "threshold": threshold}

    def step(self, multiplier: float, violation: float) -> float:
        """The dual step of one latent's multiplier (projected onto λ >= 0)."""
        return max(0.0, multiplier + self.dual_lr * violation)


@dataclasses.dataclass(frozen=True)
class OnlineRStar(Constraint):
    """``inner`` (a ReturnGate or LagrangianGate) with its threshold from R*, measured online:
    latent 0 optimises the task alone (no intrinsic reward) and its episode returns over the
    last ``window`` give R*; the threshold is R* - eps_fraction |R*|. Until latent 0 has
    finished an episode the threshold is ``inner``'s (+inf, the gate shut, unless an absolute
    threshold was given) and a LagrangianGate weighs every latent 0 (no constraint to weigh
    against yet)."""

    inner: ReturnGate
    window: int = 10
    eps_fraction: float = 0.1
    weights_latents = True

    def init_state(self) -> State:
        return {**self.inner.init_state(), "r_star": None, "r_star_returns": []}

    def threshold(self, state):
        return state["threshold"]

    def coefficients(self, state, device):
        coef = self.inner.coefficients(state, device)
        weights = coef["latent_weight"].clone()
        weights[0] = 0.0
        if isinstance(self.inner, LagrangianGate) and state["r_star"] is None:
            weights.zero_()
        return {**coef, "latent_weight": weights}

    def end_episode(self, state, latent, task_return):
        if latent == 0:
            returns = (state["r_star_returns"] + [task_return])[-self.window:]
            r_star = float(np.mean(returns))
            state = {**state, "r_star_returns": returns, "r_star": r_star,
                     "threshold": r_star - self.eps_fraction * abs(r_star)}
            fields = ({"multiplier": state["multipliers"][latent]}
                      if isinstance(self.inner, LagrangianGate) else {})
            return state, {**fields, "threshold": state["threshold"]}
        state, fields = self.inner.end_episode(state, latent, task_return)
        return state, {**fields, "threshold": state["threshold"]}


# ----------------------------------------------------------------------------- a method's parts
def _gate_family(config) -> Constraint:
    """The gated discriminator presets' constraints: SMERL's gate, or with the options the
    Lagrangian gate and / or online R*."""
    k, threshold = int(config.num_latents), config.gate_threshold()
    if config.lagrange:
        gate: ReturnGate = LagrangianGate(k, threshold, dual_lr=config.dual_lr,
                                          dual_window=config.dual_window,
                                          eps_fraction=config.eps_fraction,
                                          reference=config.r_sac)
    else:
        gate = ReturnGate(k, threshold)
    if config.online_r_star:
        return OnlineRStar(k, gate, window=config.r_star_window,
                           eps_fraction=config.eps_fraction)
    return gate


# What ``DiversityConfig.intrinsic`` and ``DiversityConfig.constraint`` name: a builder of the
# part from the config. A part in a module of its own registers itself here on import
# (agents/domino.py; agents/__init__.py imports it).
DIVERSITIES: dict[str, Callable[[Any], Diversity]] = {
    "discriminator": lambda config: DiscriminatorDiversity()}
CONSTRAINTS: dict[str, Callable[[Any], Constraint]] = {"gate": _gate_family}


def diversity_for(config) -> Diversity:
    """The Diversity a ``DiversityConfig`` names (``config.intrinsic``)."""
    return DIVERSITIES[config.intrinsic](config)


def constraint_for(config) -> Constraint:
    """The Constraint of a ``DiversityConfig``: ``Never`` without an intrinsic reward (alpha 0
    or one latent: SAC, SAC-K), ``Always`` without a gate (DIAYN, SAC+DIAYN), else the one
    ``config.constraint`` names (raises ValueError for a gated method without ``r_sac`` or
    an absolute ``threshold``)."""
    k = int(config.num_latents)
    if not config.diversity:
        return Never(k)
    if not config.gate:
        return Always(k)
    return CONSTRAINTS[config.constraint](config)


def parts_for(config) -> tuple[Diversity, Constraint]:
    """The Diversity and the Constraint of a ``DiversityConfig``."""
    return diversity_for(config), constraint_for(config)
