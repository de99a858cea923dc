"""Monte Carlo robustness sweeps: config, plan, sharded execution, summary, plots."""

from .config import SweepConfig, load, parse
from .plan import Plan, make_plan

__all__ = ["SweepConfig", "load", "parse", "Plan", "make_plan"]
