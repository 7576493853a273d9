"""A griffe extension for the API pages (see mkdocs.yml).

- ``jaxmb.solve`` and ``jaxmb.solve_batch`` share the description of their options, so their
  ``__doc__`` is assembled when the module is imported and static analysis of the source sees
  no docstring. For a public function without one, the docstring of the imported object is
  taken instead.
- The docstrings cross-reference in Sphinx's roles (``:class:`Status```); Markdown has no such
  roles, so they are shown as plain code.
"""

from __future__ import annotations

import inspect
import re

import griffe

_ROLE = re.compile(r":(?:class|func|meth|mod|data|attr|obj|exc):`~?([^`]+)`")


def _plain_roles(obj) -> None:
    if obj.docstring is not None:
        obj.docstring.value = _ROLE.sub(r"`\1`", obj.docstring.value)
    for member in obj.members.values():
        if not member.is_alias:
            _plain_roles(member)


class RuntimeDocstrings(griffe.Extension):
    def on_function(self, *, func: griffe.Function, **kwargs) -> None:
        if func.docstring is not None or func.name.startswith("_"):
            return
        try:
            obj = griffe.dynamic_import(func.path)
        except ImportError:
            return
        doc = inspect.getdoc(obj)
        if doc:
            func.docstring = griffe.Docstring(_ROLE.sub(r"`\1`", doc), parent=func)

    def on_package(self, *, pkg: griffe.Module, **kwargs) -> None:
        _plain_roles(pkg)
