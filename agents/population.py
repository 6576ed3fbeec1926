"""Population: N independent DiversityAgents trained as one batch (an execution strategy).

A population is not a new algorithm. Each member is an ordinary ``DiversityAgent`` with its own
method preset (task weight, alpha, gate), seed, networks, temperature, replay buffer, random
generators and environment; what the members share is the *calls*:

- **one update for all members per env step**: every member's networks are stacked along a
  leading member dimension (``[N, ...]`` per tensor) and the one-agent loss
  ``agents.diversity.smerl_losses`` is evaluated for all members at once with
  ``torch.func.vmap`` over ``torch.func.functional_call`` (the loss stays written once, for one
  agent); one backward pass of the members' summed losses gives each member the gradient of
  its own loss, and one Adam step (written here over the stacked tensors, with a step count per
  member) updates them all;
- **one policy forward for all members' actions** per env step.

The members' own parameters are views of the stacked tensors, so a member acts, evaluates and
checkpoints exactly like a standalone agent; ``sync_members()`` writes the population's Adam
moments and step counts into each member's optimizer state, so a member's ``state_dict()`` is
a standalone training state (and a standalone checkpoint can join a population).

Each member samples its minibatch and its reparameterisation noise from its own buffer with its
own generator, in the order a standalone agent does; a member updates only once its own buffer
holds ``learning_starts`` transitions of completed episodes (members whose episodes end at
different times start learning at different steps, with their own Adam step counts).

Members must agree on everything that fixes a tensor's shape or is shared by the one Adam step:
K, network sizes, observation keys, batch size, learning rate, gamma, tau, bf16, updates per
step, learning starts and the device (``compatibility_key``). SAC (K=1) therefore forms a
population of its own, apart from the K=5 methods.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch
from torch.func import functional_call, vmap

from agents.diversity import STAT_KEYS, DiversityAgent, UpdateTerms
from agents.parts import diversity_for
from smerl_dmc.loop import NonFiniteError
from smerl_dmc.replay import Batch

# DiversityConfig fields members must share (shapes, the one Adam step, the update schedule).
SHARED_FIELDS = ("num_latents", "hidden_sizes", "discriminator_hidden_sizes",
                 "observation_keys", "discriminator_keys", "batch_size", "learning_rate",
                 "gamma", "tau", "bf16", "updates_per_step", "learning_starts", "log_std_min",
                 "log_std_max", "latent_temperature")
_ADAM_BETAS = (0.9, 0.999)  # torch.optim.Adam's defaults, as DiversityAgent's optimiser uses
_ADAM_EPS = 1e-8
_INTRINSIC_STATS = ("intrinsic_mean", "gate_fraction")


def compatibility_key(config) -> tuple:
    """Members whose DiversityConfigs give the same key can share a population."""
    values = config.to_dict()
    diversity = diversity_for(config)
    return tuple((name, repr(values[name])) for name in SHARED_FIELDS) + (
        ("device", str(config.resolved_device())), ("diversity", repr(diversity)))


class Population:
    """N DiversityAgents updated together (see the module docstring)."""

    def __init__(self, members: Sequence[DiversityAgent]):
        members = list(members)
        if not members:
            raise ValueError("a population needs at least one member")
        if any(not isinstance(m, DiversityAgent) for m in members):
            raise TypeError("population members must be DiversityAgents")
        if len({id(m) for m in members}) != len(members):
            raise ValueError("a population cannot hold the same agent twice")
        first = members[0]
        key = compatibility_key(first.config)
        for i, m in enumerate(members[1:], 1):
            if compatibility_key(m.config) != key:
                diff = [n for (n, a), (_, b) in zip(compatibility_key(m.config), key,
                                                     strict=True) if a != b]
                raise ValueError(f"member {i} ({m.config.method}) cannot share a population "
                                 f"with member 0 ({first.config.method}): they differ in "
                                 + ", ".join(diff))
            if (m.observation_size, m.action_size, m._policy_dim) != (
                    first.observation_size, first.action_size, first._policy_dim):
                raise ValueError(f"member {i} sees another observation or action layout")
        self.members = members
        self.size = n = len(members)
        self.device = first.device
        cfg = first.config
        self._batch_size, self._action_size = cfg.batch_size, first.action_size
        self._updates_per_step = cfg.updates_per_step
        self._learning_starts = max(cfg.learning_starts, 1)
        self._lr, self._tau = cfg.learning_rate, cfg.tau

        # ---- stacked parameters; members' parameters become views of them -----------------
        self._names = [name for name, _ in first.nets.named_parameters()]
        self._trained_names = [name for name, p in first.nets.named_parameters()
                               if p.requires_grad]
        member_params = [dict(m.nets.named_parameters()) for m in members]
        self.params: dict[str, torch.Tensor] = {}
        for name in self._names:
            stack = torch.stack([mp[name].detach() for mp in member_params])
            for i, mp in enumerate(member_params):
                mp[name].data = stack[i]
            self.params[name] = stack.requires_grad_(name in self._trained_names)
        self._trained = [self.params[n] for n in self._trained_names]
        self._critic = [self.params[n] for n in self._names if n.startswith("critic.")]
        self._target = [self.params[n] for n in self._names if n.startswith("target_critic.")]
        self._member_params = member_params

        # ---- Adam state: moments and a step count per member (from the members' optimisers)
        self._exp_avg = {n: torch.zeros_like(self.params[n]) for n in self._trained_names}
        self._exp_avg_sq = {n: torch.zeros_like(self.params[n]) for n in self._trained_names}
        self.adam_steps = torch.zeros(n, dtype=torch.float64, device=self.device)
        self._has_state: set[str] = set()  # tensors Adam has updated (state to save)
        self._import_optimizer_states()

        # ---- what the one-agent loss needs, per member (vmapped) and shared (static) ------
        # a term any member computes is computed for all (neutral numbers for the others)
        anyone = {name: any(getattr(m.terms, name) for m in members)
                  for name in ("intrinsic", "latent_weights", "latent_task_weights")}
        self.terms = dataclasses.replace(first.terms, **anyone)
        for i, m in enumerate(members):
            mine = dataclasses.replace(m.terms, **anyone)
            if not _same_terms(mine, self.terms):
                raise ValueError(f"member {i} computes a different update (diversity part, "
                                 "gamma, bf16, observation columns)")
        self._coef_keys = tuple(first.coefficients)
        for i, m in enumerate(members):
            if tuple(m.coefficients) != self._coef_keys:
                raise ValueError(f"member {i}'s parts weigh their terms with other numbers "
                                 f"({', '.join(m.coefficients)} against "
                                 f"{', '.join(self._coef_keys)})")
        self._stat_nan = torch.zeros(n, len(STAT_KEYS), dtype=torch.bool, device=self.device)
        for i, m in enumerate(members):
            if not m.terms.intrinsic:
                for key in _INTRINSIC_STATS:
                    self._stat_nan[i, STAT_KEYS.index(key)] = True
        self.refresh_coefficients()
        base = first.nets
        terms = self.terms

        def member_losses(params, batch, noise, coef):
            return functional_call(base, params, (batch, noise, coef, terms))

        def member_policy(params, x):
            return functional_call(base.policy_net, params, (x,))

        self._losses = vmap(member_losses)
        self._policy = vmap(member_policy)
        self._policy_names = {n: n[len("policy_net."):] for n in self._names
                              if n.startswith("policy_net.")}
        self._blank = _blank_batch(self._batch_size, first.observation_size, self._action_size,
                                   self.device)
        self._blank_noise = torch.zeros((2, self._batch_size, self._action_size),
                                        device=self.device)

    # ------------------------------------------------------------------------- coefficients
    def refresh_coefficients(self) -> None:
        """Re-reads every member's coefficients (``update`` does when a member's changed: a
        new threshold, online R*, Lagrange weights)."""
        self._coef_versions = [m.coefficients_version for m in self.members]
        coef = {}
        for key in self._coef_keys:
            values = [m.coefficients[key] for m in self.members]
            if isinstance(values[0], torch.Tensor):  # each member's tensor, its dtype kept
                coef[key] = torch.stack(values).to(self.device)
            else:  # the config's numbers
                coef[key] = torch.tensor(values, dtype=torch.float32, device=self.device)
        self._coef = coef

    # ------------------------------------------------------------------------------ acting
    def select_actions(self, observations: Sequence, active: Sequence[bool] | None = None
                       ) -> list[np.ndarray | None]:
        """Each member's stochastic action for its observation (its running episode's z), from
        one batched policy forward. Members not ``active`` get None and draw no noise."""
        active = [True] * self.size if active is None else list(active)
        rows = []
        for m, obs, on in zip(self.members, observations, active, strict=True):
            if on:
                flat = m._obs if obs is m._obs_source else m.flatten(obs)
                m._act_in[0, :m._policy_dim] = flat[:m._policy_dim]
            rows.append(m._act_in_t)
        x = torch.stack(rows).to(self.device, non_blocking=True)  # [N, 1, d + K]
        policy_params = {short: self.params[n] for n, short in self._policy_names.items()}
        with torch.no_grad():
            mean, log_std = self._policy(policy_params, x)
            noise = torch.zeros_like(mean)
            for i, (m, on) in enumerate(zip(self.members, active, strict=True)):
                if on:
                    noise[i] = torch.randn(mean.shape[1:], generator=m._gen, device=self.device)
            action = torch.tanh(mean + log_std.exp() * noise).cpu().numpy()
        return [m._to_env_action(a)[0] if on else None
                for m, a, on in zip(self.members, action, active, strict=True)]

    def step(self, loops: Sequence, live: Sequence[bool] | None = None) -> list:
        """One env step of every live member's ``smerl_dmc.loop.EnvironmentLoop`` (``loops[i]``
        runs ``members[i]``): batched actions, each environment stepped, one batched update.
        Returns per member the row of the episode the step ended, None, or the
        ``NonFiniteError`` that stopped the member there (leave it out of later steps)."""
        live = [True] * self.size if live is None else list(live)
        out: list = [None] * self.size
        observations = [loop.begin_step() if on else None
                        for loop, on in zip(loops, live, strict=True)]
        actions = self.select_actions(observations, live)
        for i, (loop, action) in enumerate(zip(loops, actions, strict=True)):
            if live[i]:
                try:
                    loop.step(action)
                except NonFiniteError as err:
                    out[i], live[i] = err, False
        stats = self.update(live)
        for i, loop in enumerate(loops):
            if live[i]:
                try:
                    out[i] = loop.end_step(stats[i])
                except NonFiniteError as err:
                    out[i] = err
        return out

    # ---------------------------------------------------------------------------- learning
    def ready(self) -> list[bool]:
        """Which members have enough completed-episode transitions to learn."""
        return [m.buffer.num_sampleable >= self._learning_starts for m in self.members]

    def update(self, active: Sequence[bool] | None = None) -> list[dict[str, float] | None]:
        """``updates_per_step`` gradient steps of every active member that is ready; returns
        each member's last step statistics (``STAT_KEYS``), None for the others."""
        active = [True] * self.size if active is None else list(active)
        ready = [a and r for a, r in zip(active, self.ready(), strict=True)]
        if not any(ready):
            return [None] * self.size
        mask = torch.tensor(ready, dtype=torch.float32, device=self.device)
        if [m.coefficients_version for m in self.members] != self._coef_versions:
            self.refresh_coefficients()
        for _ in range(self._updates_per_step):
            batches, noises = [], []
            for m, on in zip(self.members, ready, strict=True):
                if on:  # the member's own minibatch and noise, drawn as a standalone agent does
                    batches.append(m.buffer.sample(self._batch_size, m._gen))
                    noises.append(torch.randn((2, self._batch_size, self._action_size),
                                              generator=m._gen, device=self.device))
                else:
                    batches.append(self._blank)
                    noises.append(self._blank_noise)
            batch = Batch(*(torch.stack(field) for field in zip(*batches, strict=True)))
            stats = self.sgd_step(batch, torch.stack(noises), mask)
            for m, on in zip(self.members, ready, strict=True):
                m.num_updates += on
        stats = stats.cpu().tolist()
        return [dict(zip(STAT_KEYS, s, strict=True)) if on else None
                for s, on in zip(stats, ready, strict=True)]

    def sgd_step(self, batch: Batch, noise: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """One gradient step of the members with ``mask`` 1 on stacked minibatches
        (``[N, B, ...]``); returns the ``[N, len(STAT_KEYS)]`` statistics."""
        total, stats = self._losses(self.params, batch, noise, self._coef)
        for p in self._trained:
            p.grad = None
        (total * mask).sum().backward()
        with torch.no_grad():
            self._adam_step(mask)
            weight = (self._tau * mask)
            for target, critic in zip(self._target, self._critic, strict=True):
                target.lerp_(critic, weight.view(-1, *[1] * (critic.dim() - 1)))
        # SAC-K's intrinsic statistics are NaN, as a standalone SAC-K's are
        return torch.where(self._stat_nan, torch.nan, stats.detach())

    def _adam_step(self, mask: torch.Tensor) -> None:
        """Adam (torch.optim.Adam's update, no weight decay) on the stacked tensors, with each
        member's own step count; members with mask 0 are left exactly as they are."""
        beta1, beta2 = _ADAM_BETAS
        self.adam_steps += mask.to(self.adam_steps.dtype)
        steps = self.adam_steps.clamp(min=1.0)
        bias1 = 1.0 - beta1 ** steps
        bias2_sqrt = (1.0 - beta2 ** steps).sqrt()
        step_size = (self._lr / bias1 * mask.to(bias1.dtype)).float()
        bias2_sqrt = bias2_sqrt.float()
        for name in self._trained_names:
            p, m, v = self.params[name], self._exp_avg[name], self._exp_avg_sq[name]
            if p.grad is None:  # not in this update (SAC's untrained discriminator)
                continue
            self._has_state.add(name)
            shape = (-1,) + (1,) * (p.dim() - 1)
            keep = mask.view(shape)
            grad = p.grad * keep
            m.lerp_(grad, (1.0 - beta1) * keep)
            v.lerp_(grad * grad, (1.0 - beta2) * keep)
            denom = v.sqrt() / bias2_sqrt.view(shape) + _ADAM_EPS
            p.sub_(step_size.view(shape) * m / denom)

    # -------------------------------------------------------------------------- checkpoints
    def _import_optimizer_states(self) -> None:
        for i, (m, params) in enumerate(zip(self.members, self._member_params, strict=True)):
            states = {n: m.optimizer.state.get(params[n]) for n in self._trained_names}
            states = {n: s for n, s in states.items() if s}
            if not states:
                continue
            steps = {float(s["step"]) for s in states.values()}
            if len(steps) != 1:
                raise ValueError(f"member {i}'s parameters have different Adam step counts")
            self.adam_steps[i] = steps.pop()
            self._has_state.update(states)
            with torch.no_grad():
                for name, s in states.items():
                    self._exp_avg[name][i].copy_(s["exp_avg"])
                    self._exp_avg_sq[name][i].copy_(s["exp_avg_sq"])

    def sync_members(self) -> None:
        """Writes each member's Adam moments and step count into its own optimizer state, the
        format torch.optim.Adam(fused=True) keeps: a member's ``state_dict()`` is then its whole
        standalone training state."""
        for i, (m, params) in enumerate(zip(self.members, self._member_params, strict=True)):
            m.optimizer.state.clear()
            steps = float(self.adam_steps[i])
            if steps == 0:
                continue
            for name in self._trained_names:
                if name not in self._has_state:
                    continue
                m.optimizer.state[params[name]] = {
                    "step": torch.tensor(steps, dtype=torch.float32, device=self.device),
                    "exp_avg": self._exp_avg[name][i].detach().clone(),
                    "exp_avg_sq": self._exp_avg_sq[name][i].detach().clone()}


def _same_terms(a: UpdateTerms, b: UpdateTerms) -> bool:
    for field in dataclasses.fields(UpdateTerms):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, torch.Tensor) or isinstance(y, torch.Tensor):
            if (x is None) != (y is None):
                return False
            if x is not None and not (x.shape == y.shape and bool(torch.equal(x, y))
                                      or bool(torch.isnan(x).all() and torch.isnan(y).all())):
                return False
        elif x != y:
            return False
    return True


def _blank_batch(batch_size: int, obs_dim: int, action_dim: int, device) -> Batch:
    """Zeros standing in for a member that does not learn this step (its loss is masked)."""
    def zeros(*shape, dtype=torch.float32):
        return torch.zeros(shape, dtype=dtype, device=device)

    return Batch(obs=zeros(batch_size, obs_dim), action=zeros(batch_size, action_dim),
                 reward=zeros(batch_size), next_obs=zeros(batch_size, obs_dim),
                 discount=zeros(batch_size), latent=zeros(batch_size, dtype=torch.int64),
                 episode=zeros(batch_size, dtype=torch.int64),
                 episode_return=zeros(batch_size, dtype=torch.float64),
                 episode_complete=zeros(batch_size, dtype=torch.bool))
