"""A config field of the wrong type is an InvalidInputError when the config is built, not an AttributeError later.

Every config dataclass calls ``check_types(self)`` first thing in its ``__post_init__``: each field's value is
checked against its annotation (int, float, bool, str, Path, Literal, Optional and other unions, Annotated, nested
dataclasses, tuples, lists and dicts of these). Ranges (positive, in [0, 1], ...) are the business of each config's
own checks (``verf.monitors.base.check_config``).
"""

from __future__ import annotations

import dataclasses
import numbers
import os
import sys
import types
import typing
from functools import lru_cache
from pathlib import PurePath
from typing import Any, Literal, Union

import numpy as np

from verf.errors import InvalidInputError

_UNION_TYPES: tuple = (Union, types.UnionType)


@lru_cache(maxsize=None)
def _field_types(cls: type) -> dict[str, Any]:
    """Each field's annotation, resolved; a field whose annotation cannot be resolved is not checked."""
    try:
        return typing.get_type_hints(cls, include_extras=True)
    except Exception:  # a forward reference that cannot be resolved: resolve field by field
        out: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if not isinstance(f.type, str):
                out[f.name] = f.type
                continue
            mod = sys.modules.get(cls.__module__)
            try:
                out[f.name] = eval(f.type, vars(mod) if mod else {}, dict(vars(typing)))  # noqa: S307 (own annotations)
            except Exception:
                pass
        return out


def _name(tp: Any) -> str:
    """An annotation in words: 'float', 'DISConfig, FarnebackConfig or RaftConfig', "one of 'dis', 'raft'"."""
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        return _name(typing.get_args(tp)[0])
    if origin in _UNION_TYPES:
        arms = [_name(a) for a in typing.get_args(tp)]
        return ", ".join(arms[:-1]) + " or " + arms[-1]
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if tp is type(None):
        return "None"
    if origin in (tuple, list, dict):
        args = typing.get_args(tp)
        inner = (_name(args[0]) if origin is not tuple or len(args) == 2 and args[1] is Ellipsis
                 else ", ".join(_name(a) for a in args)) if args else ""
        return f"a {origin.__name__}" + (f" of {inner}" if inner else "")
    return getattr(tp, "__name__", str(tp))


def matches(value: Any, tp: Any) -> bool:
    """Whether ``value`` is of the annotated type ``tp`` (unknown kinds of annotation: yes)."""
    if tp is Any or isinstance(tp, (str, typing.TypeVar)):
        return True
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        return matches(value, typing.get_args(tp)[0])
    if origin in _UNION_TYPES:
        return any(matches(value, a) for a in typing.get_args(tp))
    if origin is Literal:
        return any(value == a and type(value) is type(a) for a in typing.get_args(tp)) or (
            isinstance(value, str) and value in typing.get_args(tp))
    if tp is type(None) or tp is None:
        return value is None
    if tp is bool:
        return isinstance(value, (bool, np.bool_))
    if tp is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))
    if tp is float:
        return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))
    if tp is complex:
        return isinstance(value, numbers.Number) and not isinstance(value, (bool, np.bool_))
    if tp is str:
        return isinstance(value, str)
    if isinstance(tp, type) and issubclass(tp, PurePath):
        return isinstance(value, (str, os.PathLike))
    if origin in (tuple, list):
        if not isinstance(value, (tuple, list)):
            return False
        args = typing.get_args(tp)
        if not args:
            return True
        if origin is list or (len(args) == 2 and args[1] is Ellipsis):
            return all(matches(v, args[0]) for v in value)
        return len(value) == len(args) and all(matches(v, a) for v, a in zip(value, args))
    if origin is dict:
        if not isinstance(value, dict):
            return False
        args = typing.get_args(tp)
        return not args or all(matches(k, args[0]) and matches(v, args[1]) for k, v in value.items())
    if origin is not None:  # Callable, Sequence, ...: the container kind only where it is a class
        return isinstance(value, origin) if isinstance(origin, type) else True
    if isinstance(tp, type):
        return isinstance(value, tp)
    return True


def check_types(config: Any) -> None:
    """Raise InvalidInputError, naming the config, the field, the type it takes and the value given, when a field
    of the dataclass ``config`` holds a value its annotation does not allow."""
    cls = type(config)
    hints = _field_types(cls)
    for f in dataclasses.fields(cls):
        if f.name not in hints:
            continue
        v = getattr(config, f.name)
        if not matches(v, hints[f.name]):
            hint = ""
            if isinstance(v, str) and any(dataclasses.is_dataclass(a) for a in _arms(hints[f.name])):
                hint = " (a config object, e.g. DISConfig('fast'), not its name)"
            raise InvalidInputError(f"{cls.__name__}.{f.name} must be {_name(hints[f.name])}{hint}, got "
                                    f"{type(v).__name__} {v!r:.60}")


def _arms(tp: Any) -> list:
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        return _arms(typing.get_args(tp)[0])
    if origin in _UNION_TYPES:
        return [x for a in typing.get_args(tp) for x in _arms(a)]
    return [tp]


__all__ = ["check_types", "matches"]
