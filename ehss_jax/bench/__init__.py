"""Benchmark tables: ``ehss bench`` (config, run on the sweep machinery, statistics, report)."""

from .config import BenchConfig, load, parse

__all__ = ["BenchConfig", "load", "parse"]
