"""ehss_jax: a JAX batch simulator for robust control of electro-hydraulic servo systems.

Pieces (one topic per module): :mod:`~ehss_jax.plant`, :mod:`~ehss_jax.references`,
:mod:`~ehss_jax.disturbances`, :mod:`~ehss_jax.controllers`,
:mod:`~ehss_jax.closed_loop`, :mod:`~ehss_jax.metrics`, :mod:`~ehss_jax.scenarios`,
:mod:`~ehss_jax.sweep`. Importing the package turns on float64.
"""

from . import _numerics  # noqa: F401  (float64 on)
from .closed_loop import Scenario, SimParams, Trajectory, rollout, simulate, simulate_batch
from .metrics import METRIC_NAMES, Metrics
from .plant import PlantParams
from .scenarios import REGISTRY, build, build_batch

__version__ = "0.1.0"

__all__ = ["Scenario", "SimParams", "Trajectory", "rollout", "simulate", "simulate_batch", "METRIC_NAMES",
           "Metrics", "PlantParams", "REGISTRY", "build", "build_batch", "__version__"]
