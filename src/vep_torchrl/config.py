"""Run configurations: dataclasses read from a YAML file plus ``key=value`` overrides."""

from __future__ import annotations

import copy
import dataclasses
import re
import typing
from pathlib import Path
from typing import Any

import yaml

from .config_checks import check_fields, check_finite, check_like, check_string_keys, check_type, near_misses
from .config_help import HELP_TITLE, config_help, config_help_text, merge_sections
from .files import read_text_bounded

__all__ = ["YamlConfig", "YamlSyntaxError", "check_fields", "check_like", "check_type", "config_help", "config_help_text"]


#: a config file larger than this is refused before it is read (configs are a few kB)
MAX_CONFIG_BYTES = 1 << 20
#: the most values a YAML text may stand for once its aliases are expanded
MAX_YAML_VALUES = 100_000


class _TooLarge(ValueError):
    """A YAML text that stands for too much (an alias bomb, an alias inside itself)."""


def _expanded_values(root: yaml.Node) -> int:
    """How many values ``root`` stands for with every alias written out, counted once per
    node (so a "billion laughs" costs its few lines, not its billion values); raises
    :class:`_TooLarge` past :data:`MAX_YAML_VALUES` or on an alias inside its own anchor."""
    sizes: dict[int, int] = {}
    open_nodes: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:  # depth-first without recursion: a deeply nested text cannot exhaust the stack
        node, children_done = stack.pop()
        if isinstance(node, yaml.MappingNode):
            children = [n for pair in node.value for n in pair]
        elif isinstance(node, yaml.SequenceNode):
            children = list(node.value)
        else:
            children = []
        if children_done:
            open_nodes.discard(id(node))
            sizes[id(node)] = 1 + sum(sizes[id(c)] for c in children)
            if sizes[id(node)] > MAX_YAML_VALUES:
                if len(sizes) >= MAX_YAML_VALUES:  # written out, not made by aliases: a big plain text
                    raise _TooLarge(f"it holds more than {MAX_YAML_VALUES:,} values written out (a config needs a few "
                                    "hundred): give it the settings alone; data belongs in a dataset")
                raise _TooLarge(
                    f"its aliases (*name) expand to more than {MAX_YAML_VALUES:,} values; write the values out, or use "
                    "fewer aliases (a config needs a few hundred)"
                )
            continue
        if id(node) in sizes:
            continue
        if id(node) in open_nodes:
            raise _TooLarge("an alias (*name) refers to the value it is part of, which would never end; remove it")
        open_nodes.add(id(node))
        stack.append((node, True))
        stack.extend((c, False) for c in children if id(c) not in sizes)
    return sizes[id(root)]


class _Loader(yaml.SafeLoader):
    """YAML with 1.2 floats (PyYAML follows YAML 1.1, which reads ``1e-3`` as a string),
    and aliases bounded before anything is built from them (:func:`_expanded_values`)."""

    def compose_document(self):
        node = super().compose_document()
        if node is not None:
            _expanded_values(node)
        return node


_Loader.yaml_implicit_resolvers = {k: list(v) for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


class YamlSyntaxError(ValueError, yaml.YAMLError):
    """Malformed YAML, reported as ``<source>:<line>:<column>: <problem>`` on one line
    (a ``ValueError``: bad input; still a ``yaml.YAMLError`` for callers catching those)."""


def _short(text: str, limit: int = 60) -> str:
    one_line = " ".join(text.split())
    return repr(one_line if len(one_line) <= limit else one_line[: limit - 3] + "...")


def _parse(text: str, source: str | None = None) -> Any:
    """``text`` read as YAML (a SafeLoader subclass: no arbitrary objects).

    A syntax error raises :class:`YamlSyntaxError` naming ``source`` (a file name, or what
    the text is; default: the text itself), the line and the column (1-based)."""
    where = source if source is not None else f"YAML {_short(text)}"
    try:
        return yaml.load(text, Loader=_Loader)
    except _TooLarge as err:
        raise ValueError(f"{where}: {err}.") from None
    except RecursionError:
        raise ValueError(f"{where}: nests too deeply to read; a config needs a few levels.") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None) or getattr(err, "context_mark", None)
        if mark is not None:
            where = f"{where}:{mark.line + 1}:{mark.column + 1}"
        problem = " ".join(str(getattr(err, "problem", None) or err).split())
        context = getattr(err, "context", None)
        if context and getattr(err, "problem", None):
            problem = f"{' '.join(str(context).split())}: {problem}"
        raise YamlSyntaxError(f"{where}: {problem} (not valid YAML: fix the syntax there)") from None


