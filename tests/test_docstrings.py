"""Every public class and function documents itself with an ``Examples:`` block that runs.

Public means exported by ``__all__`` of ``vep_torchrl`` or of one of its subpackages (what a
user imports). Each name's own docstring (a class's, not its methods') must hold ``>>>``
lines, and they are run here under doctest with ``ELLIPSIS`` and ``NORMALIZE_WHITESPACE``:
a name without an executed example, or an example whose output differs, fails by name.
"""

from __future__ import annotations

import doctest
import importlib
import inspect
import os
import pkgutil
import sys

import pytest

import vep_torchrl

OPTIONS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


def public_objects() -> dict[str, object]:
    """``module.qualname -> object`` for every class and function of the packages' ``__all__``."""
    packages = ["vep_torchrl", *sorted(m.name for m in pkgutil.walk_packages(vep_torchrl.__path__, "vep_torchrl.") if m.ispkg)]
    found: dict[str, object] = {}
    for package in packages:
        module = importlib.import_module(package)
        for name in getattr(module, "__all__", ()):
            obj = getattr(module, name)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                found.setdefault(f"{obj.__module__}.{obj.__qualname__}", obj)
    return found


PUBLIC = public_objects()


def test_the_public_surface_is_the_documented_one():
    # the walk sees every subpackage's exports (a broken walk would pass the test below vacuously)
    assert len(PUBLIC) >= 100
    assert "vep_torchrl.samplers.value_triplet.ValueTripletSampler" in PUBLIC
    assert "vep_torchrl.transforms.frozen_encoder.FrozenEncoder" in PUBLIC


@pytest.mark.parametrize("qualname", sorted(PUBLIC))
def test_public_name_has_an_example_that_runs(qualname, tmp_path, monkeypatch):
    obj = PUBLIC[qualname]
    monkeypatch.chdir(tmp_path)  # an example that writes a file writes it here
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    finder = doctest.DocTestFinder(recurse=False)
    tests = [t for t in finder.find(obj, qualname, module=sys.modules[obj.__module__], globs={}) if t.examples]
    assert tests, f"{qualname} has no '>>>' example in its docstring: add an 'Examples:' block (tests/test_docstrings.py)."
    runner, report = doctest.DocTestRunner(optionflags=OPTIONS), []
    for test in tests:
        runner.run(test, out=report.append)  # doctest captures stdout while it runs: collect its report
    result = runner.summarize(verbose=False)
    assert result.attempted > 0
    assert result.failed == 0, f"{result.failed} of {qualname}'s examples failed:\n" + "".join(report)
