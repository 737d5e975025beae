"""Lazy exports for a package's ``__init__`` (PEP 562).

A package lists ``name -> module`` and gets ``__getattr__``/``__dir__`` that import the module
on first use, so importing one part of the project never pulls in the rest (Hydra,
matplotlib, pandas) and the packages cannot form import cycles through their ``__init__``.

>>> getattr_, dir_ = lazy_exports("demo", {"sqrt": "math"}, [])
>>> getattr_("sqrt")(4.0)
2.0
"""
from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Mapping

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: Mapping[str, str],
                 module_globals: Iterable[str]) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package`` exporting ``exports[name]`` from that module."""

    def __getattr__(name: str):
        try:
            module = exports[name]
        except KeyError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        return getattr(importlib.import_module(module), name)

    def __dir__() -> list[str]:
        return sorted(set(module_globals) | set(exports))

    return __getattr__, __dir__
