"""The types and ranges of config values for the config check (`nebp_lightning.schema`): whether a value fits
a type annotation, a number's range (`Limit`), and both in words, as the one-line errors name them."""

from __future__ import annotations

import math
import types
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import PurePath
from typing import Any, ForwardRef, Literal, TypeVar, Union, get_args, get_origin

@dataclass(frozen=True)
class Limit:
    """The range of a number: low / high bounds, each closed unless *_open; note explains a special value."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    note: str = ""

    def holds(self, value: float) -> bool:
        if isinstance(value, float) and math.isnan(value):
            return False
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return self.high is None or (value < self.high if self.high_open else value <= self.high)

    def __str__(self) -> str:
        if self.low is not None and self.high is not None:
            left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
            text = f"in {left}{_number(self.low)}, {_number(self.high)}{right}"
        elif self.low is not None:
            text = ("positive" if self.low == 0 else f"above {_number(self.low)}") if self.low_open else \
                ("non-negative" if self.low == 0 else f"at least {_number(self.low)}")
        else:
            text = f"below {_number(self.high)}" if self.high_open else f"at most {_number(self.high)}"
        return f"{text} ({self.note})" if self.note else text


POSITIVE = Limit(0, low_open=True)
NON_NEGATIVE = Limit(0)
AT_LEAST_ONE = Limit(1)
UNIT = Limit(0, 1)


def limited(default: Any, limit: Limit) -> Any:
    """A dataclass field with a range."""
    return field(default=default, metadata={"limit": limit})


def accepts(annotation: Any, value: Any) -> bool:
    """Whether a config value (plain: None, bool, int, float, str, list, dict) fits a type annotation. Numbers
    pass for float, integral numbers for int; a class other than the builtins takes what a config can give
    for it (a node with `_target_`); an annotation this does not know (a forward reference) takes anything."""
    if annotation is Any or isinstance(annotation, (TypeVar, ForwardRef, str)):
        return True
    if annotation is None or annotation is type(None):
        return value is None
    origin, args = get_origin(annotation), get_args(annotation)
    if origin in (Union, types.UnionType):
        return any(accepts(arg, value) for arg in args)
    if origin is Literal:
        return any(value == choice and type(value) is type(choice) for choice in args)
    if annotation is bool:
        return isinstance(value, bool)
    if annotation is int:
        return _is_number(value) and math.isfinite(value) and float(value).is_integer()
    if annotation is float:
        return _is_number(value)
    if annotation is str:
        return isinstance(value, str)
    container = origin or annotation
    if isinstance(container, type) and issubclass(container, PurePath):
        return isinstance(value, str)
    if container in (list, tuple, set, frozenset, Sequence, Iterable):
        if not isinstance(value, (list, tuple)):
            return False
        if container is tuple and args and args[-1] is not Ellipsis:
            return len(value) == len(args) and all(accepts(a, v) for a, v in zip(args, value))
        return not args or all(accepts(args[0], v) for v in value)
    if container in (dict, Mapping):
        return isinstance(value, dict) and (len(args) < 2 or all(accepts(args[1], v) for v in value.values()))
    if container is Callable:
        return isinstance(value, dict) and "_target_" in value
    if isinstance(annotation, type):
        return isinstance(value, annotation) or (isinstance(value, dict) and "_target_" in value)
    return True


def list_choices(annotation: Any) -> tuple | None:
    """The allowed elements of a list of Literal values (`Sequence[Literal['a', 'b']]`, or null), else None."""
    origin, args = get_origin(annotation), get_args(annotation)
    if origin in (Union, types.UnionType):
        return next((choices for arg in args if (choices := list_choices(arg)) is not None), None)
    if origin in (list, tuple, Sequence, Iterable) and args and get_origin(args[0]) is Literal:
        return get_args(args[0])
    return None


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


_PLURAL = {bool: "booleans", int: "integers", float: "numbers", str: "strings"}


def describe(annotation: Any) -> str:
    """What an annotation allows, in words: 'an integer or null', "one of 'a', 'b'"."""
    if annotation is None or annotation is type(None):
        return "null"
    origin, args = get_origin(annotation), get_args(annotation)
    if origin in (Union, types.UnionType):
        parts = [describe(arg) for arg in args if arg is not type(None)]
        return " or ".join(dict.fromkeys(parts + (["null"] if type(None) in args else [])))
    if origin is Literal:
        return "one of " + ", ".join(show(choice) for choice in args)
    words = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    if annotation in words:
        return words[annotation]
    container = origin or annotation
    if isinstance(container, type) and issubclass(container, PurePath):
        return "a path"
    if container in (list, tuple, set, frozenset, Sequence, Iterable):
        if container is tuple and args and args[-1] is not Ellipsis:
            return f"a list of {len(args)} values"
        if args and get_origin(args[0]) is Literal:
            return "a list of " + ", ".join(show(choice) for choice in get_args(args[0]))
        return f"a list of {_PLURAL.get(args[0], 'values')}" if args else "a list"
    if container in (dict, Mapping):
        return "a mapping"
    if container is Callable:
        return "a component (a node with _target_)"
    if isinstance(annotation, type):
        return f"a {annotation.__name__} (a node with _target_)"
    return "any value"


def show(value: Any) -> str:
    """A config value as it is typed on the command line."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, str):
        return repr(value) if value == "" or any(c in value for c in " ,=[]{}") else value
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(show(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}:{show(v)}" for k, v in value.items()) + "}"
    return repr(value) if isinstance(value, float) else str(value)


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else str(value)
