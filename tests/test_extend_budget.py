"""A finished run continued to a larger budget from its kept checkpoint (``launchers.train
--extend``) equals a run trained to that budget in one piece: so a grid trained at a reduced
budget can be taken to the paper's later without retraining."""

import json
import os

import pytest
import torch

from benchmarks import fingerprint
from launchers import common, configs, train

SHORT = {"checkpoint_every": "200", "log_every": "200", "final_episodes": "1",
         "r_sac_episodes": "1", "agent.learning_starts": "100"}


def config_for(method, total_steps, **extra):
    config = configs.get_config("nav2d", method)
    values = {**SHORT, "total_steps": str(total_steps), **extra}
    return common.apply_overrides(config, values)


def digest(workdir):
    with open(os.path.join(workdir, "final.json")) as f:
        final = fingerprint._strip(json.load(f))
    policy = torch.load(os.path.join(workdir, "checkpoints", "policy.pt"), map_location="cpu",
                        weights_only=False)
    return {"metrics": fingerprint._metrics_rows(workdir), "final": final,
            "policy": fingerprint._tensors(fingerprint._without_config(policy))}


@pytest.mark.parametrize("method, extra", [("smerl", {"agent.r_sac": "-6.5"}), ("sac", {})])
def test_a_run_extended_to_a_larger_budget_equals_one_trained_to_it(tmp_path, method, extra):
    whole, piece = str(tmp_path / "whole"), str(tmp_path / "piece")
    train.train(config_for(method, 1000, **extra), whole, progress=False)
    train.train(config_for(method, 600, **extra), piece, progress=False)
    with open(os.path.join(piece, "final.json")) as f:
        short = json.load(f)
    assert short["env_steps"] == 600
    train.extend(train.extend_config(piece, {"total_steps": "1000"}), piece, progress=False)
    assert digest(piece) == digest(whole)
    # the 600-step results are kept beside the new ones
    with open(os.path.join(piece, "final.600.json")) as f:
        assert json.load(f) == short
    assert os.path.exists(os.path.join(piece, "checkpoints", "policy.600.pt"))
    with open(os.path.join(piece, "config.json")) as f:
        assert json.load(f)["total_steps"] == 1000


def test_extend_refuses_what_it_cannot_continue(tmp_path):
    wd = str(tmp_path / "run")
    with pytest.raises(common.UserError, match="has no final.json"):
        train.extend_config(wd, {"total_steps": "1000"})
    train.train(config_for("sac", 400), wd, progress=False)
    for overrides, message in (({"total_steps": "400"}, "needs a budget above the run's"),
                               ({"total_steps": "200"}, "needs a budget above the run's"),
                               ({"total_steps": "800", "seed": "1"}, "no other override"),
                               ({}, "takes --config.total_steps=N")):
        with pytest.raises(common.UserError, match=message):
            train.extend_config(wd, overrides)
    os.unlink(os.path.join(wd, "checkpoints", "latest.pt"))
    with pytest.raises(common.UserError, match="cannot be extended"):
        train.extend_config(wd, {"total_steps": "800"})


def test_reproduce_budget_scales_with_each_methods_budget_factor():
    """--budget=300000 gives every method 300k env steps and RARL its 5x, 1.5M."""
    from launchers import reproduce

    methods = ("sac", "smerl", "sac_diayn", "rarl")
    out = reproduce.training_overrides("walker_velocity", methods, {}, {}, budget=300_000)
    assert {m: out[m]["total_steps"] for m in methods} == {
        "sac": "300000", "smerl": "300000", "sac_diayn": "300000", "rarl": "1500000"}
    # without it, the paper's budget
    paper = reproduce.training_overrides("walker_velocity", methods, {}, {})
    assert all("total_steps" not in paper[m] for m in methods)
    with pytest.raises(common.UserError, match="both set the budget"):
        reproduce.training_overrides("walker_velocity", methods, {}, {"total_steps": "5"},
                                     budget=300_000)
    with pytest.raises(common.UserError, match="out of range"):
        reproduce.training_overrides("walker_velocity", methods, {}, {}, budget=0)
