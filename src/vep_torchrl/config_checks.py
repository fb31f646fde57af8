"""Type checks of config values: a value against its dataclass field's annotation, or a
section's setting against its default, with messages that name the key; and the keys of a
section against the keyword arguments of what it configures; and bounds: finite numbers
(:func:`check_finite`), ranges with an upper bound the machine can honour
(:func:`check_number`, :func:`check_at_most`, :func:`check_threads`), and command-line
numbers (:func:`number_arg`)."""

from __future__ import annotations

import collections.abc
import dataclasses
import difflib
import inspect
import math
import numbers
import os
import types
import typing
from typing import Any

__all__ = [
    "MAX_COUNT",
    "MAX_SEED",
    "MAX_WIDTH",
    "accepted_keywords",
    "check_at_most",
    "check_fields",
    "check_finite",
    "check_keywords",
    "check_like",
    "check_like_defaults",
    "check_named_mapping",
    "check_number",
    "check_string_keys",
    "check_threads",
    "check_type",
    "closest",
    "keyword_defaults",
    "number_arg",
    "usable_cpus",
]

#: the most steps, frames, episodes or samples a count may name (10^9 steps is years of
#: training here; a larger number is a typo, or an int64 overflow waiting to happen)
MAX_COUNT = 10**9
#: the largest seed (torch and numpy take 64-bit ones; a larger one overflows)
MAX_SEED = 2**63 - 1
#: the widest layer (embedding, hidden width) a setting may ask for: 2^16 (an embedding of
#: 10^9 floats was a 12.5 TB allocation)
MAX_WIDTH = 1 << 16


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


def near_misses(unknown: collections.abc.Iterable[Any], known: collections.abc.Iterable[Any]) -> str:
    """`` Did you mean 'steps' for 'step'?`` for the unknown names with a close known one ('' if none)."""
    known = list(known)
    hints = [f"{near!r} for {key!r}" for key in unknown if (near := closest(key, known)) is not None]
    return f" Did you mean {', '.join(hints)}?" if hints else ""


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


def keyword_defaults(target: Any) -> dict[str, Any]:
    """The default of every keyword argument of ``target`` that has one (along a class's
    bases as :func:`accepted_keywords` follows them; the first found wins)."""
    if isinstance(target, type):
        chain = [c.__dict__["__init__"] for c in target.__mro__ if "__init__" in c.__dict__ and c is not object]
    else:
        chain = [target]
    out: dict[str, Any] = {}
    for function in chain:
        try:
            params = inspect.signature(function).parameters.values()
        except (TypeError, ValueError):
            break
        for p in params:
            if p.default is not p.empty and p.name not in out:
                out[p.name] = p.default
        if not any(p.kind is p.VAR_KEYWORD for p in params):
            break
    return out


def check_like_defaults(section: str, given: collections.abc.Mapping[str, Any], target: Any) -> None:
    """Check each setting of ``given`` against the default of ``target``'s keyword of that
    name (:func:`check_like`: a number for a float default, an integer for an integer one),
    and that every number in it is finite, naming ``<section>.<key>`` (``loss.margin=nan``
    is the string 'nan', which the loss compared with a number)."""
    defaults = keyword_defaults(target)
    for key, value in given.items():
        check_finite(f"{section}.{key}", value)
        if key in defaults and defaults[key] is not None and value is not None:  # null: the class's own "off"
            check_like(f"{section}.{key}", value, defaults[key])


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


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, else the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _nested(key: str, value: Any):
    """``(where, item)`` for ``value`` and everything inside its mappings and lists, named
    as a setting (``loss.margin``, ``collect.policy.weights[1]``), depth-first without
    recursion; a mapping comes before its entries."""
    stack = [(key, value)]
    while stack:
        where, item = stack.pop()
        yield where, item
        if isinstance(item, dict):
            stack.extend((f"{where}.{k}" if where else str(k), v) for k, v in item.items())
        elif isinstance(item, (list, tuple)):
            stack.extend((f"{where}[{i}]", v) for i, v in enumerate(item))


def check_finite(key: str, value: Any) -> None:
    """Raise ``ValueError("<key> must be a finite number, got nan.")`` where ``value``, or any
    number inside it (mappings and lists are walked, the element's key named:
    ``loss.margin``, ``collect.policy.weights[1]``), is NaN or infinite."""
    for where, item in _nested(key, value):
        if isinstance(item, float) and not math.isfinite(item):
            raise ValueError(f"{where} must be a finite number, got {item!r}.")


