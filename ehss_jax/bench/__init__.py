"""Benchmark tables: ``ehss bench`` (config, run on the sweep machinery, statistics, report)."""

from .._lazy import exports

__all__ = ["BenchConfig", "load", "parse"]
__getattr__, __dir__ = exports(__name__, {"BenchConfig": "config", "load": "config", "parse": "config"})
