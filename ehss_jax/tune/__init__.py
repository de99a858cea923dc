"""Gain tuning: ``ehss tune`` (config, problem, objectives, run, report)."""

from .._lazy import exports

__all__ = ["TuneConfig", "load", "parse", "tune"]
__getattr__, __dir__ = exports(__name__, {"TuneConfig": "config", "load": "config", "parse": "config", "tune": "run"})
