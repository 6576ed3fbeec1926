"""Budgeted few-shot selection: the strategies' budget, their choices and the opt-in files."""

import itertools
import json
import os

import numpy as np
import pytest
from committed_runs import copy_run

from smerl_dmc import evaluation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMMITTED = os.path.join(ROOT, "results", "nav2d_paper", "smerl-s0")
TIMING = ("seconds", "env_steps_per_second")


def noisy_run(means, noise, seed=0):
    """A fake evaluation: episode e of latent z returns means[z] + noise × N(0, 1), a fixed
    draw per (z, e), whoever asks for it; records the pairs asked for."""
    asked = []

    def run(pairs):
        asked.extend(pairs)
        return [means[z] + noise * np.random.default_rng([seed, z, e]).normal()
                for z, e in pairs]

    return run, asked


@pytest.mark.parametrize("strategy", evaluation.SELECTION_STRATEGIES)
def test_strategies_never_exceed_the_budget_and_ask_each_latents_episodes_in_order(strategy):
    for k, budget in itertools.product((1, 2, 3, 5, 8), range(1, 31)):
        if strategy == "exhaustive" and budget < k:
            continue
        run, asked = noisy_run(np.linspace(0, 1, k), noise=0.5, seed=budget)
        out = evaluation.select_with_budget(strategy, budget, range(k), run)
        assert out["spent"] == len(asked) == sum(out["episodes"]) <= budget
        for z in range(k):  # episode indices 0, 1, 2, ... of every latent, none twice
            assert [e for y, e in asked if y == z] == list(range(out["episodes"][z]))
        assert out["episodes"][out["selected_latent"]] > 0 or k == 1
        if strategy == "exhaustive":
            assert out["episodes"] == [budget // k] * k


def test_the_budget_is_spent_as_documented_for_five_latents():
    counts = {}
    for strategy, budget in itertools.product(evaluation.SELECTION_STRATEGIES, (5, 10, 15, 25)):
        run, _ = noisy_run([0.0, 1.0, 2.0, 3.0, 4.0], noise=0.0)
        counts[strategy, budget] = evaluation.select_with_budget(strategy, budget, range(5), run)
    assert counts["halving", 5]["episodes"] == [1] * 5           # one round, budget spent
    assert counts["halving", 10]["episodes"] == [1, 1, 2, 3, 3]  # 5 + 3 + 2
    assert counts["halving", 25]["episodes"] == [1, 1, 4, 9, 9]  # 5 + 9 + 10, one left
    assert counts["halving", 25]["spent"] == 24
    assert all(counts["ucb", b]["spent"] == b for b in (5, 10, 15, 25))
    assert counts["exhaustive", 15]["episodes"] == [3] * 5
    assert {c["selected_latent"] for c in counts.values()} == {4}


@pytest.mark.parametrize("strategy", ("halving", "ucb"))
def test_halving_and_ucb_pick_the_clearly_best_latent(strategy):
    means = [0.0, 0.3, 2.0, 0.5, 0.1]  # latent 2 is best by 1.5, noise 0.3 per episode
    for seed in range(20):
        run, _ = noisy_run(means, noise=0.3, seed=seed)
        out = evaluation.select_with_budget(strategy, 15, range(5), run)
        assert out["selected_latent"] == 2
    if strategy == "ucb":  # most of the budget goes to the best latent
        assert out["episodes"][2] == max(out["episodes"])


def test_ucb_normalises_by_the_observed_range_so_the_scale_of_returns_does_not_matter():
    means = np.array([0.0, 0.3, 2.0, 0.5, 0.1])
    small = evaluation.select_with_budget("ucb", 15, range(5), noisy_run(means, 0.3)[0])
    run, _ = noisy_run(1000.0 * means - 5000.0, 300.0)
    large = evaluation.select_with_budget("ucb", 15, range(5), run)
    assert small["order"] == large["order"]


def test_a_budget_below_k_tries_the_first_latents_once():
    run, asked = noisy_run([0.0, 5.0, 1.0, 9.0], noise=0.0)
    for strategy in ("halving", "ucb"):
        asked.clear()
        out = evaluation.select_with_budget(strategy, 3, range(4), run)
        assert asked == [(0, 0), (1, 0), (2, 0)] and out["selected_latent"] == 1
        assert out["means"][3] is None


def test_bad_budgets_and_strategies_are_refused():
    run, _ = noisy_run([0.0] * 5, noise=0.0)
    for strategy in evaluation.SELECTION_STRATEGIES:
        for bad in (0, -3, 2.5):
            with pytest.raises(ValueError, match="budget .* is out of range"):
                evaluation.select_with_budget(strategy, bad, range(5), run)
    with pytest.raises(ValueError, match="exhaustive selection needs at least one episode per "
                                         "latent: budget 4 < K = 5"):
        evaluation.select_with_budget("exhaustive", 4, range(5), run)
    with pytest.raises(ValueError, match="unknown selection strategy 'greedy'; valid: "
                                         "exhaustive, halving, ucb"):
        evaluation.check_budget("greedy", 10, 5)
    from launchers import common, evaluate
    with pytest.raises(common.UserError, match="--budget needs --selection"):
        evaluate.check_selection(None, 10)
    with pytest.raises(common.UserError, match="budget 4 < K = 5"):
        evaluate.check_selection("exhaustive", 4, 5)


class ScriptedEnv:
    """3-step episodes: per-step reward (latent value + seed-dependent noise) / 3."""

    values = {0.0: [1.0, 2.0, 0.5, 5.0, 4.9], 1.0: [1.0, 4.0, 0.5, 3.0, 3.9]}

    def __init__(self, level, seed):
        import dm_env
        self._dm_env = dm_env
        self.level, self._noise, self._t = level, np.random.default_rng(seed).normal(0, 0.3), 0

    def reset(self):
        self._t = 0
        return self._dm_env.restart({"o": np.zeros(1)})

    def step(self, action):
        self._t += 1
        r = (self.values[self.level][int(round(action[0]))] + self._noise) / 3
        if self._t == 3:
            return self._dm_env.termination(r, {"o": np.zeros(1)})
        return self._dm_env.transition(r, {"o": np.zeros(1)})


class EchoPolicy:
    num_latents = 5

    def flatten(self, obs):
        return obs["o"]

    def act(self, obs, latents, deterministic=True):
        return latents[:, None].astype(float)


def test_exhaustive_at_k_times_n_select_is_the_default_protocol_episode_for_episode():
    levels = [0.0, 1.0]
    default = evaluation.evaluate_perturbation(ScriptedEnv, levels, policy=EchoPolicy(),
                                               n_select=5, n_report=4, seed=11)
    budgeted = evaluation.evaluate_perturbation(ScriptedEnv, levels, policy=EchoPolicy(),
                                                n_report=4, seed=11, selection="exhaustive",
                                                budget=25)
    assert budgeted["selection"] == "exhaustive" and budgeted["budget"] == 25
    assert budgeted["select_episodes"] == [[5] * 5] * 2
    for a, b in zip(default["per_level"], budgeted["per_level"], strict=True):
        assert a["select_returns"] == b["select_returns"]
        assert a["select_means"] == b["select_means"]
        assert a["select_seeds"] == [s for seeds in b["select_seeds"] for s in seeds]
        for key in ("selected_latent", "report_seeds", "report_returns", "reported_return",
                    "env_steps"):
            assert a[key] == b[key], key
    # the other strategies draw the same episodes: latent z's e-th is the same everywhere
    halving = evaluation.evaluate_perturbation(ScriptedEnv, levels, policy=EchoPolicy(),
                                               n_report=4, seed=11, selection="halving",
                                               budget=25)
    for a, b in zip(default["per_level"], halving["per_level"], strict=True):
        for z in range(5):
            n = min(5, b["select_episodes"][z])
            assert b["select_returns"][z][:n] == a["select_returns"][z][:n]
        assert b["select_spent"] <= 25


def assert_close_tree(got, want, path="", rtol=1e-5, atol=1e-6):
    """``got`` equals ``want`` in structure, keys, strings and integers, and in floats to within
    ``rtol``/``atol``: float rounding differs across CPU models (AVX2 against AVX-512) in the
    last bits, which a nav2d rollout of a committed policy does not amplify beyond 1e-7."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and sorted(got) == sorted(want), path
        for k in want:
            assert_close_tree(got[k], want[k], f"{path}.{k}", rtol, atol)
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), path
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            assert_close_tree(g, w, f"{path}[{i}]", rtol, atol)
    elif isinstance(want, float):
        assert isinstance(got, (int, float)), path
        assert abs(got - want) <= atol + rtol * abs(want), f"{path}: {got!r} against {want!r}"
    else:
        assert got == want, f"{path}: {got!r} against {want!r}"


def test_assert_close_tree_fails_beyond_the_tolerance_and_on_any_discrete_change():
    want = {"a": [1.0, 2], "b": "x"}
    assert_close_tree({"a": [1.0 + 1e-9, 2], "b": "x"}, want)
    for bad in ({"a": [1.01, 2], "b": "x"}, {"a": [1.0, 3], "b": "x"}, {"a": [1.0], "b": "x"},
                {"a": [1.0, 2], "b": "y"}, {"a": [1.0, 2]}):
        with pytest.raises(AssertionError):
            assert_close_tree(bad, want)


@pytest.mark.skipif(not os.path.exists(os.path.join(COMMITTED, "checkpoints", "policy.pt")),
                    reason="the committed nav2d paper-budget run is not in this checkout")
def test_default_json_is_unchanged_and_the_budgeted_one_goes_to_its_own_file(tmp_path):
    """The committed evaluation is reproduced (to float rounding across CPU models; selections
    and episode lengths exactly), the written default file is what evaluate returned, and the
    budgeted evaluation leaves it alone and goes to its own file."""
    from launchers import evaluate

    def strip(d):
        return {k: v for k, v in d.items() if k not in TIMING}

    wd = copy_run(tmp_path)
    out = evaluate.evaluate(wd, "barrier_minus", workers=1, progress=False)
    with open(os.path.join(COMMITTED, "eval", "barrier_minus.json")) as f:
        committed = json.load(f)
    assert_close_tree(strip(out), strip(committed))
    with open(os.path.join(wd, "eval", "barrier_minus.json")) as f:
        assert strip(json.load(f)) == strip(out)
    assert not os.path.exists(os.path.join(wd, "eval", "budget"))
    budgeted = evaluate.evaluate(wd, "barrier_minus", workers=1, progress=False,
                                 selection="halving", budget=10)
    path = os.path.join(wd, "eval", "budget", "barrier_minus.halving-10.json")
    assert os.path.exists(path)
    assert sorted(os.listdir(os.path.join(wd, "eval"))) == ["barrier_minus.json", "budget"]
    assert budgeted["selection"] == "halving" and budgeted["budget"] == 10
    assert all(sum(c) <= 10 for c in budgeted["select_episodes"])
    # (on one machine the same episodes give the same bits)
    assert budgeted["unperturbed_select_means"] == out["unperturbed_select_means"]


@pytest.mark.parametrize("methods", [("smerl",), ("smerl", "sac_diayn")])
def test_the_benchmark_figure_has_one_column_per_method_it_was_given(tmp_path, methods):
    from benchmarks import selection_budget as sb

    summary = {f"{mode}/{method}/{strategy}-{b}": {"regret": float(b)}
               for mode in sb.MODES for method in methods for strategy in sb.STRATEGIES
               for b in sb.BUDGETS}
    path = tmp_path / "figure.png"
    sb.figure(summary, str(path), "title")
    import matplotlib.pyplot as plt

    fig = plt.gcf()
    assert path.exists()
    titles = sorted(ax.get_title() for ax in fig.axes)
    assert titles == sorted(f"{sb.METHOD_NAMES[m]}, {mode} episodes"
                            for m in methods for mode in sb.MODES)
    plt.close(fig)


def _selection_job(run, condition, regrets):
    """A selection_budget job of method smerl: two latents worth 0 and −1 at every level;
    every strategy and budget picks latent 0 except halving at B = 10, which picks latent 1
    where ``regrets`` says 1 (its regret difference to exhaustive at B = 10 per level)."""
    from benchmarks import selection_budget as sb

    def choices(r):
        return {f"{s}-{b}": {"selected": int(r and s == "halving" and b == 10),
                             "episodes": [b // 2, b - b // 2], "spent": b}
                for s in sb.STRATEGIES for b in sb.BUDGETS}

    levels = [{"level": float(i), **{mode: {"oracle_means": [0.0, -1.0],
                                            "reported_means": [0.0, -1.0],
                                            "choices": choices(r)} for mode in sb.MODES}}
              for i, r in enumerate(regrets)]
    return {"run": run, "method": "smerl", "seed": int(run[-1]), "condition": condition,
            "levels": levels}


def test_selection_regret_cis_resample_whole_runs_not_levels():
    """benchmarks/selection_budget.py: a run's regret difference is its mean over its levels,
    and the paired bootstrap resamples runs: three runs with the same mean have a zero-width
    CI, though their levels differ (resampling (run, level) pairs would spread it)."""
    from benchmarks import selection_budget as sb
    from smerl_dmc import report

    per_run = {0: [1, 0, 1, 0], 1: [0, 1, 0, 1], 2: [1, 1, 0, 0]}
    jobs = [_selection_job(f"smerl-s{s}", "c", r) for s, r in per_run.items()]
    d = sb.summarise(jobs)["stochastic/smerl/halving-10"]["regret_minus_baseline"]
    assert d["mean"] == 0.5 and d["ci95"] == [0.5, 0.5]
    assert d["baseline"] == "exhaustive-10" and d["unit"] == "run" and d["runs"] == 3
    assert [r["value"] for r in d["per_run"]] == [0.5, 0.5, 0.5]
    levels = [x for r in per_run.values() for x in r]
    lo, hi = report.bootstrap_ci(levels, n_boot=sb.BOOT_REPS, seed=sb.BOOT_SEED,
                                 strata=[s for s in per_run for _ in range(4)])
    assert lo < 0.5 < hi  # what resampling levels within each run gave
    # runs differ: the CI of three runs is their [min, max]; a run's value weighs its
    # conditions by their level counts (its mean over all its levels)
    jobs = [_selection_job("smerl-s0", "c", [0, 0]), _selection_job("smerl-s0", "d", [1, 1]),
            _selection_job("smerl-s1", "c", [1, 1]), _selection_job("smerl-s1", "d", [1, 1]),
            _selection_job("smerl-s2", "c", [1, 0]), _selection_job("smerl-s2", "d", [0, 0])]
    jobs[1]["levels"] *= 3  # condition d of run 0: six levels
    summary = sb.summarise(jobs)
    d = summary["deterministic/smerl/halving-10"]["regret_minus_baseline"]
    assert [r["value"] for r in d["per_run"]] == [0.75, 1.0, 0.25]
    assert d["per_run"][0]["level_means"] == {"c": 0.0, "d": 1.0}
    assert d["ci95"] == [0.25, 1.0] and d["mean"] == pytest.approx(2 / 3)
    text = sb.table(summary)
    assert "the run as the unit" in text and "1 − 2·0.5^3 = 75%, not 95%" in text
    assert ("| deterministic | SMERL | halving | +0.000 [+0.000, +0.000] | "
            "+0.667 [+0.250, +1.000] |") in text
    # one run: its value alone, no interval
    one = sb.summarise(jobs[:2])
    d = one["deterministic/smerl/halving-10"]["regret_minus_baseline"]
    assert d["runs"] == 1 and d["ci95"] is None
    text = sb.table(one)
    assert "| deterministic | SMERL | halving | +0.000 | +0.750 | +0.000 | +0.000 |" in text
    assert "intervals need ≥ 2 runs" in text
    json.dumps(one)