class YamlConfig:
    """Mixin for dataclass configs: ``load`` (YAML + overrides, merged into the defaults),
    ``from_dict`` (unknown keys rejected, values checked against the fields' types),
    ``to_dict``, ``help_text`` (every key with its default and meaning); subclasses add
    ``validate``.

    A subclass is a ``@dataclass`` whose fields all have defaults (``load`` starts from
    ``cls()``); a field holding a ``dict`` is a section, which overrides and files merge into
    key by key. YAML values are read with YAML 1.2 floats (``1e-3`` is a number).

    Examples:
        >>> import dataclasses, os, tempfile
        >>> from vep_torchrl import YamlConfig
        >>> @dataclasses.dataclass
        ... class RunConfig(YamlConfig):
        ...     steps: int = 10
        ...     lr: float = 1e-3
        ...     optimizer: dict = dataclasses.field(
        ...         default_factory=lambda: {"name": "adam", "betas": [0.9, 0.999]})
        ...     def validate(self):
        ...         if self.steps < 1:
        ...             raise ValueError(f"steps must be >= 1, got {self.steps}.")
        >>> path = os.path.join(tempfile.mkdtemp(), "run.yaml")
        >>> with open(path, "w") as f:
        ...     _ = f.write("{steps: 20, optimizer: {name: sgd}}")
        >>> config = RunConfig.load(path, ["lr=3e-4"])  # the file, then the overrides, over the defaults
        >>> config.steps, config.lr, config.optimizer
        (20, 0.0003, {'name': 'sgd', 'betas': [0.9, 0.999]})
        >>> RunConfig.from_dict(config.to_dict()) == config
        True
        >>> RunConfig.from_dict({"step": 3})
        Traceback (most recent call last):
        ...
        ValueError: unknown config key(s) ['step']; known keys: [...]. Did you mean 'steps' for 'step'?
        >>> RunConfig.from_dict({"steps": "many"})
        Traceback (most recent call last):
        ...
        ValueError: steps must be an integer, got 'many' (str).
        >>> RunConfig.load(None, ["steps=0"])
        Traceback (most recent call last):
        ...
        ValueError: steps must be >= 1, got 0.
        >>> print(RunConfig.help_text())
        config keys (key=value overrides, dotted keys reach sections; values are YAML):
          steps            10
          lr               0.001
          optimizer        {...}
          optimizer.name   adam
          optimizer.betas  [0.9, 0.999]
    """

    @classmethod
    def help_text(cls, *, title: str | None = HELP_TITLE) -> str:
        """One line per config key: dotted name, default, meaning (see :func:`config_help`),
        for ``vep <command> --help``."""
        return config_help_text(cls, title=title)

    @classmethod
    def load(cls, path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Any:
        """From a YAML file (optional) and ``key=value`` overrides (``sampler.v_thresh=0.05``).

        Both merge into the defaults section by section: ``optimizer.lr=3e-4`` keeps the
        default optimiser's other settings.
        """
        data = copy.deepcopy(cls().to_dict())
        if path is not None:
            file = Path(path)
            if not file.exists() or file.is_dir():  # a pipe or a device: refused by the bounded reader, as what it is
                raise FileNotFoundError(
                    f"config file {path} " + ("is a folder" if file.is_dir() else "does not exist")
                    + ": give --config the path of a YAML file."
                )
            size = file.stat().st_size
            if size > MAX_CONFIG_BYTES:
                raise ValueError(f"config file {path} is {size / 2**20:.1f} MiB, more than the {MAX_CONFIG_BYTES >> 20} MiB a config "
                                 "may take: give --config a YAML file of settings (data belongs in a dataset).")
            try:
                text = read_text_bounded(file, what="config file", max_bytes=MAX_CONFIG_BYTES)
            except UnicodeDecodeError as err:
                raise ValueError(f"config file {path} is not UTF-8 text ({err.reason} at byte {err.start}): give --config "
                                 "a YAML file.") from None
            loaded = _parse(text, source=str(path))
            if loaded is None:
                loaded = {}
            if not isinstance(loaded, dict):
                raise ValueError(f"{path} must hold a mapping of config keys, got {type(loaded).__name__}.")
            unknown = sorted(set(loaded) - set(data), key=str)
            if unknown:
                raise ValueError(f"{path}: unknown config key(s) {unknown}; known keys: {sorted(data)}.{near_misses(unknown, data)}")
            merge_sections(data, loaded)
        for item in overrides:
            key, sep, raw = item.partition("=")
            if not sep or not key:
                raise ValueError(f"override {item!r} is not of the form key=value (e.g. steps=200, sampler.v_thresh=0.05).")
            target = data
            *parents, leaf = key.split(".")
            for part in parents:
                target = target.setdefault(part, {})
                if not isinstance(target, dict):
                    raise ValueError(f"override {item!r}: {part!r} is not a section.")
            value = _parse(raw, source=f"override {key}={_short(raw)}")
            if key == "plugins" and isinstance(value, list) and isinstance(target.get("plugins"), list):
                value = list(dict.fromkeys([*target["plugins"], *value]))  # --plugin adds to the config's own
            target[leaf] = value
        return cls.from_dict(data)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Any:
        if not isinstance(data, dict):
            raise ValueError(f"a {cls.__name__} is read from a mapping of config keys, got {type(data).__name__}.")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known, key=str)
        if unknown:
            raise ValueError(f"unknown config key(s) {unknown}; known keys: {sorted(known)}.{near_misses(unknown, known)}")
        if "plugins" in data and "plugins" in known:  # before the checks: a plugin's method or suite is then known
            from .plugins import absolute, load_plugins

            # a .py file by its absolute path: the run records where it was, and a job elsewhere finds it
            data = {**data, "plugins": absolute(load_plugins(data["plugins"]))}
        for name, value in data.items():
            check_string_keys(name, value)  # before anything sorts or compares them with text
        cls.check_types(data)
        config = cls(**data)
        config.validate()  # first: its messages give the range ("ppo.lr must be a finite number > 0, got nan.")
        for name, value in data.items():
            check_finite(name, value)  # then nan and inf nowhere else: .nan was a raw conversion error, .inf a late one
        return config

    @classmethod
    def check_types(cls, data: dict[str, Any]) -> None:
        """Raise ``ValueError`` naming the key where a value does not fit its field's type,
        or (in a section with defaults, such as ``optimizer``) its default's kind (``from_dict``
        then refuses a NaN or infinite number anywhere, after ``validate``)."""
        hints = typing.get_type_hints(cls)
        defaults = None
        for f in dataclasses.fields(cls):
            if f.name not in data:
                continue
            value = data[f.name]
            if f.name in hints:
                check_type(f.name, value, hints[f.name])
            if isinstance(value, dict):
                if defaults is None:
                    defaults = cls()
                default = getattr(defaults, f.name)
                if isinstance(default, dict):
                    for sub, sub_default in default.items():
                        if sub in value:
                            check_like(f"{f.name}.{sub}", value[sub], sub_default)

    def validate(self) -> None:
        """Raise ``ValueError`` on a bad value (subclasses check their fields)."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
