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


def _box_contacts(env) -> int:
    """Number of active contacts that involve the obstacle's box."""
    box = int(env.physics.bind(env.perturbation.prop.geom).element_id)
    d = env.physics.data
    return int(sum(1 for c in d.contact[:d.ncon] if box in (c.geom1, c.geom2)))


def run_and_record(env, actions, probe=None):
    """Like episode(), plus the full physics state after every step (bit-level comparison)."""
    ts = env.reset()
    out = [np.concatenate(list(ts.observation.values()))]
    probes = 0
    for a in actions:
        ts = env.step(a)
        state = env.get_state()
        out.append(np.concatenate([*ts.observation.values(), [ts.reward, ts.discount],
                                   state["physics/state"]]))
        if probe is not None:
            probes += probe(env)
        if ts.last():
            break
    return out, probes


@pytest.mark.parametrize("backend", ["fast", "composer"])
@pytest.mark.parametrize("name, perturbation, start, level", [
    ("cheetah_goal", "force", 100.0, 1500.0), ("cheetah_goal", "motor", 100.0, 40.0),
    ("cheetah_goal", "obstacle", 0.0, 0.5), ("cheetah_goal", "obstacle", 0.5, 0.15),
    ("walker_velocity", "force", 190.0, 30.0), ("hopper_velocity", "motor", 10.0, 90.0)])
def test_set_level_equals_env_built_at_that_level(backend, name, perturbation, start, level):
    """set_level(L) + reseed(s) on a used env == a fresh tasks.load(level=L, seed=s), bit for
    bit (observations, rewards, discounts and the whole physics state after every step)."""
    # (the dm robots: random actions reach the 0.15 m box with the dm cheetah; the Gym robots'
    # set_level: tests/test_gym_robots.py)
    fresh = tasks.load(name, perturbation=perturbation, level=level, seed=5, backend=backend,
                       robot="dm")
    used = tasks.load(name, perturbation=perturbation, level=start, seed=2, backend=backend,
                      robot="dm")
    actions = np.random.default_rng(1).uniform(-1, 1, (120,) + fresh.action_spec().shape)
    probe = _box_contacts if perturbation == "obstacle" else None
    expected, fresh_contacts = run_and_record(fresh, actions, probe)
    run_and_record(used, actions[:30])
    used.step(actions[0])  # leave it mid-episode
    used.set_level(level)
    used.reseed(5)
    assert used.perturbation.level == level
    got, used_contacts = run_and_record(used, actions, probe)
    assert len(got) == len(expected)
    for a, b in zip(got, expected, strict=True):
        np.testing.assert_array_equal(a, b)
    assert used.perturbation.describe() == fresh.perturbation.describe()
    m_used, m_fresh = used.physics.model, fresh.physics.model  # the same model, field by field
    for field in ("geom_pos", "body_ipos", "body_mass", "light_poscom0", "body_subtreemass"):
        np.testing.assert_array_equal(getattr(m_used, field), getattr(m_fresh, field))
    if perturbation == "obstacle" and level > 0:
        assert fresh_contacts > 0 and used_contacts == fresh_contacts  # the box was hit


def test_set_level_changes_the_physics_only_inside_the_window():
    """After set_level the new force acts (at the window) and nothing differs before it."""
    env = tasks.load("cheetah_goal", perturbation="force", level=100.0, seed=0)
    actions = np.zeros((20,) + env.action_spec().shape)
    low, _ = run_and_record(env, actions)
    env.set_level(1900.0)
    env.reseed(0)
    high, _ = run_and_record(env, actions)
    assert env.perturbation.force == pytest.approx(-1900.0)
    first = 10  # out[0] is the reset, out[k] follows control step k (1-based); window: 10..15
    for k in range(first):
        np.testing.assert_array_equal(low[k], high[k])
    assert not np.array_equal(low[first], high[first])


def test_set_level_errors():
    wall = tasks.load("nav2d", perturbation="wall", level=1.0, seed=0)
    assert not wall.level_settable
    with pytest.raises(ValueError, match="shapes the compiled model"):
        wall.set_level(2.0)
    plain = tasks.load("cheetah_goal", seed=0)
    assert not plain.level_settable
    with pytest.raises(ValueError, match="no perturbation"):
        plain.set_level(1.0)
    force = tasks.load("cheetah_goal", perturbation="force", level=100.0, seed=0)
    assert force.level_settable
    with pytest.raises(ValueError, match="outside the range"):
        force.set_level(5000.0)
    with pytest.raises(ValueError, match="must be a number"):
        force.set_level("strong")
    assert force.perturbation.level == 100.0  # a refused level changes nothing
