"""The few-shot selection protocol, with a scripted policy whose latents have known returns."""

import dm_env
import numpy as np
import pytest
from dm_env import specs

from smerl_dmc import evaluation

K = 4


def true_return(level: float, latent: int) -> float:
    # Latent 3 is best unperturbed; latent 1 wins for larger levels; latent 0 for the largest.
    table = {0.0: [1.0, 2.0, 0.5, 5.0], 1.0: [1.0, 4.0, 0.5, 3.0], 2.0: [6.0, 4.0, 0.5, 3.0]}
    return table[level][latent]


class ScriptedEnv(dm_env.Environment):
    """3-step episodes; per-step reward = known latent value / 3 + small seed-dependent noise."""

    seeds_used: list = []

    def __init__(self, level, seed):
        self.level, self.seed = level, seed
        self._noise = np.random.default_rng(seed).normal(0, 0.01)
        self._t = 0
        ScriptedEnv.seeds_used.append((level, seed))

    def reset(self):
        self._t = 0
        return dm_env.restart({"o": np.zeros(1)})

    def step(self, action):
        self._t += 1
        latent = int(round(action[0]))
        r = true_return(self.level, latent) / 3 + self._noise
        if self._t == 3:
            return dm_env.termination(r, {"o": np.zeros(1)})
        return dm_env.transition(r, {"o": np.zeros(1)})

    def observation_spec(self):
        return {"o": specs.Array((1,), np.float64)}

    def action_spec(self):
        return specs.BoundedArray((1,), np.float64, -10, 10)


class LatentEchoPolicy:
    num_latents = K

    def flatten(self, obs):
        return obs["o"]

    def act(self, obs, latents, deterministic=True):
        assert deterministic
        return latents[:, None].astype(float)


def noise(seed):
    return np.random.default_rng(seed).normal(0, 0.01)


def test_selection_picks_best_latent_and_reports_fresh_episodes():
    ScriptedEnv.seeds_used = []
    levels = [0.0, 1.0, 2.0]
    out = evaluation.evaluate_perturbation(ScriptedEnv, levels, policy=LatentEchoPolicy(),
                                           n_select=3, n_report=4, seed=7)
    assert out["selected_latent"] == [3, 1, 0]
    for i, pl in enumerate(out["per_level"]):
        assert len(pl["select_returns"]) == K and all(len(x) == 3 for x in pl["select_returns"])
        for z in range(K):
            expected = [true_return(levels[i], z) + 3 * noise(s)
                        for s in pl["select_seeds"][z * 3:(z + 1) * 3]]
            np.testing.assert_allclose(pl["select_returns"][z], expected, atol=1e-12)
        # Reported episodes are fresh: their seeds never appear in the selection phase.
        assert not set(pl["report_seeds"]) & set(pl["select_seeds"])
        assert len(set(pl["report_seeds"])) == 4
        expected = np.mean([true_return(levels[i], pl["selected_latent"]) + 3 * noise(s)
                            for s in pl["report_seeds"]])
        assert pl["reported_return"] == pytest.approx(expected, abs=1e-12)
        assert pl["env_steps"] == 3 * (K * 3 + 4)
    # Every env was built at its level, one per episode.
    assert len(ScriptedEnv.seeds_used) == len(levels) * (K * 3 + 4)


def test_same_seed_same_episodes_and_different_seed_differs():
    a = evaluation.evaluate_perturbation(ScriptedEnv, [0.0], policy=LatentEchoPolicy(), seed=1)
    b = evaluation.evaluate_perturbation(ScriptedEnv, [0.0], policy=LatentEchoPolicy(), seed=1)
    c = evaluation.evaluate_perturbation(ScriptedEnv, [0.0], policy=LatentEchoPolicy(), seed=2)
    assert a["per_level"] == b["per_level"]
    assert a["per_level"][0]["select_seeds"] != c["per_level"][0]["select_seeds"]


def make_policy():
    return LatentEchoPolicy()


def test_worker_processes_give_the_same_result():
    levels = [0.0, 1.0, 2.0]
    serial = evaluation.evaluate_perturbation(ScriptedEnv, levels, policy=LatentEchoPolicy(),
                                              seed=3)
    parallel = evaluation.evaluate_perturbation(ScriptedEnv, levels, make_policy=make_policy,
                                                seed=3, workers=2)
    assert serial["per_level"] == parallel["per_level"]


def test_rollout_batch_stops_each_env_at_its_own_last_step():
    class Short(ScriptedEnv):
        def step(self, action):
            ts = super().step(action)
            return ts if self.seed != 1 else dm_env.termination(ts.reward, ts.observation)

    envs = [Short(0.0, 0), Short(0.0, 1)]
    returns, lengths = evaluation.rollout_batch(envs, LatentEchoPolicy(), [3, 3])
    assert list(lengths) == [3, 1]


def test_bad_arguments():
    with pytest.raises(ValueError, match="exactly one"):
        evaluation.evaluate_perturbation(ScriptedEnv, [0.0])
    with pytest.raises(ValueError, match="n_select"):
        evaluation.evaluate_level(ScriptedEnv, LatentEchoPolicy(), 0.0, 0, n_select=0)


class ReseedableEnv(ScriptedEnv):
    built = 0

    def __init__(self, level, seed):
        super().__init__(level, seed)
        ReseedableEnv.built += 1

    def reseed(self, seed):
        self.seed = seed
        self._noise = np.random.default_rng(seed).normal(0, 0.01)
        self._t = 0


