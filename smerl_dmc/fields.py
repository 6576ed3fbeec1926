"""The kind of value each field of a config dataclass takes, read from its annotations.

A config dataclass's annotations (``alpha: float``, ``r_sac: float | None``,
``hidden_sizes: tuple[int, ...]``) are the one statement of what each field holds: ``kinds``
reads them, ``problem`` checks a value against its kind (what the dataclass's own validation
uses) and ``parse`` turns command-line text into a value of the kind (what ``--config.agent.X``
overrides use). A field added to the dataclass is checked and parsed with no table to edit.

Kinds: ``bool``, ``int``, ``float``, ``str``, and tuples of one of them (``tuple[int, ...]``),
each possibly optional (``| None``). Ranges (a learning rate > 0) stay the dataclass's own
checks: they are not types.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import math
import numbers
import types
import typing
from typing import Any

_BASES = (bool, int, float, str)
NONE_WORDS = ("none", "null")


@dataclasses.dataclass(frozen=True)
class Kind:
    """What one field holds: ``base`` (bool, int, float or str), or a tuple of ``base``
    (``sequence``), or, with ``optional``, also None."""

    base: type
    sequence: bool = False
    optional: bool = False

    def describe(self) -> str:
        """What a valid value is: 'an integer', 'a finite number or None', 'integers', ...
        (the words of a config's validation errors)."""
        one = {bool: "True or False", int: "an integer", float: "a finite number",
               str: "a string"}[self.base]
        many = {bool: "booleans", int: "integers", float: "finite numbers",
                str: "strings"}[self.base]
        text = many if self.sequence else one
        return text + " or None" if self.optional else text

    def type_name(self) -> str:
        """'an int', 'a float or none', 'a tuple of ints', ... (the words of a parse error:
        what to type)."""
        one = {bool: "a bool", int: "an int", float: "a float", str: "a string"}[self.base]
        many = {bool: "bools", int: "ints", float: "floats", str: "strings"}[self.base]
        text = f"a tuple of {many}" if self.sequence else one
        return text + " or none" if self.optional else text


def _kind(annotation, where: str) -> Kind:
    optional = False
    args = typing.get_args(annotation)
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        rest = [a for a in args if a is not type(None)]
        if len(rest) != 1 or len(rest) == len(args):
            raise TypeError(f"{where}: only 'X | None' unions are config kinds, got {annotation}")
        optional, annotation = True, rest[0]
        args = typing.get_args(annotation)
    if typing.get_origin(annotation) is tuple:
        if len(args) != 2 or args[1] is not Ellipsis or args[0] not in _BASES:
            raise TypeError(f"{where}: tuples must be tuple[X, ...] of bool, int, float or "
                            f"str, got {annotation}")
        return Kind(args[0], sequence=True, optional=optional)
    if annotation not in _BASES:
        raise TypeError(f"{where}: {annotation} is not a config kind (bool, int, float, str, "
                        "tuple[X, ...], each possibly | None)")
    return Kind(annotation, optional=optional)


@functools.cache
def kinds(cls) -> dict[str, Kind]:
    """``{field name: Kind}`` of the dataclass ``cls``, in field order."""
    hints = typing.get_type_hints(cls)
    return {f.name: _kind(hints[f.name], f"{cls.__name__}.{f.name}")
            for f in dataclasses.fields(cls)}


def _is_one(value, base: type) -> bool:
    if base is bool:
        return isinstance(value, bool)
    if base is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if base is float:
        return (isinstance(value, numbers.Real) and not isinstance(value, bool)
                and math.isfinite(value))
    return isinstance(value, str)


def problem(value, kind: Kind) -> str | None:
    """None when ``value`` is of ``kind``; otherwise what it should be (``Kind.describe``).
    A float field takes any finite real number (an integer too); NaN and infinity are refused
    (a NaN R_SAC would shut SMERL's gate for good)."""
    if value is None and kind.optional:
        return None
    if kind.sequence:
        ok = isinstance(value, (tuple, list)) and all(_is_one(v, kind.base) for v in value)
    else:
        ok = _is_one(value, kind.base)
    return None if ok else kind.describe()


def _parse_one(text: str, base: type):
    text = text.strip()
    if base is bool:
        low = text.lower()
        if low in ("1", "true", "yes"):
            return True
        if low in ("0", "false", "no"):
            return False
        raise ValueError
    if base is int:
        try:
            return int(text.replace("_", ""))
        except ValueError:
            as_float = float(text)  # '1e5' is an integer; '2.5' is not (ValueError)
            if not as_float.is_integer():
                raise ValueError from None
            return int(as_float)
    if base is float:
        return float(text)  # ('nan' and 'inf' parse: the config's own check refuses them)
    return text


def parse(text: str, kind: Kind, key: str) -> Any:
    """Command-line ``text`` as a value of ``kind``: '1e5' for an int, 'none' (or 'null') for
    an optional field, '64,64' or '(64, 64)' or '[64]' for a tuple. ValueError in one line
    ('config.agent.alpha is a float; got 'abc''), naming ``key``, when the text is not one."""
    if kind.optional and text.strip().lower() in NONE_WORDS:
        return None
    try:
        if not kind.sequence:
            return _parse_one(text, kind.base)
        try:
            items = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            items = [v for v in text.split(",") if v.strip()]
        if not isinstance(items, (tuple, list)):
            items = [items]
        return tuple(v if _is_one(v, kind.base) else _parse_one(str(v), kind.base)
                     for v in items)
    except ValueError:
        raise ValueError(f"config.{key} is {kind.type_name()}; got {text!r}") from None
