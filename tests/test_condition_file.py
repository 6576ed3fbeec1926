"""Conditions of one's own: a small JSON file evaluated through launchers.evaluate, with the
exact passing cost of its worlds (tasks.detour) on nav2d."""

import json
import math
import os

import pytest
from committed_runs import copy_run

from launchers import common, evaluate
from tasks import perturbations

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMMITTED = os.path.join(ROOT, "results", "nav2d_paper", "smerl-s0")
needs_run = pytest.mark.skipif(
    not os.path.exists(os.path.join(COMMITTED, "checkpoints", "policy.pt")),
    reason="the committed nav2d paper-budget run is not in this checkout")

#: one post on the path, short of the barrier's place (its exact passing cost is solved in
#: tens of seconds; a two-post gap takes minutes)
POSTS = [{"center": [1.2, 1.2], "half_size": [0.15, 0.15]}]


def write(tmp_path, data, name="condition.json"):
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return str(path)


@needs_run
@pytest.mark.slow  # (the exact passing cost: a trajectory optimisation)
def test_a_world_of_ones_own_is_evaluated_with_its_exact_passing_cost(tmp_path):
    wd = copy_run(tmp_path)
    path = write(tmp_path, {"name": "posts", "options": {"boxes": POSTS}})
    condition = evaluate.read_condition_file(path, "nav2d")
    out = evaluate.evaluate(wd, condition, workers=1, progress=False)
    assert os.path.exists(os.path.join(wd, "eval", "posts.json"))
    assert out["condition"] == "posts" and out["perturbation"] is None
    assert out["levels"] == [0.0] and len(out["per_level"]) == 1
    assert out["condition_file"]["options"] == {"boxes": POSTS}
    ref = out["reference_returns"]
    # the posts cost something to pass, and never more than the free path gains
    assert ref["passing_optimum"][0] < ref["train_optimum"]
    assert ref["train_optimum"] == pytest.approx(perturbations.NAV2D_OPTIMAL_RETURN, abs=1e-3)


@needs_run
@pytest.mark.slow  # (three trajectory optimisations)
def test_the_barrier_from_the_default_start_costs_what_the_stored_grid_says(tmp_path):
    wd = copy_run(tmp_path)
    path = write(tmp_path, {"name": "barrier_one", "perturbation": "barrier",
                            "levels": [0.1], "options": {"side": "-"}})
    out = evaluate.evaluate(wd, evaluate.read_condition_file(path, "nav2d"), workers=1,
                            progress=False)
    stored = perturbations.BarrierPerturbation.reference_returns([0.1])
    for got, want in zip(out["reference_returns"]["passing_optimum"],
                         stored["passing_optimum"], strict=True):
        assert got == pytest.approx(want, abs=2e-3)
    # from a displaced start the barrier stays where it is and the cost is solved from there
    path = write(tmp_path, {"name": "barrier_moved", "perturbation": "barrier",
                            "levels": [0.1], "options": {"side": "-", "start": [0.6, 0.0]}})
    moved = evaluate.evaluate(wd, evaluate.read_condition_file(path, "nav2d"), workers=1,
                              progress=False)
    ref = moved["reference_returns"]
    assert not math.isclose(ref["passing_optimum"][0], stored["passing_optimum"][0],
                            abs_tol=1e-2)
    assert ref["passing_optimum"][0] <= ref["train_optimum"]


@pytest.mark.parametrize("data, message", [
    ([1, 2], "expected a JSON object"),
    ({"name": "x", "level": [1]}, "unknown key(s) level"),
    ({"name": "barrier_plus"}, "'barrier_plus' is a condition of the nav2d protocol"),
    ({"name": "a/b"}, "'name' must be a file name"),
    ({"name": "x", "perturbation": "force"}, "nav2d has no perturbation 'force'"),
    ({"name": "x", "levels": [0.1]}, "'levels' needs a 'perturbation'"),
    ({"name": "x", "perturbation": "barrier", "levels": []}, "non-empty list of numbers"),
    ({"name": "x", "options": {"robot": "gym"}}, "option 'robot' is the run's"),
])
def test_a_bad_condition_file_is_one_error_naming_it(tmp_path, data, message):
    path = write(tmp_path, data)
    with pytest.raises(common.UserError) as e:
        evaluate.read_condition_file(path, "nav2d")
    assert path in str(e.value) and message in str(e.value)


@needs_run
@pytest.mark.parametrize("options, message", [
    ({"boxes": [{"center": [0.0, 0.0], "half_size": [0.3, 0.3]}]}, "start"),
    ({"boxes": [{"centre": [1, 1], "half_size": [0.3, 0.3]}]}, "unknown key(s) centre"),
    ({"nope": 1}, "nope"),
])
def test_a_world_that_cannot_be_built_is_refused_before_any_episode(tmp_path, options,
                                                                      message):
    wd = copy_run(tmp_path)
    path = write(tmp_path, {"name": "bad", "options": options})
    with pytest.raises(common.UserError) as e:
        evaluate.evaluate(wd, evaluate.read_condition_file(path, "nav2d"), workers=1,
                          progress=False)
    assert path in str(e.value) and message in str(e.value)
    assert not os.path.exists(os.path.join(wd, "eval", "bad.json"))
