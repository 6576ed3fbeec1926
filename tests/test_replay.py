"""ReplayBuffer: storage layout, per-episode returns, FIFO wrap-around, sampling, state."""

import numpy as np
import pytest
import torch

from smerl_dmc.replay import ReplayBuffer


def _fill(buf, episodes, obs_dim=2, action_dim=1, start_value=0.0, terminate=None):
    """Add episodes given as lists of rewards; obs encodes (episode id, step)."""
    value = start_value
    for e, rewards in enumerate(episodes):
        for t, r in enumerate(rewards):
            last = t == len(rewards) - 1
            discount = 0.0 if (last and terminate is not None and terminate[e]) else 1.0
            obs = np.full(obs_dim, value, np.float32)
            buf.add(obs, np.full(action_dim, 0.5), r, discount, obs + 1, latent=e % 3)
            value += 1
        buf.end_episode()
    return value


def test_rows_hold_what_was_added():
    buf = ReplayBuffer(10, obs_dim=3, action_dim=2)
    buf.add(np.array([1, 2, 3.0]), np.array([0.1, -0.2]), 1.5, 0.0, np.array([4, 5, 6.0]), 2)
    buf.end_episode()
    b = buf.gather(torch.tensor([0]))
    np.testing.assert_allclose(b.obs[0], [1, 2, 3])
    np.testing.assert_allclose(b.action[0], [0.1, -0.2], rtol=1e-6)
    np.testing.assert_allclose(b.next_obs[0], [4, 5, 6])
    assert b.reward[0] == 1.5 and b.discount[0] == 0.0 and b.latent[0] == 2
    assert b.episode[0] == 0 and b.episode_return[0] == 1.5 and bool(b.episode_complete[0])
    assert b.obs.dtype == torch.float32 and b.episode_return.dtype == torch.float64


def test_episode_return_is_the_episodes_own_sum():
    buf = ReplayBuffer(100, 2, 1)
    episodes = [[1.0, 2.0, 3.0], [-1.0] * 5, [0.25]]
    _fill(buf, episodes)
    b = buf.gather(torch.arange(buf.size))
    expected = np.concatenate([[sum(r)] * len(r) for r in episodes])
    np.testing.assert_allclose(b.episode_return.numpy(), expected)
    assert buf.num_episodes == 3 and buf.num_sampleable == 9


def test_termination_and_truncation_discounts():
    buf = ReplayBuffer(100, 2, 1)
    _fill(buf, [[1.0] * 3, [1.0] * 3], terminate=[True, False])
    d = buf.gather(torch.arange(6)).discount.numpy()
    np.testing.assert_array_equal(d, [1, 1, 0, 1, 1, 1])  # truncation keeps discount 1


def test_running_episode_is_never_sampled():
    buf = ReplayBuffer(50, 2, 1)
    _fill(buf, [[1.0] * 4, [2.0] * 3])
    for _ in range(5):  # running episode id 2
        buf.add(np.zeros(2), np.zeros(1), 9.0, 1.0, np.zeros(2), 0)
    assert buf.num_sampleable == 7 and buf.running_length == 5
    g = torch.Generator().manual_seed(0)
    b = buf.sample(4000, g)
    assert set(b.episode.tolist()) == {0, 1}
    assert bool(b.episode_complete.all())
    # every completed transition is reachable, about uniformly
    counts = np.bincount(buf.sample_indices(7000, g).numpy(), minlength=7)
    assert counts.min() > 800
    # the running episode's slots report "not complete"
    running = buf.gather(buf.running_indices())
    assert not bool(running.episode_complete.any()) and (running.episode == 2).all()


def test_sampling_before_any_complete_episode_raises():
    buf = ReplayBuffer(10, 2, 1)
    buf.add(np.zeros(2), np.zeros(1), 0.0, 1.0, np.zeros(2), 0)
    with pytest.raises(RuntimeError, match="completed"):
        buf.sample(4)


