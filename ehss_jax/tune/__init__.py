"""Gain tuning: ``ehss tune`` (config, problem, objectives, run, report)."""

from .config import TuneConfig, load, parse
from .run import tune

__all__ = ["TuneConfig", "load", "parse", "tune"]
