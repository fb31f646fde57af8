"""Run configurations: dataclasses read from a YAML file plus ``key=value`` overrides."""

from __future__ import annotations

import copy
import dataclasses
import re
from pathlib import Path
from typing import Any

import yaml

__all__ = ["YamlConfig"]


class _Loader(yaml.SafeLoader):
    """YAML with 1.2 floats: PyYAML follows YAML 1.1, which reads ``1e-3`` as a string."""


_Loader.yaml_implicit_resolvers = {k: list(v) for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _parse(text: str) -> Any:
    return yaml.load(text, Loader=_Loader)  # a SafeLoader subclass: no arbitrary objects


def _merge(into: dict[str, Any], update: dict[str, Any]) -> None:
    """Deep-merge ``update`` into ``into``: a section given in part keeps its other defaults;
    an empty section (``diagnostics: {}``) empties it."""
    for key, value in update.items():
        if isinstance(value, dict) and value and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value


class YamlConfig:
    """Mixin for dataclass configs: ``load`` (YAML + overrides, merged into the defaults),
    ``from_dict`` (unknown keys rejected), ``to_dict``; subclasses add ``validate``."""

    @classmethod
    def load(cls, path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Any:
        """From a YAML file (optional) and ``key=value`` overrides (``sampler.v_thresh=0.05``).

        Both merge into the defaults section by section: ``optimizer.lr=3e-4`` keeps the
        default optimiser's other settings.
        """
        data = copy.deepcopy(cls().to_dict())
        if path is not None:
            loaded = _parse(Path(path).read_text()) or {}
            if not isinstance(loaded, dict):
                raise ValueError(f"{path} must hold a mapping of config keys, got {type(loaded).__name__}.")
            unknown = sorted(set(loaded) - set(data))
            if unknown:
                raise ValueError(f"{path}: unknown config key(s) {unknown}; known keys: {sorted(data)}.")
            _merge(data, loaded)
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
            target[leaf] = _parse(raw)
        return cls.from_dict(data)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Any:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown config key(s) {unknown}; known keys: {sorted(known)}.")
        config = cls(**data)
        config.validate()
        return config

    def validate(self) -> None:
        """Raise ``ValueError`` on a bad value (subclasses check their fields)."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