def test_fifo_wraparound_keeps_own_returns_no_stale_rewards():
    """A short episode written over the slots of an older, longer one reports its own return
    (the official code's stale-reward quirk summed the old tail)."""
    buf = ReplayBuffer(8, 2, 1)
    _fill(buf, [[10.0] * 6])          # episode 0 fills slots 0..5
    _fill(buf, [[1.0] * 2])           # episode 1: slots 6, 7
    _fill(buf, [[-3.0] * 3])          # episode 2: slots 0, 1, 2 (overwrites episode 0's head)
    assert buf.size == 8 and buf.total_added == 11
    b = buf.gather(torch.arange(8))
    np.testing.assert_array_equal(b.episode.numpy(), [2, 2, 2, 0, 0, 0, 1, 1])
    np.testing.assert_allclose(b.episode_return.numpy(), [-9, -9, -9, 60, 60, 60, 2, 2])
    # the surviving tail of episode 0 keeps episode 0's full return (its final return)
    g = torch.Generator().manual_seed(1)
    s = buf.sample(2000, g)
    assert set(s.episode.tolist()) == {0, 1, 2}


def test_wraparound_with_running_episode_sampling_segment():
    buf = ReplayBuffer(6, 2, 1)
    _fill(buf, [[1.0] * 4, [2.0] * 3])  # 7 transitions: slot 0 now holds episode 1's last
    for _ in range(2):                  # running episode 2 occupies slots 1, 2
        buf.add(np.zeros(2), np.zeros(1), 5.0, 1.0, np.zeros(2), 1)
    assert buf.num_sampleable == 4
    idx = set(buf.sample_indices(1000, torch.Generator().manual_seed(0)).tolist())
    assert idx == {3, 4, 5, 0}


def test_state_dict_round_trip_reproduces_samples():
    buf = ReplayBuffer(20, 2, 1)
    _fill(buf, [[1.0] * 7, [2.0] * 9, [3.0] * 8])  # wraps
    buf.add(np.ones(2), np.ones(1), 4.0, 1.0, np.ones(2), 1)
    state = buf.state_dict()
    other = ReplayBuffer(20, 2, 1)
    other.load_state_dict(state)
    for attr in ("total_added", "num_episodes", "running_length", "running_return", "size"):
        assert getattr(other, attr) == getattr(buf, attr)
    a = buf.sample(64, torch.Generator().manual_seed(5))
    b = other.sample(64, torch.Generator().manual_seed(5))
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(21, 2, 1).load_state_dict(state)


def test_state_dict_of_partly_filled_buffer_is_small():
    buf = ReplayBuffer(100_000, 2, 1)
    _fill(buf, [[1.0] * 5])
    state = buf.state_dict()
    assert state["data"].shape[0] == 5 and state["episode_return"].shape[0] == 2


def test_invalid_capacity():
    with pytest.raises(ValueError):
        ReplayBuffer(0, 2, 1)


def test_max_episodes_keeps_only_the_latest_episodes_sampleable():
    """The paper's buffer size counts episodes: with max_episodes=2 only the two newest
    completed episodes are sampled, however few transitions they hold."""
    buf = ReplayBuffer(100, 2, 1, max_episodes=2)
    _fill(buf, [[1.0] * 5, [2.0] * 4, [3.0] * 2, [4.0] * 3])
    assert buf.size == 14 and buf.num_sampleable == 5
    for _ in range(2):  # running episode 4
        buf.add(np.zeros(2), np.zeros(1), 0.0, 1.0, np.zeros(2), 0)
    assert buf.num_sampleable == 5
    s = buf.sample(2000, torch.Generator().manual_seed(0))
    assert set(s.episode.tolist()) == {2, 3}
    buf.end_episode()
    assert set(buf.sample(2000, torch.Generator().manual_seed(0)).episode.tolist()) == {3, 4}
    other = ReplayBuffer(100, 2, 1, max_episodes=2)
    other.load_state_dict(buf.state_dict())
    assert other.num_sampleable == buf.num_sampleable == 5
    with pytest.raises(ValueError, match="max_episodes"):
        ReplayBuffer(100, 2, 1, max_episodes=3).load_state_dict(buf.state_dict())
    # the transition capacity still binds when it is the smaller limit
    small = ReplayBuffer(6, 2, 1, max_episodes=100)
    _fill(small, [[1.0] * 4, [1.0] * 4])
    assert small.num_sampleable == 6