def check_string_keys(key: str, value: Any) -> None:
    """Raise ``ValueError("<key> has the key 0 (int): ...")`` where a mapping inside
    ``value`` (walked like :func:`check_finite`) has a key that is not text: YAML reads
    ``{0: 1}`` as an integer key, and settings are named by text."""
    for where, item in _nested(key, value):
        bad = [k for k in item if not isinstance(k, str)] if isinstance(item, dict) else []
        if bad:
            raise ValueError(f"{where} has the key {bad[0]!r} ({type(bad[0]).__name__}): settings are named by text; "
                             "write it as a quoted name or remove it.")


def check_named_mapping(what: str, spec: Any, usage: str) -> None:
    """Raise ``ValueError("<what> is a mapping of named settings, got <spec>: <usage>")``
    unless ``spec`` is a mapping whose keys are all text (a spec's ``kind`` and options)."""
    if not isinstance(spec, collections.abc.Mapping) or not all(isinstance(k, str) for k in spec):
        raise ValueError(f"{what} is a mapping of named settings, got {spec!r}: {usage}")


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _span(low: Any, high: Any, low_open: bool, high_open: bool) -> str:
    fmt = "{:,}".format
    if low is not None and high is not None:
        return f"in {'(' if low_open else '['}{fmt(low)}, {fmt(high)}{')' if high_open else ']'}"
    if low is not None:
        return f"{'>' if low_open else '>='} {fmt(low)}"
    if high is not None:
        return f"{'<' if high_open else '<='} {fmt(high)}"
    return ""


def check_number(key: str, value: Any, *, low: float | None = None, high: float | None = None, integer: bool = False,
                 low_open: bool = False, high_open: bool = False, null: bool = False, note: str = "") -> None:
    """Raise ``ValueError("<key> must be an integer in [1, 64]<note>, got <value>.")`` unless
    ``value`` is a finite number (an integer with ``integer``; ``None`` with ``null``)
    between ``low`` and ``high`` (closed, or open at ``low_open`` / ``high_open``);
    ``True`` is no number."""
    if value is None and null:
        return
    fits = _is_int(value) if integer else (_is_real(value) and math.isfinite(value))
    if fits:
        fits = ((low is None or (value > low if low_open else value >= low))
                and (high is None or (value < high if high_open else value <= high)))
    if not fits:
        kind = "an integer" if integer else "a finite number"
        span = _span(low, high, low_open, high_open)
        raise ValueError(f"{key} must be {kind}{' ' + span if span else ''}{note}{', or null' if null else ''}, got {value!r}.")


def check_at_most(key: str, value: Any, high: float, why: str = "") -> None:
    """Raise ``ValueError("<key> is at most <high> (<why>), got <value>.")`` where the number
    ``value`` exceeds ``high`` (the upper bound of a setting whose type and lower bound are
    checked elsewhere; a value of another type is left to that check)."""
    if _is_real(value) and value > high:
        raise ValueError(f"{key} is at most {high:,}{f' ({why})' if why else ''}, got {value!r}.")


def check_threads(key: str, value: Any) -> None:
    """``key`` (a torch thread count) is ``None`` or an integer from 1 to :func:`usable_cpus`
    (100,000 threads crashed torch, 1,000 crawled)."""
    check_number(key, value, low=1, integer=True, null=True)
    cpus = usable_cpus()
    check_at_most(key, value, cpus, f"the {cpus} CPU(s) this process may use; null: torch's default")


def number_arg(*, low: float | None = None, high: float | None = None, integer: bool = False, low_open: bool = False,
               high_open: bool = False, note: str = "") -> Any:
    """An argparse ``type`` reading a bounded, finite number (:func:`check_number`): argparse
    then reports ``argument --triplets: must be an integer in [0, 10,000,000], got '-5'``."""
    import argparse

    def read(text: str) -> float | int:
        value: Any = int(text) if integer else float(text)  # not a number: argparse's "invalid int value: 'x'"
        try:
            check_number("", value, low=low, high=high, integer=integer, low_open=low_open, high_open=high_open)
        except ValueError:
            kind = "an integer" if integer else "a finite number"
            span = _span(low, high, low_open, high_open)
            raise argparse.ArgumentTypeError(f"must be {kind}{' ' + span if span else ''}{note}, got {text!r}") from None
        return value

    read.__name__ = "int" if integer else "float"
    return read
