"""The one paired-comparison rule of every table: on the same draw, A beats B when its
value is lower; a diverged rollout counts as the worst value there is; a tie (both
diverged included) counts one half."""

from __future__ import annotations

import numpy as np

N_BOOT = 2000  # bootstrap resamples of a paired win fraction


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


def wilson(k: int, n: int) -> tuple[float, float]:
    """The Wilson score 95 % interval of ``k`` successes in ``n`` (``scipy.stats.binomtest``)."""
    from scipy import stats

    if n <= 0:
        return 0.0, 1.0
    ci = stats.binomtest(int(k), int(n)).proportion_ci(0.95, method="wilson")
    return float(ci.low), float(ci.high)


def paired(a, b, seed: int = 0) -> dict:
    """P(A beats B) with a bootstrap 95 % interval, and a Wilcoxon signed-rank p-value."""
    from scipy import stats

    w = wins(a, b)
    p = float(w.mean())
    if np.ptp(w) == 0:
        lo = hi = p  # every resample has the same mean
    else:
        res = stats.bootstrap((w,), np.mean, confidence_level=0.95, n_resamples=N_BOOT, method="percentile",
                              rng=np.random.default_rng(seed))
        lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    finite = np.concatenate([a[np.isfinite(a)], b[np.isfinite(b)]])
    big = (np.max(np.abs(finite)) if finite.size else 1.0) * 10.0 + 1.0
    d = np.where(np.isfinite(a), a, big) - np.where(np.isfinite(b), b, big)
    if np.all(d == 0):
        pval = 1.0
    else:
        pval = float(stats.wilcoxon(d).pvalue)
    return {"p_a_beats_b": p, "low": lo, "high": hi, "wilcoxon_p": pval, "n": int(len(w))}
