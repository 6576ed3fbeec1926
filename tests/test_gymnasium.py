"""tasks.gym: Gymnasium access through shimmy; SB3 SAC runs on every task."""

import numpy as np
import pytest

import tasks
import tasks.gym

gymnasium = pytest.importorskip("gymnasium")
pytest.importorskip("shimmy")


@pytest.mark.parametrize("name", tasks.TASKS)
def test_episode_matches_tasks_load(name):
    """Same seed, same actions: the gym env's observations, rewards and ends are tasks.load's."""
    genv = tasks.gym.make(name, seed=3)
    denv = tasks.load(name, seed=3)
    space = genv.unwrapped.observation_space
    rng = np.random.default_rng(0)
    obs, _ = genv.reset()
    ts = denv.reset()
    np.testing.assert_allclose(obs, gymnasium.spaces.flatten(space, ts.observation), atol=1e-6)
    low, high = genv.action_space.low, genv.action_space.high
    for t in range(1000):
        action = rng.uniform(low, high).astype(genv.action_space.dtype)
        obs, reward, terminated, truncated, _ = genv.step(action)
        ts = denv.step(action)
        np.testing.assert_allclose(obs, gymnasium.spaces.flatten(space, ts.observation),
                                   atol=1e-6, err_msg=f"step {t}")
        assert reward == pytest.approx(ts.reward)
        assert (terminated or truncated) == ts.last()
        if ts.last():
            assert terminated == (ts.discount == 0.0)
            break
    else:
        pytest.fail("the episode did not end in 1000 steps")


def test_options_and_perturbation_pass_through():
    env = tasks.gym.make("cheetah_goal", perturbation="force", level=500.0, seed=0,
                         backend="fast")
    assert env.unwrapped._env.perturbation is not None
    with pytest.raises(ValueError, match="valid"):
        tasks.gym.make("cheetah_goal", bogus=1)
    raw = tasks.gym.make("nav2d", seed=0, flatten=False)
    assert isinstance(raw.observation_space, gymnasium.spaces.Dict)


@pytest.mark.parametrize("name", tasks.TASKS)
def test_sb3_sac_runs(name):
    sb3 = pytest.importorskip("stable_baselines3")
    env = tasks.gym.make(name, seed=0)
    model = sb3.SAC("MlpPolicy", env, learning_starts=8, batch_size=8,
                    policy_kwargs=dict(net_arch=[16, 16]), seed=0, device="cpu")
    # (a logger with no outputs: SB3's default one makes a /tmp/SB3-<date> folder per learn())
    model.set_logger(sb3.common.logger.Logger(folder=None, output_formats=[]))
    model.learn(32)
    action, _ = model.predict(env.reset(seed=1)[0], deterministic=True)
    assert env.action_space.contains(action)
