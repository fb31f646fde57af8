"""Lazy package attributes: a package's public names imported from their submodules on
first use (PEP 562), so that importing the package loads no heavy dependency."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Mapping
from typing import Any

__all__ = ["lazy_attributes"]


def lazy_attributes(package: str, namespace: dict[str, Any], exports: Mapping[str, str],
                    names: Iterable[str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The ``__getattr__`` and ``__dir__`` of ``package``: ``exports`` maps a public name to
    the submodule (relative to ``package``) defining it; the value is cached in
    ``namespace`` (the package's ``globals()``), so later lookups skip ``__getattr__``. Any
    other public name is tried as a submodule (``vep_torchrl.data`` after ``import
    vep_torchrl``)."""
    listed = set(names)

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is not None:
            value = getattr(importlib.import_module(f".{module}", package), name)
            namespace[name] = value
            return value
        if not name.startswith("_"):
            try:
                return importlib.import_module(f".{name}", package)
            except ModuleNotFoundError as err:
                if err.name != f"{package}.{name}":
                    raise
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted({*namespace, *listed})

    return __getattr__, __dir__
