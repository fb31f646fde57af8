"""User code for the command line: plugins that register methods, samplers, losses, encoders
and suites (docs/extending.md).

A plugin is a Python module that calls the registries when it is imported
(:func:`~vep_torchrl.pretrain.register_method`, :func:`~vep_torchrl.models.register_encoder`,
:func:`~vep_torchrl.suite.register_suite`). It reaches a run in three ways:

- ``--plugin MODULE`` (repeatable) on any ``vep`` subcommand, a module name or the path of a
  ``.py`` file;
- ``plugins: [MODULE, ...]`` in a YAML config (or the override ``plugins=[MODULE]``);
- an entry point of the group ``vep_torchrl.plugins`` in an installed package, which every
  ``vep`` command loads.

A config's plugins are imported before its settings are checked (so ``method=my_method`` is
known) and wherever the config is read again, in a Ray worker too. A run records each
plugin's version (its distribution's, for an installed module) and the SHA-256 of its file,
and ``--resume`` refuses a run whose plugins changed.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.metadata
import importlib.util
import sys
from pathlib import Path
from typing import Any

__all__ = ["ENTRY_POINT_GROUP", "PluginError", "absolute", "check_plugins_unchanged", "load_entry_points", "load_plugins",
           "plugin_records"]

#: the entry-point group of installed packages' plugins
ENTRY_POINT_GROUP = "vep_torchrl.plugins"
#: plugins imported in this process: spec -> module
_LOADED: dict[str, Any] = {}


class PluginError(ValueError):
    """A plugin that cannot be imported (bad input: the command exits 2 with this one line)."""


def _import(spec: str):
    key = absolute([spec])[0]  # a file once, by whatever relative path it is named
    if key in _LOADED:
        return _LOADED[key]
    path = Path(spec)
    try:
        if spec.endswith(".py"):
            if not path.is_file():
                raise FileNotFoundError(f"no file {spec}")
            name = f"vep_plugin_{hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:12]}_{path.stem}"
            loader = importlib.util.spec_from_file_location(name, path)
            module = importlib.util.module_from_spec(loader)
            sys.modules[name] = module  # pickled objects of the module (Ray, collectors) find it again
            try:
                loader.loader.exec_module(module)
            except BaseException:
                sys.modules.pop(name, None)
                raise
        else:
            module = importlib.import_module(spec)
    except Exception as err:  # the plugin's own error, whatever it is, on one line
        raise PluginError(f"plugin {spec!r} failed to import: {type(err).__name__}: {err} (a plugin is a module name on "
                          "the Python path or the path of a .py file; see docs/extending.md)") from None
    _LOADED[key] = module
    return module


def load_plugins(specs) -> list[str]:
    """Import each plugin of ``specs`` (module names or ``.py`` paths), once per process; returns
    them. Raises :class:`PluginError` naming the first that fails, with its error."""
    if isinstance(specs, str) or not all(isinstance(s, str) and s for s in specs):
        raise PluginError(f"plugins must be a list of module names or .py paths, got {specs!r}.")
    for spec in specs:
        _import(spec)
    return list(specs)


def absolute(specs: list[str]) -> list[str]:
    """``specs`` with each ``.py`` path made absolute (module names as they are)."""
    return [str(Path(s).resolve()) if s.endswith(".py") else s for s in specs]


def load_entry_points() -> list[str]:
    """Import every installed package's plugin (entry points of :data:`ENTRY_POINT_GROUP`);
    returns their modules' names."""
    names = []
    for point in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        load_plugins([point.module])
        names.append(point.module)
    return names


def plugin_records(specs) -> dict[str, dict[str, Any]]:
    """What a run records of its plugins: per spec, its distribution's version (None for a
    module outside an installed package) and the SHA-256 of its file (None where it has none)."""
    records = {}
    for spec in load_plugins(specs):
        module = _LOADED[absolute([spec])[0]]
        file = getattr(module, "__file__", None)
        digest = hashlib.sha256(Path(file).read_bytes()).hexdigest() if file and Path(file).is_file() else None
        version = None
        top = getattr(module, "__name__", "").split(".")[0]
        for dist in importlib.metadata.packages_distributions().get(top, []):
            version = importlib.metadata.version(dist)
            break
        records[spec] = {"version": version, "sha256": digest}
    return records


def check_plugins_unchanged(saved: dict | None, specs, where: str) -> None:
    """Raise ``ValueError`` when the plugins recorded in ``saved`` (:func:`plugin_records`
    of a begun run) are not the plugins of ``specs`` now, or their files or versions changed."""
    now = plugin_records(specs)
    saved = saved or {}
    if saved != now:
        changed = sorted(set(saved) ^ set(now)) + sorted(k for k in set(saved) & set(now) if saved[k] != now[k])
        raise ValueError(f"{where} ran with other plugins ({', '.join(changed)} differ: a plugin added, removed, or its file "
                         "or version changed); restore them, or start a new run_dir.")
