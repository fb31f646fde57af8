"""Type checks of config values: a value against its dataclass field's annotation, or a
section's setting against its default, with messages that name the key; and the keys of a
section against the keyword arguments of what it configures."""

from __future__ import annotations

import collections.abc
import dataclasses
import difflib
import inspect
import numbers
import types
import typing
from typing import Any

__all__ = ["accepted_keywords", "check_fields", "check_keywords", "check_like", "check_type", "closest"]


def _describe(annotation: Any) -> str:
    """``annotation`` in words: "an integer", "a number or null", ..."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(annotation))
    if origin is typing.Literal:
        return f"one of {list(typing.get_args(annotation))}"
    base = origin or annotation
    names = {
        type(None): "null",
        bool: "true or false",
        int: "an integer",
        float: "a number",
        str: "a string",
        list: "a list",
        tuple: "a list",
        dict: "a mapping",
    }
    if base in names:
        return names[base]
    return f"a {getattr(base, '__name__', base)}"


def _fits(value: Any, annotation: Any, key: str) -> bool:
    """Whether ``value`` fits ``annotation``; element types of lists are checked too
    (raising, with the element's key, where one does not fit)."""
    if annotation is Any or annotation is object:
        return True
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        return any(_fits_quietly(value, a) for a in args)
    if origin is typing.Literal:
        return value in args
    if annotation is type(None) or annotation is None:
        return value is None
    if annotation is bool:
        return isinstance(value, bool)
    if annotation is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if annotation is float:  # an integer is a fine float
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if annotation is str:
        return isinstance(value, str)
    base = origin or annotation
    if base in (list, tuple, collections.abc.Sequence):
        if not isinstance(value, (list, tuple)):
            return False
        homogeneous = base is not tuple or (len(args) == 2 and args[1] is Ellipsis)
        element = args[0] if args and homogeneous else Any
        for i, item in enumerate(value):
            check_type(f"{key}[{i}]", item, element)
        return True
    if base in (dict, collections.abc.Mapping):
        return isinstance(value, dict)
    if isinstance(base, type):
        return isinstance(value, base)
    return True  # an annotation this check does not know: left to the class's validate


def _fits_quietly(value: Any, annotation: Any) -> bool:
    try:
        return _fits(value, annotation, "")
    except ValueError:
        return False


def _refuse(key: str, value: Any, expected: str) -> ValueError:
    return ValueError(f"{key} must be {expected}, got {value!r} ({type(value).__name__}).")


def check_type(key: str, value: Any, annotation: Any) -> None:
    """Raise ``ValueError("<key> must be <type>, got <value> (<type name>)")`` unless
    ``value`` fits ``annotation`` (``int``, ``float`` (an int is fine), ``bool``, ``str``,
    ``list[X]``, ``dict``, ``X | None``, ``Literal``...). ``True`` is not an integer."""
    if not _fits(value, annotation, key):
        raise _refuse(key, value, _describe(annotation))


def check_like(key: str, value: Any, default: Any) -> None:
    """Check a section's setting against its default: a number, string or boolean default
    wants a value of that kind (an integer for an integer, a number for a float); a mapping
    default wants a mapping, whose known settings are checked the same way."""
    if isinstance(default, bool):
        check_type(key, value, bool)
    elif isinstance(default, numbers.Integral):
        check_type(key, value, int)
    elif isinstance(default, numbers.Real):
        check_type(key, value, float)
    elif isinstance(default, str):
        check_type(key, value, str)
    elif isinstance(default, dict) and default:
        check_type(key, value, dict)
        for sub, sub_default in default.items():
            if sub in value:
                check_like(f"{key}.{sub}", value[sub], sub_default)


def check_fields(config: Any, prefix: str = "") -> None:
    """Check every field of the dataclass instance ``config`` against its annotation
    (``prefix`` starts each key in the messages, e.g. ``"ppo."``)."""
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        if f.name in hints:
            check_type(f"{prefix}{f.name}", getattr(config, f.name), hints[f.name])


def closest(name: Any, candidates: collections.abc.Iterable[Any]) -> str | None:
    """The candidate nearest to a mistyped ``name`` (``steps`` for ``step``), or None when none is close."""
    close = difflib.get_close_matches(str(name), [str(c) for c in candidates], n=1, cutoff=0.6)
    return close[0] if close else None


def accepted_keywords(target: Any, *, skip: collections.abc.Collection[str] = ()) -> list[str] | None:
    """The keyword arguments ``target`` accepts, in signature order: a class's ``__init__``
    followed along its bases for as long as each passes ``**kwargs`` on (as a sampler's
    ``**keys`` reach its base class); ``None`` when it takes any keyword (a ``**kwargs`` that
    ends nowhere known, or no signature to read). ``skip`` leaves out arguments the caller
    sets itself (a loss's ``encoder``)."""
    if isinstance(target, type):
        chain = [c.__dict__["__init__"] for c in target.__mro__ if "__init__" in c.__dict__ and c is not object]
    else:
        chain = [target]
    names: list[str] = []
    for function in chain:
        try:
            params = list(inspect.signature(function).parameters.values())
        except (TypeError, ValueError):
            return None
        if params and params[0].name == "self":
            params = params[1:]
        names += [p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
                  and p.name not in skip and p.name not in names]
        if not any(p.kind is p.VAR_KEYWORD for p in params):
            return names
    return None


def check_keywords(section: str, given: collections.abc.Iterable[str], target: Any, *, what: str,
                   skip: collections.abc.Collection[str] = ()) -> None:
    """Raise one ``ValueError`` line for every key of ``given`` that ``target`` does not take:
    ``<section>.<key>`` named, the accepted arguments listed, and the nearest one offered
    for a near miss (``steps`` for ``step``)."""
    accepted = accepted_keywords(target, skip=skip)
    if accepted is None:
        return
    unknown = [k for k in given if k not in accepted]
    if not unknown:
        return
    hints = []
    for key in unknown:
        near = closest(key, accepted)
        hints.append(f"{section}.{key}" + (f" (did you mean {section}.{near}?)" if near else ""))
    takes = ", ".join(accepted) if accepted else "no settings"
    raise ValueError(f"unknown setting{'s' if len(unknown) > 1 else ''} {', '.join(hints)}: {what} takes {takes}.")
