"""Package attributes that load on first use (PEP 562), so that ``ehss --help`` and
``ehss list`` import no jax."""

from __future__ import annotations

import importlib


def exports(package: str, where: dict):
    """``(__getattr__, __dir__)`` of a package whose names live in submodules:
    ``where`` maps each name to its submodule (relative to ``package``)."""

    def __getattr__(name: str):
        if name not in where:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{where[name]}"), name)
        setattr(importlib.import_module(package), name, value)
        return value

    def __dir__():
        return sorted(where)

    return __getattr__, __dir__
