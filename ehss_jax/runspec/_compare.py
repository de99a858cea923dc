"""The one paired-comparison rule of every table: on the same draw, A beats B when its
value is lower; a diverged rollout counts as the worst value there is; a tie (both
diverged included) counts one half."""

from __future__ import annotations

import numpy as np


def scores(values, diverged=None) -> np.ndarray:
    """Per-draw values with a diverged draw (or a non-finite value) as ``+inf``."""
    v = np.asarray(values, float)
    bad = ~np.isfinite(v) if diverged is None else (np.asarray(diverged, bool) | ~np.isfinite(v))
    return np.where(bad, np.inf, v)


def wins(a, b) -> np.ndarray:
    """1 where A beats B, 0 where B beats A, 1/2 for a tie (both diverged included), on
    :func:`scores`."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.where(a < b, 1.0, np.where(a > b, 0.0, 0.5))