def test_reused_reseeded_envs_give_the_same_result_with_fewer_builds():
    levels = [0.0, 1.0]
    fresh = evaluation.evaluate_perturbation(ScriptedEnv, levels, policy=LatentEchoPolicy(),
                                             seed=5)
    ReseedableEnv.built = 0
    reused = evaluation.evaluate_perturbation(ReseedableEnv, levels, policy=LatentEchoPolicy(),
                                              seed=5)
    assert reused["per_level"] == fresh["per_level"]
    assert ReseedableEnv.built == 2 * 8  # one batch of max_batch=8 envs per level, reused


class LevelSettableEnv(ReseedableEnv):
    level_settable = True
    moved = 0

    def set_level(self, level):
        self.level = level
        LevelSettableEnv.moved += 1


def test_envs_that_can_change_level_serve_every_level_with_the_same_result():
    levels = [0.0, 1.0, 2.0]
    fresh = evaluation.evaluate_perturbation(ScriptedEnv, levels, policy=LatentEchoPolicy(),
                                             seed=5)
    ReseedableEnv.built = LevelSettableEnv.moved = 0
    reused = evaluation.evaluate_perturbation(LevelSettableEnv, levels,
                                              policy=LatentEchoPolicy(), seed=5)
    assert reused["per_level"] == fresh["per_level"]
    assert ReseedableEnv.built == 8  # one batch of envs for the whole sweep
    assert LevelSettableEnv.moved == 2 * 8  # moved to level 1, then to level 2


def test_env_cache_moves_real_environments_across_levels_without_changing_results():
    """tasks.load envs (cheetah force) reused across levels == envs built per episode."""
    import functools

    import tasks
    from tasks.environment import FastEnvironment

    def fresh_only(level, seed):  # the same environment, but the cache cannot reuse it
        env = tasks.load("cheetah_goal", perturbation="force", level=level, seed=seed)
        return type("NoReuse", (), {
            "reset": env.reset, "step": env.step, "observation_spec": env.observation_spec,
            "action_spec": env.action_spec})()

    class ObsPolicy:  # acts on the observation so that episodes depend on the physics
        num_latents = 2

        def flatten(self, obs):
            return np.concatenate([np.ravel(v) for v in obs.values()])

        def act(self, obs, latents, deterministic=True):
            return np.tanh(obs[:, :6] * (1.0 + latents[:, None]))

    make = functools.partial(tasks.load, "cheetah_goal", perturbation="force")
    levels = [300.0, 1900.0, 300.0]
    cache = evaluation.EnvCache(lambda level, seed: make(level=level, seed=seed))
    reused = [evaluation.evaluate_level(None, ObsPolicy(), lv, i, n_select=2, n_report=1,
                                        cache=cache) for i, lv in enumerate(levels)]
    assert cache.built == 4  # the 4 selection envs, built once, serve all three levels
    assert all(isinstance(e, FastEnvironment) for pool in cache._free.values() for e in pool)
    fresh = [evaluation.evaluate_level(fresh_only, ObsPolicy(), lv, i, n_select=2, n_report=1)
             for i, lv in enumerate(levels)]
    assert reused == fresh
    assert reused[0]["select_means"] != reused[1]["select_means"]  # the level matters


class SeedFreeEnv(ScriptedEnv):
    """ScriptedEnv without the seed's noise: every episode of a latent is the same one."""

    seed_free_episodes = True
    steps_taken = 0

    def __init__(self, level, seed):
        super().__init__(level, seed)
        self._noise = 0.0

    def step(self, action):
        SeedFreeEnv.steps_taken += 1
        return super().step(action)


def test_seed_free_envs_run_each_latent_once_for_all_its_seeds():
    class SameButNotDeclared(SeedFreeEnv):
        seed_free_episodes = False

    SeedFreeEnv.steps_taken = 0
    once = evaluation.evaluate_perturbation(SeedFreeEnv, [0.0, 1.0], policy=LatentEchoPolicy(),
                                            n_select=3, n_report=4, seed=7)
    assert SeedFreeEnv.steps_taken == 2 * 3 * (K + 1)  # one episode per latent, one reported
    SeedFreeEnv.steps_taken = 0
    every = evaluation.evaluate_perturbation(SameButNotDeclared, [0.0, 1.0],
                                             policy=LatentEchoPolicy(), n_select=3, n_report=4,
                                             seed=7)
    assert SeedFreeEnv.steps_taken == 2 * 3 * (K * 3 + 4)
    for a, b in zip(once["per_level"], every["per_level"], strict=True):
        assert a == b  # seeds, returns, selection, env_steps: as if every episode had run


def test_nav2d_episodes_are_seed_free_and_cheetah_episodes_are_not():
    import tasks

    actions = np.random.default_rng(0).uniform(-1, 1, (40, 2))

    def trajectory(seed):
        env = tasks.load("nav2d", perturbation="barrier", level=0.1, seed=seed)
        assert env.seed_free_episodes
        obs = [env.reset().observation["point/position"].copy()]
        for a in actions:
            ts = env.step(a)
            obs.append(ts.observation["point/position"].copy())
            if ts.last():
                break
        return np.array(obs)

    np.testing.assert_array_equal(trajectory(1), trajectory(2))
    assert tasks.load("nav2d").seed_free_episodes
    assert not tasks.load("cheetah_goal").seed_free_episodes  # its initial state is drawn
    assert not tasks.load("cheetah_goal", perturbation="force", level=300.0).seed_free_episodes
