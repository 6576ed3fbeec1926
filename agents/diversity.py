"""DiversityAgent: the one latent-conditioned SAC learner, a Diversity and a Constraint passed in.

It serves SAC, SAC-K, DIAYN, SAC+DIAYN, SMERL and the methods beyond them: a method is a
preset naming one Diversity (what the intrinsic reward is) and one Constraint (which
transitions get it, with what weight), agents/parts.py. The whole learning update is
``DiversityAgent.sgd_step`` (read it top to bottom):

1. reward  = task_weight * r  +  gate * weight_z * intrinsic
             (DIAYN's intrinsic = alpha (log q(z|s') - log p(z)) from the *current*
             discriminator; SMERL's gate = 1[episode return >= threshold], always 1 for DIAYN /
             SAC+DIAYN, no intrinsic part for SAC / SAC-K; weight_z = 1 unless the constraint
             weighs latents);
2. the diversity part's own loss (DIAYN's: one Adam step on the cross-entropy of q(z|s_t));
3. twin critics: one Adam step on the soft TD(0) error against the target critics;
4. policy: one Adam step on  E[T log pi(a|s,z) - min Q(s,z,a)],  a ~ pi reparameterised;
5. temperature T: one Adam step towards the target entropy -|A|;
6. target critics: Polyak averaging with rate tau.

Speed (see docs/agents.md): the twin critics are one ``EnsembleMLP`` (a batched matmul per layer),
the actor loss evaluates the critics with detached weights (no critic weight gradients), all
optimisers are fused Adam, the replay buffer is preallocated and sampled with one ``randint``.
A plain reference implementation of the same update lives in tests/test_agents_reference.py.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
from collections.abc import Mapping
from typing import Any

import dm_env
import numpy as np
import torch
from dm_env import specs
from torch import nn

from agents import parts
from agents.config import DiversityConfig
from smerl_dmc import observations
from smerl_dmc.checkpoint import CheckpointError
from smerl_dmc.networks import Discriminator, EnsembleMLP, TanhGaussianPolicy
from smerl_dmc.replay import Batch, ReplayBuffer

# Entries of the statistics vector returned by ``sgd_step`` (and keys of ``update()``'s dict).
STAT_KEYS = ("critic_loss", "actor_loss", "temperature_loss", "temperature", "entropy",
             "discriminator_loss", "discriminator_accuracy", "q_mean", "reward_mean",
             "intrinsic_mean", "gate_fraction")

# Config fields that fix the shapes of the networks and the buffer: a checkpoint must agree.
_STRUCTURAL = ("num_latents", "hidden_sizes", "discriminator_hidden_sizes", "observation_keys",
               "discriminator_keys", "latent_temperature")


@dataclasses.dataclass(frozen=True)
class UpdateTerms:
    """The static shape of the update: which terms exist, and constants every member shares."""

    policy_dim: int                 # leading observation columns the policy and critics see
    diversity: parts.Diversity      # what the intrinsic reward is (static settings)
    train_diversity: bool           # K > 1 and the diversity part has a loss (DIAYN's q)
    intrinsic: bool                 # the intrinsic reward enters the SAC reward
    latent_weights: bool            # the intrinsic reward is weighted per latent (coefficient)
    latent_task_weights: bool       # the task reward is weighted per latent (coefficient)
    latent_temperature: bool        # one entropy coefficient per latent
    gamma: float
    bf16: bool                      # bf16 autocast of the forward passes
    eye: torch.Tensor               # [K, K], one-hot latents
    disc_cols: torch.Tensor | None  # discriminator columns of the observation (None: all)
    nan: torch.Tensor
    zero: torch.Tensor


class Networks(nn.Module):
    """Everything the update trains, in one module: policy, twin critics and their Polyak
    targets, discriminator, log temperature. Calling it computes the SMERL losses
    (``smerl_losses``); agents/population.py stacks several members' and vmaps the call."""

    def __init__(self, policy_net: TanhGaussianPolicy, critic: EnsembleMLP,
                 discriminator: Discriminator, log_temperature: torch.Tensor):
        super().__init__()
        self.policy_net = policy_net
        self.critic = critic
        self.discriminator = discriminator
        self.target_critic = copy.deepcopy(critic).requires_grad_(False)
        self.log_temperature = nn.Parameter(log_temperature)

    def forward(self, batch: Batch, noise: torch.Tensor, coef: Mapping[str, Any],
                terms: UpdateTerms) -> tuple[torch.Tensor, torch.Tensor]:
        return smerl_losses(self, batch, noise, coef, terms)


