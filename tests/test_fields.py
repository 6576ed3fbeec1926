"""A config dataclass's annotations say what each field holds: checked and parsed from them."""

from __future__ import annotations

import dataclasses
import re

import pytest

from agents import DiversityConfig, RarlConfig, method_config
from launchers import common, configs
from smerl_dmc import fields


@dataclasses.dataclass
class Example:
    steps: int = 1
    rate: float = 0.5
    on: bool = False
    name: str = "a"
    cap: int | None = None
    sizes: tuple[int, ...] = (8,)
    keys: tuple[str, ...] | None = None


def test_kinds_come_from_the_annotations():
    k = fields.kinds(Example)
    assert k["steps"] == fields.Kind(int) and k["cap"] == fields.Kind(int, optional=True)
    assert k["sizes"] == fields.Kind(int, sequence=True)
    assert k["keys"] == fields.Kind(str, sequence=True, optional=True)
    assert list(k) == [f.name for f in dataclasses.fields(Example)]


@pytest.mark.parametrize("text, field, value", [
    ("1e3", "steps", 1000), ("1_000", "steps", 1000), ("2", "rate", 2.0), ("yes", "on", True),
    ("none", "cap", None), ("Null", "cap", None), ("7", "cap", 7), ("64,64", "sizes", (64, 64)),
    ("(8, 16)", "sizes", (8, 16)), ("[4]", "sizes", (4,)), ("obs,goal", "keys", ("obs", "goal")),
    ("none", "keys", None), ("b", "name", "b"),
])
def test_text_parses_by_the_fields_kind(text, field, value):
    parsed = fields.parse(text, fields.kinds(Example)[field], field)
    assert parsed == value and type(parsed) is type(value)


@pytest.mark.parametrize("text, field, message", [
    ("2.5", "steps", "config.steps is an int; got '2.5'"),
    ("fast", "rate", "config.rate is a float; got 'fast'"),
    ("maybe", "on", "config.on is a bool; got 'maybe'"),
    ("lots", "cap", "config.cap is an int or none; got 'lots'"),
    ("a,b", "sizes", "config.sizes is a tuple of ints; got 'a,b'"),
    ("none", "steps", "config.steps is an int; got 'none'"),  # not optional: None is refused
])
def test_text_that_is_not_of_the_kind_is_one_line_naming_it(text, field, message):
    with pytest.raises(ValueError) as err:
        fields.parse(text, fields.kinds(Example)[field], field)
    assert str(err.value) == message


def test_values_are_checked_against_their_kind():
    k = fields.kinds(Example)
    assert fields.problem(3, k["steps"]) is None and fields.problem(True, k["steps"])
    assert fields.problem(1, k["rate"]) is None  # an integer is a number
    assert fields.problem(float("nan"), k["rate"]) == "a finite number"
    assert fields.problem(None, k["cap"]) is None and fields.problem(None, k["steps"])
    assert fields.problem([8, 8], k["sizes"]) is None
    assert fields.problem(("a",), k["sizes"]) == "integers"


def test_the_agent_configs_check_every_field_by_its_annotation():
    # a field of each kind, wrong: each named with the kind its annotation gives
    for bad, why in ((dict(num_latents=2.5), "(an integer)"), (dict(gate=1), "(True or False)"),
                     (dict(r_sac="x"), "(a finite number or None)"),
                     (dict(observation_keys=(1,)), "(strings or None)"),
                     (dict(device=3), "(a string)")):
        with pytest.raises(ValueError, match=r"invalid DiversityConfig values: .*"
                           + re.escape(why)):
            method_config("smerl", **bad)
    rarl = configs.agent_config("cheetah_goal", "rarl")
    with pytest.raises(ValueError, match=r"normalize_advantages=1 \(True or False\)"):
        RarlConfig.from_dict({**rarl, "normalize_advantages": 1})
    assert set(fields.kinds(DiversityConfig)) == {f.name for f in
                                                  dataclasses.fields(DiversityConfig)}


def test_agent_overrides_parse_by_the_annotation_others_by_the_current_value():
    config = configs.get_config("nav2d", "smerl")
    assert config.agent.r_sac is None  # an optional float: its current value says nothing
    common.apply_overrides(config, {"agent.r_sac": "-10", "agent.observation_keys": "a,b",
                                    "total_steps": "2e3"})
    assert config.agent.r_sac == -10.0 and isinstance(config.agent.r_sac, float)
    assert tuple(config.agent.observation_keys) == ("a", "b") and config.total_steps == 2000
    common.apply_overrides(config, {"agent.r_sac": "none"})
    assert config.agent.r_sac is None
    with pytest.raises(common.UserError, match="config.agent.target_entropy is a float or none"):
        common.apply_overrides(config, {"agent.target_entropy": "low"})
    rarl = configs.get_config("nav2d", "rarl")
    with pytest.raises(common.UserError, match="config.agent.max_kl is a float; got 'big'"):
        common.apply_overrides(rarl, {"agent.max_kl": "big"})
