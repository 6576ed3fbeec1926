"""RARL (Pinto et al. 2017): a TRPO protagonist trained against a TRPO adversary that pushes it.

Two players act in every environment step, each with its own Gaussian policy and value function
(agents/trpo.py):

- the **protagonist** chooses the robot's action (returned by ``select_action``) and is rewarded
  with the task reward r;
- the **adversary** chooses bounded 2D forces on the robot's torso and feet; its action reaches
  physics only through the environment's adversary hook (``env.adversary``, tasks/adversary.py:
  ``select_action`` calls ``env.adversary.set_action(...)`` for the step about to be taken). Its
  reward is −r.

Training alternates, as in the paper and the authors' code: ``protagonist_iterations`` TRPO
iterations of the protagonist against the frozen adversary, then ``adversary_iterations`` of the
adversary against the frozen protagonist, and so on. A TRPO iteration uses one on-policy batch of
``batch_size`` environment steps collected with both current (stochastic) policies; ``update()``
is called once per environment step (smerl_dmc.loop.EnvironmentLoop) and returns None until the
batch is full, then performs the update of whichever player's phase it is and starts a new batch
(a batch may end mid-episode: GAE bootstraps from the value of the cut state).

``adversary_iterations = 0`` disables the adversary (no force, no sampling): plain TRPO.

Evaluation sees the protagonist only: ``act`` / ``policy`` / ``policy_state_dict`` (one latent,
``num_latents == 1``); evaluation environments are built without the adversary hook.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import dm_env
import numpy as np
import torch
from dm_env import specs

from agents.diversity import LatentPolicy
from agents.trpo import TRPO_STAT_KEYS, Rollout, TrpoConfig, TrpoLearner
from smerl_dmc import fields, observations
from smerl_dmc.checkpoint import CheckpointError

PLAYERS = ("protagonist", "adversary")
#: keys of update()'s dicts: the updating player's TRPO statistics (the other player's are NaN
#: in an episode's means) and the iteration counter
STAT_KEYS = tuple(f"{p}_{k}" for p in PLAYERS for k in TRPO_STAT_KEYS) + ("iteration",)

# Config fields that fix network and buffer shapes: a checkpoint must agree on them.
_STRUCTURAL = ("hidden_sizes", "value_hidden_sizes", "observation_keys", "batch_size")


@dataclasses.dataclass
class RarlConfig:
    """Hyper-parameters of ``agents.RarlAgent`` (per-task values: ``rarl_config``)."""

    method: str = "rarl"
    task: str | None = None               # the preset's task (informative)
    # --- alternation (Pinto et al. 2017: N_iter protagonist, then N_iter adversary) --------
    protagonist_iterations: int = 1       # TRPO iterations of the protagonist per cycle
    adversary_iterations: int = 1         # then of the adversary; 0: no adversary (plain TRPO)
    adversary_bound: float = 5.0          # N per body and axis (the env's adversary hook bound)
    # --- TRPO (both players) -----------------------------------------------------------------
    batch_size: int = 4000                # environment steps per TRPO iteration
    max_kl: float = 0.01                  # trust region δ
    gamma: float = 0.99
    gae_lambda: float = 0.97
    hidden_sizes: tuple[int, ...] = (100, 100, 100)   # tanh MLP of the policy mean
    value_hidden_sizes: tuple[int, ...] | None = None  # None: same as hidden_sizes
    init_log_std: float = 0.0             # initial log σ of both Gaussian policies
    cg_iters: int = 10
    cg_damping: float = 0.1
    backtrack_ratio: float = 0.8
    max_backtracks: int = 15
    value_learning_rate: float = 1e-3
    value_epochs: int = 10
    value_batch_size: int = 128
    normalize_advantages: bool = True
    # --- environment / observations / compute -------------------------------------------------
    max_episode_steps: int = 1000         # informative (the environment ends episodes)
    observation_keys: tuple[str, ...] | None = None   # both players' input; None: all keys
    num_threads: int = 1                  # torch.set_num_threads; 0 leaves torch's default

    def __post_init__(self) -> None:
        for name in ("hidden_sizes", "value_hidden_sizes", "observation_keys"):
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, (value,) if isinstance(value, str) else tuple(value))
        if self.method != "rarl":
            raise ValueError(f"RarlConfig.method must be 'rarl', got {self.method!r}")
        # every field holds the kind of value its annotation names (smerl_dmc/fields.py)
        wrong = [f"{name}={getattr(self, name)!r} ({why})"
                 for name, kind in fields.kinds(RarlConfig).items()
                 if (why := fields.problem(getattr(self, name), kind)) is not None]
        if wrong:
            raise ValueError("invalid RarlConfig values: " + ", ".join(wrong))
        for name in ("hidden_sizes", "value_hidden_sizes"):  # (numpy integers become ints)
            if getattr(self, name) is not None:
                setattr(self, name, tuple(int(v) for v in getattr(self, name)))
        checks = {
            "protagonist_iterations": self.protagonist_iterations >= 1,
            "adversary_iterations": self.adversary_iterations >= 0,
            "adversary_bound": self.adversary_bound >= 0,
            "batch_size": self.batch_size >= 2,
            "max_kl": self.max_kl > 0,
            "gamma": 0.0 <= self.gamma <= 1.0,
            "gae_lambda": 0.0 <= self.gae_lambda <= 1.0,
            "hidden_sizes": all(h >= 1 for h in self.hidden_sizes),
            "value_hidden_sizes": all(h >= 1 for h in self.value_hidden_sizes or ()),
            "cg_iters": self.cg_iters >= 1,
            "cg_damping": self.cg_damping >= 0,
            "backtrack_ratio": 0.0 < self.backtrack_ratio < 1.0,
            "max_backtracks": self.max_backtracks >= 1,
            "value_learning_rate": self.value_learning_rate > 0,
            "value_epochs": self.value_epochs >= 0,
            "value_batch_size": self.value_batch_size >= 1,
            "max_episode_steps": self.max_episode_steps >= 1,
            "num_threads": self.num_threads >= 0,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError("invalid RarlConfig values: "
                             + ", ".join(f"{n}={getattr(self, n)!r}" for n in bad))

    def trpo_config(self) -> TrpoConfig:
        return TrpoConfig(
            max_kl=self.max_kl, gamma=self.gamma, gae_lambda=self.gae_lambda,
            cg_iters=self.cg_iters, cg_damping=self.cg_damping,
            backtrack_ratio=self.backtrack_ratio, max_backtracks=self.max_backtracks,
            value_learning_rate=self.value_learning_rate, value_epochs=self.value_epochs,
            value_batch_size=self.value_batch_size,
            normalize_advantages=self.normalize_advantages)

    @property
    def adversary_enabled(self) -> bool:
        return self.adversary_iterations > 0

    def player(self, iteration: int) -> str:
        """Whose TRPO iteration number ``iteration`` (0-based) is."""
        cycle = self.protagonist_iterations + self.adversary_iterations
        return PLAYERS[0] if iteration % cycle < self.protagonist_iterations else PLAYERS[1]

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> RarlConfig:
        _check_fields(values)
        return cls(**dict(values))


def _check_fields(values: Mapping[str, Any]) -> None:
    valid = [f.name for f in dataclasses.fields(RarlConfig)]
    unknown = [k for k in values if k not in valid]
    if unknown:
        raise ValueError(f"unknown RarlConfig field(s) {', '.join(map(repr, unknown))}; "
                         f"valid fields: {', '.join(valid)}")


def rarl_config(task: str | None, *, adversary_bound: float, max_episode_steps: int,
                **overrides: Any) -> RarlConfig:
    """The RARL preset for an environment whose adversary hook has ``adversary_bound`` (N) and
    whose episodes last ``max_episode_steps``, with ``overrides`` applied (a task's own values,
    e.g. nav2d's batch size, come from its protocol row in launchers/configs.py, which also
    passes the robot's bound and the task's episode length; docs/rarl.md)."""
    _check_fields(overrides)
    return RarlConfig(**{"task": task, "adversary_bound": adversary_bound,
                         "max_episode_steps": max_episode_steps, **overrides})


def memory_estimate(observation_spec, action_spec, config: RarlConfig) -> dict[str, int]:
    """A rough bound on the bytes a ``RarlAgent`` allocates, by part, from the shapes alone:
    ``batch`` (the on-policy batch and the rollout copies TRPO makes of it), ``networks`` (both
    players' policy and value networks with their gradients and optimiser state) and
    ``activations`` (TRPO's full-batch passes). The adversary's action size is taken as the
    protagonist's (its hook is not known before the environment gets it)."""
    from agents.diversity import mlp_parameters
    from smerl_dmc import observations

    _, _, obs, _, _, _ = observations.layout(observation_spec, config.observation_keys)
    a = int(np.prod(action_spec.shape, dtype=np.int64))
    hidden = tuple(config.hidden_sizes)
    value_hidden = tuple(config.value_hidden_sizes or hidden)
    params = 2 * (mlp_parameters(obs, hidden, a) + a + mlp_parameters(obs, value_hidden, 1))
    rows = int(config.batch_size)
    return {
        "batch": 3 * rows * (4 * (2 * obs + 2 * a) + 8 + 8 + 1),
        "networks": 4 * 6 * params,
        "activations": 4 * rows * 4 * (sum(hidden) + sum(value_hidden)),
    }


class _Batch:
    """The on-policy batch being collected: ``batch_size`` preallocated rows, ``n`` filled."""

    FIELDS = ("obs", "protagonist_action", "adversary_action", "reward", "discount", "next_obs",
              "end")

    def __init__(self, size: int, obs_dim: int, act_dim: int, adv_dim: int):
        self.size = size
        self.n = 0
        self.obs = np.zeros((size, obs_dim), np.float32)
        self.protagonist_action = np.zeros((size, act_dim), np.float32)
        self.adversary_action = np.zeros((size, adv_dim), np.float32)
        self.reward = np.zeros(size, np.float64)
        self.discount = np.zeros(size, np.float64)
        self.next_obs = np.zeros((size, obs_dim), np.float32)
        self.end = np.zeros(size, np.bool_)

    @property
    def full(self) -> bool:
        return self.n >= self.size

    def add(self, obs, pro_action, adv_action, reward, discount, next_obs, end) -> None:
        i = self.n
        self.obs[i] = obs
        self.protagonist_action[i] = pro_action
        if adv_action is not None:
            self.adversary_action[i] = adv_action
        self.reward[i] = reward
        self.discount[i] = discount
        self.next_obs[i] = next_obs
        self.end[i] = end
        self.n += 1

    def rollout(self, player: str) -> Rollout:
        n = self.n
        ends = self.end[:n].copy()
        ends[-1] = True  # the batch cuts the running episode here: bootstrap from V(s')
        sign = 1.0 if player == PLAYERS[0] else -1.0   # the adversary's reward is -r
        actions = self.protagonist_action if player == PLAYERS[0] else self.adversary_action
        return Rollout(obs=torch.from_numpy(self.obs[:n].copy()),
                       actions=torch.from_numpy(actions[:n].copy()),
                       rewards=torch.from_numpy(sign * self.reward[:n]),
                       discounts=torch.from_numpy(self.discount[:n].copy()),
                       next_obs=torch.from_numpy(self.next_obs[:n].copy()),
                       ends=torch.from_numpy(ends))

    def state_dict(self) -> dict:
        n = self.n
        return {"n": n, **{f: torch.from_numpy(getattr(self, f)[:n].copy()) for f in self.FIELDS}}

    def load_state_dict(self, state: Mapping) -> None:
        n = int(state["n"])
        if n > self.size:
            raise CheckpointError(f"the checkpoint's batch holds {n} steps, more than "
                                  f"batch_size={self.size}")
        for f in self.FIELDS:
            arr = getattr(self, f)
            arr[:] = 0
            arr[:n] = state[f].numpy()
        self.n = n


class RarlAgent:
    """The RARL protagonist and adversary (Acme actor API; see the module doc)."""

    stat_keys = STAT_KEYS

    def __init__(self, env, config: RarlConfig, seed: int):
        if not isinstance(config, RarlConfig):
            raise TypeError(f"config must be a RarlConfig, got {type(config).__name__}")
        action_spec = env.action_spec()
        if not isinstance(action_spec, specs.BoundedArray):
            raise ValueError("RarlAgent needs a dm_env BoundedArray action spec")
        cfg = self.config = config
        self.seed = int(seed)
        if cfg.num_threads:
            torch.set_num_threads(cfg.num_threads)

        # ---- the adversary hook of the training environment ------------------------------
        self._hook = None
        adv_dim = 0
        if cfg.adversary_enabled:
            hook = getattr(env, "adversary", None)
            if hook is None:
                raise ValueError(
                    "RARL trains against an adversary that pushes the robot: build the training "
                    "environment with tasks.load(..., adversary=<bound>) or call "
                    "tasks.attach_adversary(env, bound) (launchers.runs.make_agent does), or set "
                    "adversary_iterations=0 for plain TRPO")
            if abs(float(hook.bound) - float(cfg.adversary_bound)) > 1e-12:
                raise ValueError(f"the environment's adversary bound is {hook.bound} N but "
                                 f"RarlConfig.adversary_bound is {cfg.adversary_bound} N")
            self._hook = hook
            adv_dim = int(hook.action_size)
        self.adversary_action_size = adv_dim

        # ---- layout -------------------------------------------------------------------------
        (self._keys, self._key_sizes, self.observation_size, _, _,
         self._dict_obs) = observations.layout(env.observation_spec(), cfg.observation_keys)
        self._action_spec = action_spec
        self.action_size = int(np.prod(action_spec.shape, dtype=np.int64))
        self._low = np.broadcast_to(action_spec.minimum, action_spec.shape).astype(np.float64)
        self._high = np.broadcast_to(action_spec.maximum, action_spec.shape).astype(np.float64)
        if not (np.all(np.isfinite(self._low)) and np.all(np.isfinite(self._high))):
            raise ValueError("the action spec must have finite bounds")

        # ---- the two players (initialised from the seed) ------------------------------------
        trpo = cfg.trpo_config()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            gens = {p: torch.Generator() for p in PLAYERS}
            gens["protagonist"].manual_seed(self.seed + 10)
            gens["adversary"].manual_seed(self.seed + 11)
            self.protagonist = TrpoLearner(
                self.observation_size, self.action_size, cfg.hidden_sizes, trpo,
                value_hidden_sizes=cfg.value_hidden_sizes, init_log_std=cfg.init_log_std,
                generator=gens["protagonist"])
            self.adversary = (TrpoLearner(
                self.observation_size, adv_dim, cfg.hidden_sizes, trpo,
                value_hidden_sizes=cfg.value_hidden_sizes, init_log_std=cfg.init_log_std,
                generator=gens["adversary"]) if adv_dim else None)
        # action noise (protagonist, adversary) and stochastic act(): separate streams
        self._noise = {"protagonist": torch.Generator(), "adversary": torch.Generator()}
        self._noise["protagonist"].manual_seed(self.seed)
        self._noise["adversary"].manual_seed(self.seed + 1)
        self._eval_gen = torch.Generator()
        self._eval_gen.manual_seed(self.seed + 2)

        self._batch = _Batch(cfg.batch_size, self.observation_size, self.action_size,
                             max(adv_dim, 1))
        # ---- counters and the running episode -----------------------------------------------
        self.env_steps = 0
        self.iterations = 0                # TRPO iterations done (both players)
        self.player_iterations = {p: 0 for p in PLAYERS}
        self.num_episodes = 0
        self._obs: np.ndarray | None = None
        self._obs_source = None
        self._pending: tuple[np.ndarray, np.ndarray | None] | None = None
        self._episode = {"length": 0, "return": 0.0, "force": 0.0}
        self.last_episode: dict[str, Any] | None = None
        self.last_update: dict[str, float] | None = None

    # =========================================================================== properties
    @property
    def num_latents(self) -> int:
        return 1

    @property
    def latent(self) -> int:
        return 0

    @property
    def phase(self) -> str:
        """The player the batch being collected will train."""
        if not self.config.adversary_enabled:
            return PLAYERS[0]
        return self.config.player(self.iterations)

    @property
    def adversary_hook(self):
        return self._hook

    def flatten(self, observation) -> np.ndarray:
        """The used observation keys concatenated into float32 ``[D]``."""
        return observations.flatten(observation, self._keys, self._key_sizes,
                                    self.observation_size, self._dict_obs)

    def _to_env_action(self, action: np.ndarray) -> np.ndarray:
        a = np.clip(action.astype(np.float64).reshape((-1, *self._action_spec.shape)),
                    self._low, self._high)
        return a.astype(self._action_spec.dtype)

    # =========================================================================== acting (Acme)
    def observe_first(self, timestep: dm_env.TimeStep) -> None:
        b = self._batch
        if b.n and not b.end[b.n - 1]:
            b.end[b.n - 1] = True  # the previous episode was cut short by the caller
        self._obs = self.flatten(timestep.observation)
        self._obs_source = timestep.observation
        self._pending = None
        self._episode = {"length": 0, "return": 0.0, "force": 0.0}

    def select_action(self, observation) -> np.ndarray:
        """The protagonist's action; sets the adversary's forces of this step on the hook."""
        flat = self._obs if observation is self._obs_source else self.flatten(observation)
        with torch.inference_mode():
            x = torch.from_numpy(flat)[None]
            mean, log_std = self.protagonist.policy(x)
            noise = torch.randn(mean.shape, generator=self._noise["protagonist"])
            pro = (mean + log_std.exp() * noise)[0].numpy()
            adv = None
            if self.adversary is not None:
                mean, log_std = self.adversary.policy(x)
                noise = torch.randn(mean.shape, generator=self._noise["adversary"])
                adv = (mean + log_std.exp() * noise)[0].numpy()
        if adv is not None:
            self._hook.set_action(np.clip(adv.astype(np.float64), -1.0, 1.0))
        self._pending = (pro, adv)
        return self._to_env_action(pro)[0]

    def observe(self, action: np.ndarray, next_timestep: dm_env.TimeStep) -> None:
        """Stores the step of the running batch (the sampled actions of ``select_action``)."""
        del action  # the clipped action sent to the env; the batch keeps the sampled one
        if self._obs is None or self._pending is None:
            raise RuntimeError("observe() needs observe_first() and select_action() first")
        next_obs = self.flatten(next_timestep.observation)
        reward = 0.0 if next_timestep.reward is None else float(next_timestep.reward)
        discount = 1.0 if next_timestep.discount is None else float(next_timestep.discount)
        pro, adv = self._pending
        self._batch.add(self._obs, pro, adv, reward, discount, next_obs, next_timestep.last())
        self._pending = None
        self._obs, self._obs_source = next_obs, next_timestep.observation
        self.env_steps += 1
        ep = self._episode
        ep["length"] += 1
        ep["return"] += reward
        if self._hook is not None:
            ep["force"] += float(np.linalg.norm(self._hook.applied_force, axis=-1).mean())
        if next_timestep.last():
            self.num_episodes += 1
            self.last_episode = {
                "latent": 0, "episode_length": ep["length"], "task_return": ep["return"],
                "terminated": discount == 0.0, "phase": PLAYERS.index(self.phase),
                "iterations": self.iterations,
                "adversary_force": (ep["force"] / ep["length"] if self._hook is not None
                                    else float("nan")),
            }

    def update(self, wait: bool = False) -> dict[str, float] | None:
        """None until ``batch_size`` steps are stored; then the TRPO iteration of the phase's
        player on that batch (the other player is frozen), and a new batch begins."""
        del wait
        if not self._batch.full:
            return None
        player = self.phase
        learner = self.protagonist if player == PLAYERS[0] else self.adversary
        stats = learner.update(self._batch.rollout(player))
        self._batch.n = 0
        self.iterations += 1
        self.player_iterations[player] += 1
        out = {f"{player}_{k}": float(v) for k, v in stats.items()}
        out["iteration"] = float(self.iterations)
        self.last_update = out
        return out

    # =========================================================================== evaluation
    def policy(self, latent: int = 0, deterministic: bool = True) -> LatentPolicy:
        """The protagonist as an actor (mean action when deterministic); latent must be 0."""
        return LatentPolicy(self, latent, deterministic)

    def act(self, observations: np.ndarray, latents: np.ndarray | None = None,
            deterministic: bool = True) -> np.ndarray:
        """Protagonist actions ``[N, *action_shape]`` for flattened observations ``[N, D]``."""
        obs = torch.as_tensor(np.asarray(observations, dtype=np.float32))
        if obs.dim() != 2 or obs.shape[1] != self.observation_size:
            raise ValueError(f"observations must be [N, {self.observation_size}] (flatten()'s "
                             f"output stacked), got {tuple(obs.shape)}")
        if latents is not None:
            z = np.asarray(latents).reshape(-1)
            if len(z) != len(obs):
                raise ValueError(f"{len(obs)} observations but {len(z)} latents")
            if len(z) and (z.min() < 0 or z.max() >= 1):
                raise ValueError("latents must be in [0, 1) (RARL has one policy)")
        with torch.inference_mode():
            mean, log_std = self.protagonist.policy(obs)
            if deterministic:
                action = mean
            else:
                noise = torch.randn(mean.shape, generator=self._eval_gen)
                action = mean + log_std.exp() * noise
        return self._to_env_action(action.numpy())

    # =========================================================================== checkpoints
    def _learners(self) -> dict[str, TrpoLearner]:
        out = {"protagonist": self.protagonist}
        if self.adversary is not None:
            out["adversary"] = self.adversary
        return out

    def state_dict(self) -> dict[str, Any]:
        """The whole training state: both players, the partial batch, RNGs, counters."""
        return {
            "kind": "RarlAgent",
            "config": self.config.to_dict(),
            "seed": self.seed,
            "observation_size": self.observation_size,
            "action_size": self.action_size,
            "adversary_action_size": self.adversary_action_size,
            "learners": {name: ln.state_dict() for name, ln in self._learners().items()},
            "batch": self._batch.state_dict(),
            "rng": {"protagonist": self._noise["protagonist"].get_state(),
                    "adversary": self._noise["adversary"].get_state(),
                    "eval": self._eval_gen.get_state()},
            "counters": {"env_steps": self.env_steps, "iterations": self.iterations,
                         "num_episodes": self.num_episodes,
                         "player_iterations": dict(self.player_iterations)},
            "episode": {"obs": None if self._obs is None else torch.from_numpy(self._obs.copy()),
                        **self._episode, "last_episode": self.last_episode},
        }

    def _check_shapes(self, state: Mapping[str, Any], keys) -> None:
        saved, mine = state["config"], self.config.to_dict()
        diff = [f"{k}: checkpoint {saved.get(k)!r} vs agent {mine[k]!r}"
                for k in _STRUCTURAL if saved.get(k) != mine[k]]
        for key in keys:
            if state.get(key) != getattr(self, key):
                diff.append(f"{key}: checkpoint {state.get(key)} vs agent {getattr(self, key)}")
        if diff:
            raise CheckpointError("the checkpoint was written for a different agent ("
                                  + "; ".join(diff) + ")")

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if not isinstance(state, Mapping) or state.get("kind") != "RarlAgent":
            raise CheckpointError("the checkpoint does not hold a RarlAgent state")
        self._check_shapes(state, ("observation_size", "action_size", "adversary_action_size"))
        try:
            for name, learner in self._learners().items():
                learner.load_state_dict(state["learners"][name])
            self._batch.load_state_dict(state["batch"])
        except (RuntimeError, ValueError, KeyError) as err:
            raise CheckpointError(f"the checkpoint does not fit this agent: {err}") from None
        self._noise["protagonist"].set_state(state["rng"]["protagonist"])
        self._noise["adversary"].set_state(state["rng"]["adversary"])
        self._eval_gen.set_state(state["rng"]["eval"])
        c = state["counters"]
        self.env_steps = int(c["env_steps"])
        self.iterations = int(c["iterations"])
        self.num_episodes = int(c["num_episodes"])
        self.player_iterations = {p: int(c["player_iterations"][p]) for p in PLAYERS}
        ep = state["episode"]
        self._obs = None if ep["obs"] is None else ep["obs"].numpy().copy()
        self._obs_source = None
        self._pending = None
        self._episode = {"length": int(ep["length"]), "return": float(ep["return"]),
                         "force": float(ep["force"])}
        self.last_episode = ep["last_episode"]

    def policy_state_dict(self) -> dict[str, Any]:
        """The protagonist's networks only: what evaluation needs (runs.policy_state)."""
        return {"kind": "RarlPolicy", "config": self.config.to_dict(),
                "observation_size": self.observation_size, "action_size": self.action_size,
                "policy": self.protagonist.policy.state_dict()}

    def load_policy_state_dict(self, state: Mapping[str, Any]) -> None:
        if not isinstance(state, Mapping) or state.get("kind") != "RarlPolicy":
            raise CheckpointError("the file does not hold a trained RarlAgent policy")
        if (state["observation_size"], state["action_size"]) != (self.observation_size,
                                                                 self.action_size):
            raise CheckpointError("the policy was trained on other observation/action sizes "
                                  "than this task's")
        try:
            self.protagonist.policy.load_state_dict(state["policy"])
        except (RuntimeError, KeyError) as err:
            raise CheckpointError(f"the policy does not fit this agent: {err}") from None
