"""Helpers shared by the task tests: random actions, rollouts, timestep-by-timestep equality."""

import numpy as np


def random_actions(env, n, seed=0):
    spec = env.action_spec()
    return np.random.RandomState(seed).uniform(spec.minimum, spec.maximum, (n, *spec.shape))


def rollout(env, actions):
    out = [env.reset()]
    for a in actions:
        out.append(env.step(a))
    return out


def assert_same_timesteps(a, b):
    assert len(a) == len(b)
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        assert x.step_type == y.step_type, i
        assert x.reward == y.reward and x.discount == y.discount, i
        assert list(x.observation) == list(y.observation), i
        for k in x.observation:
            assert np.array_equal(x.observation[k], y.observation[k]), (i, k)


def hash_step(h, env, ts) -> None:
    """Feeds a timestep (type, observation, reward, discount) and the physics state after it
    (qpos, qvel) into the hash ``h``: two runs hash alike only if they agree bit for bit."""
    h.update(np.int64(ts.step_type).tobytes())
    for v in ts.observation.values():
        h.update(np.asarray(v, np.float64).tobytes())
    h.update(np.float64(ts.reward if ts.reward is not None else np.nan).tobytes())
    h.update(np.float64(ts.discount if ts.discount is not None else np.nan).tobytes())
    h.update(np.asarray(env.physics.data.qpos).tobytes())
    h.update(np.asarray(env.physics.data.qvel).tobytes())
