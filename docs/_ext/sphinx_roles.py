"""A griffe extension for the docs build: render the Sphinx roles of our docstrings.

The docstrings of vep_torchrl are Google style but name objects with Sphinx roles
(:class:`X`, :func:`~a.b.f`, :mod:`.city`). Markdown does not know these roles: left alone
they render as a stray ":class:" before the code. This extension rewrites each role, once
the package is loaded, into a code span that links to the object's API entry when the
name resolves inside vep_torchrl and that entry is rendered (an "optional" autoref, so an
object without an entry in the API reference stays plain code and never warns).

Only the docs build uses it (mkdocs.yml, mkdocstrings python handler, ``extensions``);
the source files are not changed.
"""

from __future__ import annotations

import html
import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|attr|data|obj|exc|const):`(?P<target>[^`]+)`")
PACKAGE = "vep_torchrl"


def _resolve(obj: griffe.Object, target: str) -> str | None:
    """The full path of ``target`` as written in ``obj``'s docstring, or None."""
    if target.startswith(PACKAGE + ".") or target == PACKAGE:
        return target
    if target.startswith("."):  # relative to the docstring's package (Sphinx's ".name")
        module = obj if obj.is_module else obj.module
        package = module if module.is_package else module.parent
        return f"{package.path}.{target.lstrip('.')}" if package is not None else None
    first, _, rest = target.partition(".")
    scope: Any = obj
    while scope is not None:
        try:
            path = scope.resolve(first)
        except Exception:  # unknown names stay plain code
            scope = scope.parent
            continue
        return f"{path}.{rest}" if rest else path
    return None


def _rewrite(obj: griffe.Object, text: str) -> str:
    def replace(match: re.Match) -> str:
        target = match["target"].strip()
        shown = target.lstrip("~")
        if target.startswith("~"):
            shown = shown.rsplit(".", 1)[-1]
        shown = shown.lstrip(".")
        path = _resolve(obj, target.lstrip("~"))
        code = f"<code>{html.escape(shown)}</code>"
        if path is None or not path.startswith(PACKAGE):
            return code
        return f'<autoref identifier="{html.escape(path)}" optional>{code}</autoref>'

    return ROLE.sub(replace, text)


class SphinxRoles(griffe.Extension):
    """Rewrite Sphinx roles in every docstring of the loaded package."""

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        seen: set[int] = set()
        stack: list[griffe.Object] = [pkg]
        while stack:
            obj = stack.pop()
            if id(obj) in seen:
                continue
            seen.add(id(obj))
            if obj.docstring is not None and ":" in obj.docstring.value:
                obj.docstring.value = _rewrite(obj, obj.docstring.value)
            stack.extend(member for member in obj.members.values() if not member.is_alias)