def training_reward(nets: Networks, batch: Batch, coef: Mapping[str, Any], terms: UpdateTerms
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(reward, intrinsic, gate) ``[B]`` each, for a minibatch:

    reward = task_weight * r + gate * intrinsic

    with the diversity part's intrinsic reward computed now (DIAYN's: alpha (log q(z|s') -
    log p(z)) from the current discriminator, never stored) and weighed by the constraint
    (``parts.weigh``): gate is 1 for DIAYN and SAC+DIAYN, 1[episode complete and its own
    final task return >= threshold] for SMERL; the Lagrangian gate weighs latents instead.
    SAC and SAC-K have no intrinsic part (intrinsic and gate are NaN there, for the stats).
    """
    reward = coef["task_weight"] * batch.reward
    if terms.latent_task_weights:  # DOMiNO: the task reward's weight per latent
        reward = reward * coef["latent_task_weight"][batch.latent]
    if not terms.intrinsic:
        nan = terms.nan.expand_as(reward)
        return reward, nan, nan
    intrinsic = terms.diversity.intrinsic(nets, batch, coef, terms)
    intrinsic, gate = parts.weigh(intrinsic, batch, coef, terms)
    return reward + gate * intrinsic, intrinsic, gate


def smerl_losses(nets: Networks, batch: Batch, noise: torch.Tensor, coef: Mapping[str, Any],
                 terms: UpdateTerms) -> tuple[torch.Tensor, torch.Tensor]:
    """Steps 1-5 of the update on one minibatch: ``(total loss, statistics vector)``.

    Written for one agent; ``coef``'s numbers may be Python numbers (one agent) or 0-dim
    tensors (a population member under ``torch.func.vmap``). The detaches keep each loss's
    gradient on its own parameters, so one backward pass of the total gives every network
    its own loss's gradient.
    """
    d = terms.policy_dim
    z = batch.latent
    onehot = terms.eye[z]
    obs_z = torch.cat([batch.obs[:, :d], onehot], dim=1)            # policy input at s
    next_obs_z = torch.cat([batch.next_obs[:, :d], onehot], dim=1)  # policy input at s'
    log_temperature = nets.log_temperature           # [] or, one per latent, [K]
    if terms.latent_temperature:
        log_temperature = log_temperature[z]          # [B]: each transition its latent's
    temperature = log_temperature.detach().exp()
    autocast = functools.partial(parts.autocast, terms, obs_z.device)

    # 1. Reward: task part + gated intrinsic part (see training_reward).
    reward, intrinsic, gate = training_reward(nets, batch, coef, terms)

    # 2. The diversity part's own loss: DIAYN's cross-entropy of q(z|s_t) on every stored
    #    transition (no gate).
    disc_loss = disc_acc = terms.zero
    if terms.train_diversity:
        disc_loss, disc_acc = terms.diversity.loss(nets, batch, terms)

    # 3. Twin critics: soft TD(0) error against the target critics; truncation bootstraps
    #    (discount 1), termination does not (discount 0).
    with torch.no_grad(), autocast():
        next_action, next_log_prob = nets.policy_net.sample(next_obs_z, noise[1])
        q_next = nets.target_critic(torch.cat([next_obs_z, next_action], 1)).float()
        soft_v_next = q_next.min(0).values.squeeze(-1) - temperature * next_log_prob
        target = reward + terms.gamma * batch.discount * soft_v_next
    with autocast():
        q = nets.critic(torch.cat([obs_z, batch.action], 1)).float().squeeze(-1)  # [2, B]
    critic_loss = (q - target).square().mean(1).sum()

    # 4. Policy: reparameterised actions through the critics with detached weights (the
    #    gradient reaches the policy only).
    with autocast():
        action, log_prob = nets.policy_net.sample(obs_z, noise[0])
        q_pi = nets.critic(torch.cat([obs_z, action], 1), detach_params=True).float()
    actor_loss = (temperature * log_prob - q_pi.min(0).values.squeeze(-1)).mean()

    # 5. Temperature: keep the policy's entropy near the target -|A|.
    log_prob = log_prob.detach()
    temperature_loss = -(log_temperature * (log_prob + coef["target_entropy"])).mean()

    total = disc_loss + critic_loss + actor_loss + temperature_loss
    if not terms.train_diversity:
        disc_loss = disc_acc = terms.nan
    stats = torch.stack([
        critic_loss.detach(), actor_loss.detach(), temperature_loss.detach(),
        temperature.mean() if terms.latent_temperature else temperature,
        -log_prob.mean(), disc_loss.detach(), disc_acc, q.detach().mean(),
        reward.mean(), intrinsic.mean(), gate.mean()]).float()
    return total, stats


class LatentPolicy:
    """An actor pinned to one latent (Acme convention; ``observe*`` and ``update`` are no-ops)."""

    def __init__(self, agent: DiversityAgent, latent: int, deterministic: bool):
        if not 0 <= int(latent) < agent.num_latents:
            raise ValueError(f"latent must be in [0, {agent.num_latents}), got {latent}")
        self._agent = agent
        self.latent = int(latent)
        self.deterministic = bool(deterministic)
        self._latents = np.array([self.latent], dtype=np.int64)

    def observe_first(self, timestep: dm_env.TimeStep) -> None:
        pass

    def observe(self, action: np.ndarray, next_timestep: dm_env.TimeStep) -> None:
        pass

    def update(self, wait: bool = False) -> None:
        return None

    def select_action(self, observation) -> np.ndarray:
        flat = self._agent.flatten(observation)[None]
        return self._agent.act(flat, self._latents, deterministic=self.deterministic)[0]


def mlp_parameters(in_dim: int, hidden_sizes, out_dim: int) -> int:
    """Weights and biases of a ``smerl_dmc.networks.mlp(in_dim, hidden_sizes, out_dim)``."""
    dims = [int(in_dim), *map(int, hidden_sizes), int(out_dim)]
    return sum(i * o + o for i, o in zip(dims[:-1], dims[1:], strict=False))


def memory_estimate(observation_spec, action_spec, config: DiversityConfig) -> dict[str, int]:
    """Bytes a ``DiversityAgent(observation_spec, action_spec, config)`` allocates, by part, from
    the shapes alone (nothing is built): ``replay`` (its preallocated buffer,
    ``config.buffer_capacity()`` transitions), ``checkpoint`` (the copy of the buffer's filled
    part each training checkpoint takes, at most the whole buffer), ``networks`` (policy, twin
    critics and discriminator with their gradients and two Adam moments, the target critics)
    and ``activations`` (a rough bound on one update's forward and backward passes)."""
    _, _, obs_size, policy_dim, disc_cols, _ = observations.layout(
        observation_spec, config.observation_keys, config.discriminator_keys)
    a = int(np.prod(action_spec.shape, dtype=np.int64))
    k = int(config.num_latents)
    hidden = tuple(config.hidden_sizes)
    disc_hidden = tuple(config.discriminator_hidden_sizes or hidden)
    trained = (mlp_parameters(policy_dim + k, hidden, 2 * a)
               + 2 * mlp_parameters(policy_dim + k + a, hidden, 1)
               + mlp_parameters(len(disc_cols), disc_hidden, k) + k)
    target = 2 * mlp_parameters(policy_dim + k + a, hidden, 1)
    replay = ReplayBuffer.nbytes_for(config.buffer_capacity(), obs_size, a)
    rows = int(config.buffer_capacity())
    return {
        "replay": replay,
        "checkpoint": rows * (4 * (2 * obs_size + a + 2) + 8 + 8) + rows * (8 + 1 + 8),
        # float32 parameter, gradient and Adam's two moments; the target critics: parameters
        "networks": 4 * (4 * trained + target),
        # each update: the policy, four critic passes of two members and the discriminator,
        # forward and backward, over one minibatch
        "activations": 4 * int(config.batch_size) * 16 * (sum(hidden) + sum(disc_hidden)),
    }


class DiversityAgent:
    """Latent-conditioned SAC with a discriminator q(z|s) and a per-trajectory reward gate."""

    stat_keys = STAT_KEYS  # keys of update()'s dict

    def __init__(self, observation_spec, action_spec: specs.BoundedArray,
                 config: DiversityConfig, seed: int):
        if not isinstance(config, DiversityConfig):
            raise TypeError(f"config must be a DiversityConfig, got {type(config).__name__}")
        if not isinstance(action_spec, specs.BoundedArray):
            raise ValueError("DiversityAgent needs a dm_env BoundedArray action spec")
        cfg = self.config = config
        self.seed = int(seed)
        self.device = cfg.resolved_device()
        if cfg.num_threads and self.device.type == "cpu":
            torch.set_num_threads(cfg.num_threads)
        # the method's two parts (agents/parts.py; raises for a gate without r_sac/threshold)
        self.diversity, self.constraint = parts.parts_for(cfg)

        # ---- observation / action layout --------------------------------------------------
        (self._keys, self._key_sizes, self.observation_size, self._policy_dim, disc_cols,
         self._dict_obs) = observations.layout(observation_spec, cfg.observation_keys,
                                       cfg.discriminator_keys)
        self._disc_all = (len(disc_cols) == self.observation_size
                          and np.array_equal(disc_cols, np.arange(self.observation_size)))
        self._disc_cols = torch.as_tensor(disc_cols, device=self.device)
        self._action_spec = action_spec
        self.action_size = int(np.prod(action_spec.shape, dtype=np.int64))
        low = np.broadcast_to(action_spec.minimum, action_spec.shape).astype(np.float64).ravel()
        high = np.broadcast_to(action_spec.maximum, action_spec.shape).astype(np.float64).ravel()
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
            raise ValueError("the action spec must have finite bounds with maximum > minimum")
        self._action_scale = (high - low) / 2.0
        self._action_offset = (high + low) / 2.0
        k, d, a = cfg.num_latents, self._policy_dim, self.action_size
        self._log_k = math.log(k)
        self._target_entropy = (-float(a) if cfg.target_entropy is None
                                else float(cfg.target_entropy))

        # ---- networks (initialised from the seed, on the CPU, then moved) -----------------
        disc_hidden = cfg.discriminator_hidden_sizes or cfg.hidden_sizes
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.policy_net = TanhGaussianPolicy(d + k, a, cfg.hidden_sizes,
                                                 cfg.log_std_min, cfg.log_std_max)
            self.critic = EnsembleMLP(2, d + k + a, cfg.hidden_sizes, 1)
            self.discriminator = Discriminator(len(disc_cols), k, disc_hidden)
        self.policy_net.to(self.device)
        self.critic.to(self.device)
        self.discriminator.to(self.device)
        log_t = torch.tensor(math.log(cfg.init_temperature), device=self.device)
        if cfg.latent_temperature:
            log_t = log_t.repeat(k)
        self.nets = Networks(self.policy_net, self.critic, self.discriminator, log_t)
        self.target_critic = self.nets.target_critic
        self.log_temperature = self.nets.log_temperature
        self._optimizer = None  # built on first use (``optimizer``)
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.target_critic.parameters())
        self._eye = torch.eye(k, device=self.device)
        self._episode_diversity = k > 1  # the diversity part sees each episode's end
        # What the update computes (static) and the numbers it weighs its terms with.
        self.terms = UpdateTerms(
            policy_dim=d, diversity=self.diversity,
            train_diversity=k > 1 and type(self.diversity).loss is not parts.Diversity.loss,
            intrinsic=self.constraint.rewarded,
            latent_weights=self.constraint.weights_latents,
            latent_task_weights=self.constraint.weights_task,
            latent_temperature=cfg.latent_temperature, gamma=cfg.gamma, bf16=cfg.bf16,
            eye=self._eye,
            disc_cols=None if self._disc_all else self._disc_cols,
            nan=torch.tensor(float("nan"), device=self.device),
            zero=torch.zeros((), device=self.device))
        # What changes during training (multipliers, R*, successor features), the parts'
        # states, and the coefficients the update reads, made from them.
        self.diversity_state = self.diversity.init_state(k, len(disc_cols))
        self.constraint_state = self.constraint.init_state()
        self.coefficients_version = 0  # bumped at every change (a population re-reads them)
        self.refresh_coefficients()
        # update()'s keys that are numbers whenever learning runs (a NaN there is divergence;
        # the others are NaN by design for some methods): smerl_dmc.loop checks them.
        self.finite_stat_keys = tuple(
            key for key in STAT_KEYS
            if (key not in ("discriminator_loss", "discriminator_accuracy")
                or self.terms.train_diversity)
            and (key not in ("intrinsic_mean", "gate_fraction") or self.terms.intrinsic))

        # ---- randomness: every source seeded from `seed`, none global ----------------------
        self._gen = torch.Generator(device=self.device)          # actions, minibatches, noise
        self._gen.manual_seed(self.seed)
        self._latent_gen = torch.Generator()                      # z at each episode start
        self._latent_gen.manual_seed(self.seed + 1)
        self._eval_gen = torch.Generator(device=self.device)     # stochastic act()
        self._eval_gen.manual_seed(self.seed + 2)

        # ---- replay and per-step scratch ----------------------------------------------------
        self.buffer = ReplayBuffer(cfg.buffer_capacity(), self.observation_size, a,
                                   max_episodes=cfg.buffer_episodes, device=self.device)
        self._act_in = np.zeros((1, d + k), dtype=np.float32)    # [obs | onehot(z)] for acting
        self._act_in_t = torch.from_numpy(self._act_in)

        # ---- counters and the running episode ------------------------------------------------
        self.env_steps = 0
        self.num_updates = 0
        self.num_episodes = 0
        self._latent = 0
        self._obs: np.ndarray | None = None      # flattened current observation
        self._obs_source = None                  # the observation object it came from
        self._episode_length = 0
        self.last_episode: dict[str, Any] | None = None

    # =========================================================================== properties
    @property
    def optimizer(self) -> torch.optim.Adam:
        """One fused Adam over every trained tensor (all share lr 3e-4; Adam is per-element, so
        this is the same as one optimiser per network, minus the per-call overhead). Built on
        first use: an agent loaded only to act (evaluation, recording) never builds one, and
        so never imports torch's compiler stack, which an optimiser's construction does
        (about 4 s per process here)."""
        if self._optimizer is None:
            self._optimizer = torch.optim.Adam(
                [*self.policy_net.parameters(), *self.critic.parameters(),
                 *self.discriminator.parameters(), self.log_temperature],
                lr=self.config.learning_rate, fused=True)
        return self._optimizer

    @property
    def num_latents(self) -> int:
        return self.config.num_latents

    @property
    def latent(self) -> int:
        """The running episode's latent."""
        return self._latent

    @property
    def threshold(self) -> float | None:
        """The gate's return threshold (None when there is no gate)."""
        return self.constraint.threshold(self.constraint_state)

    @threshold.setter
    def threshold(self, value: float) -> None:
        """Moves the gate's threshold (a gated method's only)."""
        if "threshold" not in self.constraint_state:
            raise ValueError(f"{self.config.method} has no gate threshold to set")
        self.constraint_state = {**self.constraint_state, "threshold": float(value)}
        self.refresh_coefficients()

    @property
    def multipliers(self) -> list[float]:
        """The Lagrangian gate's multiplier per latent (0 for a constraint without them)."""
        return list(self.constraint_state.get("multipliers", [0.0] * self.num_latents))

    @multipliers.setter
    def multipliers(self, values) -> None:
        if "multipliers" not in self.constraint_state:
            raise ValueError(f"{self.config.method} has no Lagrange multipliers to set")
        self.constraint_state = {**self.constraint_state,
                                 "multipliers": [float(v) for v in values]}
        self.refresh_coefficients()

    @property
    def r_star(self) -> float | None:
        """R* measured online by latent 0 (None without online R*, or before it has one)."""
        return self.constraint_state.get("r_star")

    def refresh_coefficients(self) -> None:
        """The numbers the update weighs its terms with, from the config and the parts'
        states (a population re-reads them when ``coefficients_version`` moves)."""
        self.coefficients = {
            "task_weight": self.config.task_weight, "alpha": self.config.alpha,
            "log_k": self._log_k, "target_entropy": self._target_entropy,
            **self.diversity.coefficients(self.diversity_state, self.device),
            **self.constraint.coefficients(self.constraint_state, self.device)}
        self.coefficients_version += 1

    # =========================================================================== observations
    def flatten(self, observation) -> np.ndarray:
        """Concatenate the used observation keys (policy keys first) into float32 ``[D]``."""
        return observations.flatten(observation, self._keys, self._key_sizes,
                                    self.observation_size, self._dict_obs)

    def _to_env_action(self, action: np.ndarray) -> np.ndarray:
        out = action.astype(np.float64) * self._action_scale + self._action_offset
        return out.reshape((-1, *self._action_spec.shape)).astype(self._action_spec.dtype)

    def _to_policy_action(self, action) -> np.ndarray:
        a = (np.asarray(action, dtype=np.float64).reshape(-1) - self._action_offset)
        return np.clip(a / self._action_scale, -1.0, 1.0)

    def _disc_input(self, obs: torch.Tensor) -> torch.Tensor:
        return obs if self._disc_all else obs.index_select(-1, self._disc_cols)

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.config.bf16)

    # =========================================================================== acting (Acme)
    def observe_first(self, timestep: dm_env.TimeStep) -> None:
        """Start an episode: draw z ~ U{0..K-1} and keep it until the episode ends."""
        if self.buffer.running_length:  # the previous episode was cut short by the caller
            self._finish_episode(terminated=False)
        self._latent = int(torch.randint(self.num_latents, (1,), generator=self._latent_gen))
        self._act_in[0, self._policy_dim:] = 0.0
        self._act_in[0, self._policy_dim + self._latent] = 1.0
        self._obs = self.flatten(timestep.observation)
        self._obs_source = timestep.observation
        self._episode_length = 0

    def select_action(self, observation) -> np.ndarray:
        """A stochastic action from pi(.|s, z) for the running episode's z."""
        flat = self._obs if observation is self._obs_source else self.flatten(observation)
        self._act_in[0, :self._policy_dim] = flat[:self._policy_dim]
        with torch.inference_mode():
            x = self._act_in_t.to(self.device, non_blocking=True)
            mean, log_std = self.policy_net(x)
            noise = torch.randn(mean.shape, generator=self._gen, device=self.device)
            action = torch.tanh(mean + log_std.exp() * noise)
        return self._to_env_action(action.cpu().numpy())[0]

    def observe(self, action: np.ndarray, next_timestep: dm_env.TimeStep) -> None:
        """Store (s, a, r, s', discount, z); at the episode's last step, close the episode."""
        if self._obs is None:
            raise RuntimeError("observe() before observe_first()")
        next_obs = self.flatten(next_timestep.observation)
        discount = 1.0 if next_timestep.discount is None else float(next_timestep.discount)
        reward = 0.0 if next_timestep.reward is None else float(next_timestep.reward)
        self.buffer.add(self._obs, self._to_policy_action(action), reward, discount, next_obs,
                        self._latent)
        self._obs, self._obs_source = next_obs, next_timestep.observation
        self._episode_length += 1
        self.env_steps += 1
        if next_timestep.last():
            self._finish_episode(terminated=discount == 0.0)

    def _finish_episode(self, terminated: bool) -> None:
        length = self.buffer.running_length
        idx = self.buffer.running_indices()
        task_return = self.buffer.end_episode()
        summary: dict[str, Any] = {
            "latent": self._latent, "episode_length": length, "task_return": task_return,
            "terminated": bool(terminated), "gate_open": self.gate_open(task_return),
            "intrinsic_return": float("nan"), "episode_discriminator_accuracy": float("nan"),
        }
        states = (self.diversity_state, self.constraint_state)
        if self._episode_diversity and len(idx):  # the diversity part's episode summary
            with torch.no_grad(), self._autocast():
                self.diversity_state, fields = self.diversity.end_episode(
                    self.nets, self.buffer.next_observations(idx), self._latent,
                    self.coefficients, self.terms, self.diversity_state)
            summary.update(fields)
        if self.config.latent_temperature:  # the episode's latent's own coefficient
            summary["latent_temperature"] = float(self.log_temperature.detach()[self._latent]
                                                  .exp())
        self.num_episodes += 1
        # the constraint's episode: a multiplier's dual step, R* (SMERL's gate has none)
        self.constraint_state, fields = self.constraint.end_episode(
            self.constraint_state, self._latent, task_return)
        summary.update(fields)
        if self.diversity_state is not states[0] or self.constraint_state is not states[1]:
            self.refresh_coefficients()
        self.last_episode = summary

    def gate_open(self, task_return: float) -> bool:
        """Whether an episode with this task return gets the intrinsic reward."""
        return self.constraint.gate_open(self.constraint_state, task_return)

    # =========================================================================== learning
    def update(self, wait: bool = False) -> dict[str, float] | None:
        """``updates_per_step`` gradient steps once ``learning_starts`` transitions are stored.

        Returns the last step's statistics (``STAT_KEYS``) as floats, or None before learning.
        """
        if self.buffer.num_sampleable < max(self.config.learning_starts, 1):
            return None
        cfg = self.config
        for _ in range(cfg.updates_per_step):
            batch = self.buffer.sample(cfg.batch_size, self._gen)
            noise = torch.randn((2, cfg.batch_size, self.action_size), generator=self._gen,
                                device=self.device)
            stats = self.sgd_step(batch, noise)
            self.num_updates += 1
        return dict(zip(STAT_KEYS, stats.tolist(), strict=True))

    def training_reward(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(reward, intrinsic, gate) ``[B]`` each, for a minibatch (``training_reward``)."""
        return training_reward(self.nets, batch, self.coefficients, self.terms)

    def sgd_step(self, batch: Batch, noise: torch.Tensor) -> torch.Tensor:
        """One SMERL gradient step on a minibatch; ``noise[0]`` / ``noise[1]`` reparameterise
        the policy's actions at s / s'. Returns the statistics vector (``STAT_KEYS``).

        The losses (``smerl_losses``, steps 1-5) are all computed from the same (pre-step)
        parameters and minimised by one backward pass and one Adam step: the detaches there
        keep each loss's gradient on its own parameters, so this equals four separate Adam
        steps taken simultaneously.
        """
        # 1-5. The losses of the discriminator, the critics, the policy and the temperature.
        total, stats = self.nets(batch, noise, self.coefficients, self.terms)
        # 6. One backward pass and one (fused) Adam step for all of them; then Polyak targets.
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._critic_params, self.config.tau)
        return stats

    # =========================================================================== evaluation
    def policy(self, latent: int, deterministic: bool = True) -> LatentPolicy:
        """An actor pinned to ``latent`` (mean action tanh(mu) when deterministic)."""
        return LatentPolicy(self, latent, deterministic)

    def _latent_input(self, observations, latents) -> tuple[torch.Tensor, torch.Tensor]:
        obs = torch.as_tensor(np.asarray(observations, dtype=np.float32), device=self.device)
        if obs.dim() != 2 or obs.shape[1] != self.observation_size:
            raise ValueError(f"observations must be [N, {self.observation_size}] (flatten()'s "
                             f"output stacked), got {tuple(obs.shape)}")
        z = torch.as_tensor(np.asarray(latents, dtype=np.int64), device=self.device).reshape(-1)
        if z.shape[0] != obs.shape[0]:
            raise ValueError(f"{obs.shape[0]} observations but {z.shape[0]} latents")
        if len(z) and (int(z.min()) < 0 or int(z.max()) >= self.num_latents):
            raise ValueError(f"latents must be in [0, {self.num_latents})")
        return obs, z

    def act(self, observations: np.ndarray, latents: np.ndarray,
            deterministic: bool = True) -> np.ndarray:
        """Batched actions ``[N, *action_shape]`` for flattened observations ``[N, D]``."""
        obs, z = self._latent_input(observations, latents)
        with torch.inference_mode():
            x = torch.cat([obs[:, :self._policy_dim], self._eye[z]], dim=1)
            if deterministic:
                action = self.policy_net.mode(x)
            else:
                noise = torch.randn((len(z), self.action_size), generator=self._eval_gen,
                                    device=self.device)
                action, _ = self.policy_net.sample(x, noise)
        return self._to_env_action(action.cpu().numpy())

    def discriminator_log_prob(self, observations: np.ndarray, latents: np.ndarray) -> np.ndarray:
        """log q(z|s) ``[N]`` for flattened observations ``[N, D]``."""
        obs, z = self._latent_input(observations, latents)
        with torch.inference_mode():
            log_q = self.discriminator.log_prob(self._disc_input(obs), z)
        return log_q.double().cpu().numpy()

    def intrinsic_reward(self, next_observations: np.ndarray, latents: np.ndarray) -> np.ndarray:
        """alpha (log q(z|s') - log p(z)) ``[N]`` (before the gate)."""
        return self.config.alpha * (self.discriminator_log_prob(next_observations, latents)
                                    + self._log_k)

    # =========================================================================== checkpoints
    def state_dict(self) -> dict[str, Any]:
        """The whole training state (CPU tensors and plain values only)."""
        return {
            "kind": "DiversityAgent",
            "config": self.config.to_dict(),
            "seed": self.seed,
            "observation_size": self.observation_size,
            "action_size": self.action_size,
            "policy": self.policy_net.state_dict(),
            "critic": self.critic.state_dict(),
            "target_critic": self.target_critic.state_dict(),
            "discriminator": self.discriminator.state_dict(),
            "log_temperature": self.log_temperature.detach().cpu().clone(),
            "optimizer": self.optimizer.state_dict(),
            "replay": self.buffer.state_dict(),
            "rng": {"train": self._gen.get_state(), "latent": self._latent_gen.get_state(),
                    "eval": self._eval_gen.get_state()},
            "counters": {"env_steps": self.env_steps, "num_updates": self.num_updates,
                         "num_episodes": self.num_episodes},
            "constraint": copy.deepcopy(self.constraint_state),
            "diversity": copy.deepcopy(self.diversity_state),
            "episode": {"latent": self._latent, "length": self._episode_length,
                        "obs": None if self._obs is None else torch.from_numpy(self._obs.copy()),
                        "last_episode": self.last_episode},
        }

    def policy_state_dict(self) -> dict[str, Any]:
        """The trained networks evaluation needs (policy, discriminator), nothing else."""
        return {"kind": "DiversityPolicy", "config": self.config.to_dict(),
                "observation_size": self.observation_size, "action_size": self.action_size,
                "policy": self.policy_net.state_dict(),
                "discriminator": self.discriminator.state_dict()}

    def load_policy_state_dict(self, state: Mapping[str, Any]) -> None:
        if not isinstance(state, Mapping) or state.get("kind") != "DiversityPolicy":
            raise CheckpointError("the file does not hold a trained DiversityAgent policy")
        self._check_compatible(state)
        try:
            self.policy_net.load_state_dict(state["policy"])
            self.discriminator.load_state_dict(state["discriminator"])
        except (RuntimeError, KeyError) as err:
            raise CheckpointError(f"the policy does not fit this agent: {err}") from None

    def _check_compatible(self, state: Mapping[str, Any]) -> None:
        saved = state["config"]
        mine = self.config.to_dict()
        # (a field the checkpoint's config lacks was written before it existed: its default)
        defaults = DiversityConfig().to_dict()
        diff = [f"{k}: checkpoint {saved.get(k, defaults[k])!r} vs agent {mine[k]!r}"
                for k in _STRUCTURAL if saved.get(k, defaults[k]) != mine[k]]
        for key, value in (("observation_size", self.observation_size),
                           ("action_size", self.action_size)):
            if state[key] != value:
                diff.append(f"{key}: checkpoint {state[key]} vs agent {value}")
        if diff:
            raise CheckpointError("the checkpoint was written for a different agent ("
                                  + "; ".join(diff) + ")")

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if not isinstance(state, Mapping) or state.get("kind") != "DiversityAgent":
            raise CheckpointError("the checkpoint does not hold a DiversityAgent state")
        self._check_compatible(state)
        try:
            self.policy_net.load_state_dict(state["policy"])
            self.critic.load_state_dict(state["critic"])
            self.target_critic.load_state_dict(state["target_critic"])
            self.discriminator.load_state_dict(state["discriminator"])
            with torch.no_grad():
                self.log_temperature.copy_(state["log_temperature"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.buffer.load_state_dict(state["replay"])
        except (RuntimeError, ValueError, KeyError) as err:
            raise CheckpointError(f"the checkpoint does not fit this agent: {err}") from None
        self._gen.set_state(state["rng"]["train"])
        self._latent_gen.set_state(state["rng"]["latent"])
        self._eval_gen.set_state(state["rng"]["eval"])
        # the parts' states (a state written before the parts holds every constraint's keys)
        self.constraint_state = _restore(self.constraint_state, state.get("constraint"))
        self.diversity_state = _restore(self.diversity_state, state.get("diversity"))
        self.refresh_coefficients()
        counters = state["counters"]
        self.env_steps = int(counters["env_steps"])
        self.num_updates = int(counters["num_updates"])
        self.num_episodes = int(counters["num_episodes"])
        episode = state["episode"]
        self._latent = int(episode["latent"])
        self._episode_length = int(episode["length"])
        self._obs = None if episode["obs"] is None else episode["obs"].numpy().copy()
        self._obs_source = None
        self.last_episode = episode["last_episode"]
        self._act_in[0, self._policy_dim:] = 0.0
        self._act_in[0, self._policy_dim + self._latent] = 1.0


def _restore(fresh: dict, saved: Mapping[str, Any] | None) -> dict:
    """A part's state from a checkpoint: the saved values of the keys a fresh state has."""
    if saved is None:
        return fresh
    missing = [key for key in fresh if key not in saved]
    if missing:
        raise CheckpointError("the checkpoint's constraint or diversity state lacks "
                              + ", ".join(missing))
    return {key: copy.deepcopy(saved[key]) for key in fresh}
