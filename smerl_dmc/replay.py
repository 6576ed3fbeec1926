"""A preallocated FIFO replay buffer of transitions grouped into episodes.

Every transition row holds ``obs | action | reward | next_obs | discount`` in one float32 tensor
(one write per step, one gather per minibatch) plus its ``latent`` and ``episode`` id (int64).
Episodes are numbered 0, 1, 2, ...; the buffer keeps each episode's *own* final task return
(the sum of the rewards added for it, in float64) in a table indexed by ``episode % capacity``.
Because FIFO order keeps the ids present in the buffer consecutive and every episode has at least
one transition, at most ``capacity`` ids are alive at once, so the table never collides. A slot
reused by a later episode therefore never reports an earlier episode's rewards (the official
code's "stale reward" quirk cannot happen here).

``max_episodes`` (optional) additionally keeps only the most recent ``max_episodes`` completed
episodes sampleable: the paper's and the official code's "replay buffer size 10^3" counts
*episodes* (FIFO), which for short episodes (nav2d reaches its goal in ~4 steps) is a far smaller,
fresher buffer than 10^3 x max_episode_steps transitions.

Sampling is uniform over the stored transitions of **completed** episodes: the transitions of the
running episode wait until it ends (as in the official code, which pushes a path only when it is
finished), so every sampled transition knows its episode's final return. The completed
transitions always form one contiguous ring segment ending just before the running episode's first
slot, which makes sampling one ``randint`` and one modulo, no Python loop.

Discounts are stored as given by the environment: 0 on true termination, 1 on time-limit
truncation (which therefore bootstraps).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class Batch(NamedTuple):
    """A minibatch of transitions (all tensors on the buffer's device, first dim = batch)."""

    obs: torch.Tensor             # [B, D] float32
    action: torch.Tensor          # [B, A] float32
    reward: torch.Tensor          # [B] float32, the task reward as given by the environment
    next_obs: torch.Tensor        # [B, D] float32
    discount: torch.Tensor        # [B] float32, 0 on termination
    latent: torch.Tensor          # [B] int64
    episode: torch.Tensor         # [B] int64 episode id
    episode_return: torch.Tensor  # [B] float64, the episode's final task return (0 if running)
    episode_complete: torch.Tensor  # [B] bool, False for the running episode's transitions


class ReplayBuffer:
    """Preallocated transition buffer (see module docstring)."""

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, *,
                 max_episodes: int | None = None, device: str | torch.device = "cpu"):
        if capacity <= 0:
            raise ValueError(f"replay capacity must be positive, got {capacity}")
        if max_episodes is not None and max_episodes <= 0:
            raise ValueError(f"max_episodes must be positive, got {max_episodes}")
        self.capacity = int(capacity)
        self.max_episodes = None if max_episodes is None else int(max_episodes)
        self.obs_dim = int(obs_dim)
        self.action_dim = int(action_dim)
        self.device = torch.device(device)
        d, a = self.obs_dim, self.action_dim
        # Column layout of a row: obs | action | reward | next_obs | discount.
        self._obs = slice(0, d)
        self._action = slice(d, d + a)
        self._reward = d + a
        self._next_obs = slice(d + a + 1, 2 * d + a + 1)
        self._discount = 2 * d + a + 1
        self.row_width = 2 * d + a + 2

        self.data = torch.zeros(self.capacity, self.row_width, dtype=torch.float32,
                                device=self.device)
        self.latent = torch.zeros(self.capacity, dtype=torch.int64, device=self.device)
        self.episode = torch.zeros(self.capacity, dtype=torch.int64, device=self.device)
        self.episode_return = torch.zeros(self.capacity, dtype=torch.float64, device=self.device)
        self.episode_complete = torch.zeros(self.capacity, dtype=torch.bool, device=self.device)
        # total_added at each episode's first transition (by episode % capacity), for max_episodes
        self.episode_start = np.zeros(self.capacity, dtype=np.int64)
        # CPU: write rows straight into the tensors' memory; other devices: stage, then copy.
        self._row = np.zeros(self.row_width, dtype=np.float32)
        self._row_t = torch.from_numpy(self._row)
        self._views()
        self._reset_counters()

    def _views(self) -> None:
        if self.device.type == "cpu":
            self._data_np = self.data.numpy()
            self._latent_np = self.latent.numpy()
            self._episode_np = self.episode.numpy()
        else:
            self._data_np = self._latent_np = self._episode_np = None

    def _reset_counters(self) -> None:
        self.total_added = 0          # transitions ever added
        self.num_episodes = 0         # completed episodes ever
        self.running_length = 0       # transitions of the running episode
        self.running_return = 0.0     # task return of the running episode so far

    # ----------------------------------------------------------------------------- sizes
    @staticmethod
    def nbytes_for(capacity: int, obs_dim: int, action_dim: int) -> int:
        """Bytes a buffer of ``capacity`` transitions allocates: its float32 rows (``2 obs +
        action + 2`` columns), latent and episode ids (int64), and the per-episode return
        (float64), completion flag (bool) and start (int64) tables."""
        return int(capacity) * (4 * (2 * int(obs_dim) + int(action_dim) + 2) + 8 + 8 + 8 + 1 + 8)

    @property
    def size(self) -> int:
        """Transitions stored (completed episodes and the running one)."""
        return min(self.total_added, self.capacity)

    @property
    def _oldest(self) -> int:
        """Index (in ``total_added`` counts) of the oldest sampleable transition."""
        oldest = max(0, self.total_added - self.capacity)
        if self.max_episodes is not None and self.num_episodes > self.max_episodes:
            first_kept = self.num_episodes - self.max_episodes
            oldest = max(oldest, int(self.episode_start[first_kept % self.capacity]))
        return oldest

    @property
    def num_sampleable(self) -> int:
        """Stored transitions of the (at most ``max_episodes`` latest) completed episodes: what
        ``sample`` draws from."""
        return max(0, self.total_added - self.running_length - self._oldest)

    @property
    def _ptr(self) -> int:
        return self.total_added % self.capacity

    # ----------------------------------------------------------------------------- writing
    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, discount: float,
            next_obs: np.ndarray, latent: int) -> None:
        """Append one transition to the running episode."""
        ptr = self._ptr
        ep = self.num_episodes
        row = self._data_np[ptr] if self._data_np is not None else self._row
        row[self._obs] = obs
        row[self._action] = action
        row[self._reward] = reward
        row[self._next_obs] = next_obs
        row[self._discount] = discount
        if self._data_np is not None:
            self._latent_np[ptr] = latent
            self._episode_np[ptr] = ep
        else:
            self.data[ptr].copy_(self._row_t, non_blocking=False)
            self.latent[ptr] = latent
            self.episode[ptr] = ep
        if self.running_length == 0:
            slot = ep % self.capacity
            self.episode_return[slot] = 0.0
            self.episode_complete[slot] = False
            self.episode_start[slot] = self.total_added
        self.total_added += 1
        self.running_length += 1
        self.running_return += float(reward)

    def end_episode(self) -> float:
        """Close the running episode; returns its task return (the sum of its own rewards)."""
        if self.running_length == 0:
            raise RuntimeError("end_episode() called with no transition in the running episode")
        ret = self.running_return
        slot = self.num_episodes % self.capacity
        self.episode_return[slot] = ret
        self.episode_complete[slot] = True
        self.num_episodes += 1
        self.running_length = 0
        self.running_return = 0.0
        return ret

    # ----------------------------------------------------------------------------- reading
    def running_indices(self) -> torch.Tensor:
        """Slots of the running episode's stored transitions, oldest first."""
        n = min(self.running_length, self.capacity)
        start = self.total_added - n
        return torch.arange(start, self.total_added, device=self.device) % self.capacity

    def next_observations(self, indices: torch.Tensor) -> torch.Tensor:
        """The flat next observations stored at ``indices`` (e.g. ``running_indices()``)."""
        return self.data[indices][:, self._next_obs]

    def sample_indices(self, batch_size: int, generator: torch.Generator | None = None
                       ) -> torch.Tensor:
        """Uniform slots among the sampleable transitions (completed episodes, newest
        ``max_episodes``)."""
        n = self.num_sampleable
        if n <= 0:
            raise RuntimeError("replay buffer holds no transition of a completed episode yet")
        first_running = self.total_added - self.running_length  # one past the newest completed
        offsets = torch.randint(n, (batch_size,), generator=generator, device=self.device)
        return (first_running - 1 - offsets) % self.capacity

    def gather(self, indices: torch.Tensor) -> Batch:
        rows = self.data[indices]
        episode = self.episode[indices]
        slot = episode % self.capacity
        return Batch(
            obs=rows[:, self._obs],
            action=rows[:, self._action],
            reward=rows[:, self._reward],
            next_obs=rows[:, self._next_obs],
            discount=rows[:, self._discount],
            latent=self.latent[indices],
            episode=episode,
            episode_return=self.episode_return[slot],
            episode_complete=self.episode_complete[slot],
        )

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        return self.gather(self.sample_indices(batch_size, generator))

    # ----------------------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Only the filled part of the storage is saved (a fresh run's checkpoint stays small)."""
        n = self.size
        n_ep = min(self.num_episodes + 1, self.capacity)
        return {
            "capacity": self.capacity,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "data": self.data[:n].cpu().clone(),
            "latent": self.latent[:n].cpu().clone(),
            "episode": self.episode[:n].cpu().clone(),
            "episode_return": self.episode_return[:n_ep].cpu().clone(),
            "episode_complete": self.episode_complete[:n_ep].cpu().clone(),
            "episode_start": torch.from_numpy(self.episode_start[:n_ep].copy()),
            "max_episodes": self.max_episodes,
            "total_added": self.total_added,
            "num_episodes": self.num_episodes,
            "running_length": self.running_length,
            "running_return": self.running_return,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restores a ``state_dict()``. Its capacity may differ from this buffer's only where
        neither buffer ever wrapped around: every transition the checkpoint stored sits at the
        same slot in both, so they hold and sample the very same transitions (a run's buffer is
        sized at most its ``total_steps``, launchers/runs.py; a checkpoint written before that
        clip holds a larger, never-filled buffer)."""
        for key in ("obs_dim", "action_dim", "max_episodes"):
            if state[key] != getattr(self, key):
                raise ValueError(f"replay buffer {key} differs: checkpoint {state[key]}, "
                                 f"buffer {getattr(self, key)}")
        if state["capacity"] != self.capacity \
                and int(state["total_added"]) > min(int(state["capacity"]), self.capacity):
            raise ValueError(f"replay buffer capacity differs: checkpoint {state['capacity']}, "
                             f"buffer {self.capacity} (and the checkpoint's buffer holds "
                             f"{int(state['total_added'])} transitions)")
        n = state["data"].shape[0]
        n_ep = min(state["episode_return"].shape[0], self.capacity)
        self.data.zero_()
        self.latent.zero_()
        self.episode.zero_()
        self.episode_return.zero_()
        self.episode_complete.zero_()
        self.data[:n].copy_(state["data"])
        self.latent[:n].copy_(state["latent"])
        self.episode[:n].copy_(state["episode"])
        self.episode_return[:n_ep].copy_(state["episode_return"][:n_ep])
        self.episode_complete[:n_ep].copy_(state["episode_complete"][:n_ep])
        self.episode_start[:] = 0
        self.episode_start[:n_ep] = state["episode_start"][:n_ep].numpy()
        self.total_added = int(state["total_added"])
        self.num_episodes = int(state["num_episodes"])
        self.running_length = int(state["running_length"])
        self.running_return = float(state["running_return"])
