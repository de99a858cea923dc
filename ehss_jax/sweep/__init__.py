"""Monte Carlo robustness sweeps: config, plan, sharded execution, summary, plots."""

from .._lazy import exports

__all__ = ["SweepConfig", "load", "parse", "Plan", "make_plan"]
__getattr__, __dir__ = exports(__name__, {"SweepConfig": "config", "load": "config", "parse": "config", "Plan": "plan", "make_plan": "plan"})
