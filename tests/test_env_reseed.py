"""env.reseed(seed) makes a used environment run exactly the episode a fresh one would."""

import numpy as np
import pytest

import tasks


def episode(env, actions):
    ts = env.reset()
    out = [np.concatenate(list(ts.observation.values()))]
    for a in actions:
        ts = env.step(a)
        out.append(np.concatenate([*ts.observation.values(), [ts.reward, ts.discount]]))
        if ts.last():
            break
    return out


@pytest.mark.parametrize("name, perturbation, level", [
    ("nav2d", "wall", 1.0), ("cheetah_goal", "obstacle", 0.2),
    ("walker_velocity", "force", 50.0), ("hopper_velocity", "motor", 30.0)])
def test_reseed_equals_fresh_env(name, perturbation, level):
    fresh = tasks.load(name, perturbation=perturbation, level=level, seed=11)
    used = tasks.load(name, perturbation=perturbation, level=level, seed=3)
    actions = np.random.default_rng(0).uniform(-1, 1, (40,) + fresh.action_spec().shape)
    expected = episode(fresh, actions)
    episode(used, actions)
    used.step(actions[0])  # mid-episode of the next one
    used.reseed(11)
    got = episode(used, actions)
    assert len(got) == len(expected)
    for a, b in zip(got, expected, strict=True):
        np.testing.assert_array_equal(a, b)
