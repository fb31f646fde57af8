"""``vep <command> --help``'s list of config keys, generated from the config dataclasses:
each key's dotted name, its default and one line of meaning from the field's docs."""

from __future__ import annotations

import ast
import copy
import dataclasses
import functools
import inspect
import io
import re
import textwrap
import tokenize
from typing import Any

import yaml

__all__ = ["HELP_TITLE", "config_help", "config_help_text", "merge_sections"]


def merge_sections(into: dict[str, Any], update: dict[str, Any]) -> None:
    """Deep-merge ``update`` into ``into``: a section given in part keeps its other defaults;
    an empty section (``diagnostics: {}``) empties it."""
    for key, value in update.items():
        if isinstance(value, dict) and value and isinstance(into.get(key), dict):
            merge_sections(into[key], value)
        else:
            into[key] = value


@functools.cache
def _field_docs(cls: type) -> dict[str, tuple[str, dict[str, str]]]:
    """What the source of the dataclass ``cls`` says of each field it defines: ``{name:
    (meaning, {sub-key: meaning})}``, from (first found) the attribute docstring under the
    field, ``#:`` comment lines above it, or a comment at the end of its line. Empty where
    the source cannot be read (a class made at run time, a frozen install)."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
        tree = ast.parse(source)
        comments = {tok.start[0]: tok.string for tok in tokenize.generate_tokens(io.StringIO(source).readline)
                    if tok.type == tokenize.COMMENT}
    except (OSError, TypeError, SyntaxError, tokenize.TokenError):
        return {}
    node = next((n for n in tree.body if isinstance(n, ast.ClassDef)), None)
    if node is None:
        return {}
    docs: dict[str, tuple[str, dict[str, str]]] = {}
    body = node.body
    for i, stmt in enumerate(body):
        if not (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)):
            continue
        text = ""
        after = body[i + 1] if i + 1 < len(body) else None
        if (isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)):
            text = inspect.cleandoc(after.value.value)
        if not text:  # "#:" lines right above the field
            above, line = [], stmt.lineno - 1
            while comments.get(line, "").startswith("#:"):
                above.insert(0, comments[line][2:].strip())
                line -= 1
            text = "\n".join(above)
        if not text:  # a comment closing the field's last line
            text = comments.get(stmt.end_lineno or stmt.lineno, "").lstrip("#:").strip()
        docs[stmt.target.id] = _split_doc(text)
    return docs


def _split_doc(text: str) -> tuple[str, dict[str, str]]:
    """A field's doc as its meaning (the first paragraph, on one line) and the meanings of a
    section's keys (a Google-style ``Keys:`` block: ``name: meaning`` lines, continued by
    deeper-indented lines)."""
    paragraphs = re.split(r"\n\s*\n", text.strip(), maxsplit=1)
    meaning = " ".join(paragraphs[0].split()) if paragraphs[0] and not paragraphs[0].startswith("Keys:") else ""
    keys: dict[str, str] = {}
    block = re.search(r"^Keys:[ \t]*\n((?:[ \t]+\S.*(?:\n|$)|[ \t]*\n)+)", text, flags=re.MULTILINE)
    if block:
        lines = textwrap.dedent(block.group(1)).splitlines()
        current = None
        for line in lines:
            match = re.match(r"^([\w.-]+)\s*:\s*(.*)$", line)
            if match and not line[:1].isspace():
                current = match.group(1)
                keys[current] = match.group(2).strip()
            elif current is not None and line.strip():
                keys[current] = f"{keys[current]} {line.strip()}".strip()
    return meaning, keys


def _field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return copy.deepcopy(f.default)
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _merged(default: Any, given: Any) -> Any:
    if isinstance(default, dict) and isinstance(given, dict):
        out = copy.deepcopy(default)
        merge_sections(out, copy.deepcopy(given))
        return out
    return given


_SECTION = object()  # the default of a key whose keys follow on their own lines


def config_help(cls: type, *, prefix: str = "", defaults: dict[str, Any] | None = None) -> list[tuple[str, Any, str]]:
    """``(dotted key, default, meaning)`` for every key of the dataclass config ``cls``.

    A field's meaning is ``field(metadata={"help": ...})``, else its attribute docstring
    (the string right under the field; its first paragraph), else ``#:`` comment lines
    above the field, else a comment at the end of its line; ``""`` when it has none. A
    section (a field whose default is a non-empty mapping) is followed by one entry per key
    of that mapping, documented by ``metadata={"keys": {...}}`` or a ``Keys:`` block in its
    docstring. ``metadata={"schema": OtherConfig}`` says that a section's keys are the
    fields of the dataclass ``OtherConfig`` (listed recursively with their defaults, those
    of the section's own default first; ``metadata["omit"]`` names keys to leave out).
    ``defaults`` overrides the fields' defaults (a mapping of key to value).
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"config_help takes a dataclass, got {cls!r}.")
    docs: dict[str, tuple[str, dict[str, str]]] = {}
    for klass in reversed(cls.__mro__):  # fields inherited from a base are documented there
        if dataclasses.is_dataclass(klass):
            docs.update(_field_docs(klass))
    defaults = defaults or {}
    entries: list[tuple[str, Any, str]] = []
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        default = _field_default(f)
        if f.name in defaults:
            default = _merged(default, defaults[f.name])
        meaning, key_docs = docs.get(f.name, ("", {}))
        meaning = str(f.metadata.get("help", meaning))
        key_docs = {**key_docs, **dict(f.metadata.get("keys", {}))}
        schema = f.metadata.get("schema")
        if schema is not None:
            entries.append((key, _SECTION, meaning))
            omit = tuple(f"{key}.{name}" for name in f.metadata.get("omit", ()))
            sub = config_help(schema, prefix=f"{key}.", defaults=default if isinstance(default, dict) else None)
            entries += [e for e in sub if not any(e[0] == o or e[0].startswith(f"{o}.") for o in omit)]
        elif isinstance(default, dict) and default:
            entries.append((key, _SECTION, meaning))
            entries += [(f"{key}.{sub}", value, key_docs.get(str(sub), "")) for sub, value in default.items()]
        else:
            entries.append((key, default, meaning))
    return entries


def _plain(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def _render(value: Any) -> str:
    """``value`` as it would be written in a ``key=value`` override (YAML flow style)."""
    if value is _SECTION:
        return "{...}"
    if value is dataclasses.MISSING:
        return "(required)"
    text = yaml.safe_dump(_plain(value), default_flow_style=True, width=2**31, sort_keys=False).strip()
    return text.removesuffix("...").strip()


HELP_TITLE = "config keys (key=value overrides, dotted keys reach sections; values are YAML):"


def config_help_text(cls: type, *, title: str | None = HELP_TITLE) -> str:
    """:func:`config_help` as text: a title line, then one line per key, its dotted name,
    its default (as written in an override) and its meaning."""
    entries = [(key, _render(default), meaning) for key, default, meaning in config_help(cls)]
    key_width = min(max((len(k) for k, _, _ in entries), default=0), 32)
    default_width = min(max((len(d) for _, d, _ in entries), default=0), 24)
    lines = [title] if title else []
    for key, default, meaning in entries:
        lines.append(f"  {key:<{key_width}}  {default:<{default_width}}  {meaning}".rstrip())
    return "\n".join(lines)
