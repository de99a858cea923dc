"""Robust objectives over a batch of rollouts: ``sum_i weight_i * reduce_i(metric_i)``.

Each reduction reads the metric of every rollout and a mask of the rollouts it scores
(real, not padding) and ignores the rest. A diverged rollout scores the failure values of
:func:`ehss_jax.metrics.failure_values` (a bound no rollout that held can pass), so that a
gain set is never ranked on its surviving draws alone; its gradient is masked (left out
of the sum, counted and reported). Masked entries enter through ``where`` only, never a
product, so that a diverged rollout's inf or NaN reaches neither the value nor its
derivative (``0 * inf`` is NaN).

- ``mean``: the mean over valid rollouts;
- ``max``: the largest (a subgradient: the worst rollout's);
- ``quantile(q)``: linear interpolation between order statistics, as
  ``numpy.quantile``'s default;
- ``cvar(alpha)``: the mean of the worst ``alpha`` fraction, ``(1 / (alpha n))
  sum_j w_j x_(j)`` over the values sorted from the worst, ``w_j = clip(alpha n - j,
  0, 1)``: the top-k mean when ``alpha n`` is whole, the Rockafellar-Uryasev value
  (``VaR + mean((x - VaR)+) / alpha`` of the empirical distribution) in general.

With no valid rollout every reduction is ``+inf``, and the tuner skips the step.

Constraints ``reduce_k(metric_k) <= max_k`` enter as an exact penalty on the relative
violation, multiplicative so that it needs no scale of the objective:

    J_pen = J (1 + rho sum_k max(0, c_k / max_k - 1)),

which has the constrained optimum as its minimiser whenever ``rho`` exceeds the
objective's elasticity ``-(max_k / J) dJ/dmax_k`` there (the multiplier in relative
units; the default ``rho = 100``). It needs ``J > 0``, which every allowed term is (errors,
efforts and variations are non-negative and the weights positive). The limits are traced
values, so every limit of a front runs in one compiled program; ``max_k = inf`` leaves a
constraint out.
"""

from __future__ import annotations

import jax.numpy as jnp


def _count(valid):
    return jnp.sum(valid.astype(jnp.float64))


def mean(x, valid):
    n = _count(valid)
    return jnp.where(n > 0, jnp.sum(jnp.where(valid, x, 0.0)) / jnp.maximum(n, 1.0), jnp.inf)


def maximum(x, valid):
    return jnp.where(_count(valid) > 0, jnp.max(jnp.where(valid, x, -jnp.inf)), jnp.inf)


def quantile(x, valid, q):
    n = _count(valid)
    srt = jnp.sort(jnp.where(valid, x, jnp.inf))  # invalid ones last
    pos = q * jnp.maximum(n - 1.0, 0.0)
    lo = jnp.floor(pos)
    frac = pos - lo
    lo_i = lo.astype(jnp.int32)
    hi_i = jnp.minimum(lo_i + 1, jnp.maximum(n - 1.0, 0.0).astype(jnp.int32))
    a, b = srt[lo_i], srt[hi_i]  # both valid: hi <= n - 1
    return jnp.where(n > 0, a + frac * (b - a), jnp.inf)


def cvar(x, valid, alpha):
    n = _count(valid)
    srt = -jnp.sort(jnp.where(valid, -x, jnp.inf))  # the worst first, invalid ones last
    j = jnp.arange(x.shape[0], dtype=jnp.float64)
    w = jnp.clip(alpha * n - j, 0.0, 1.0)
    total = jnp.sum(jnp.where(w > 0, w * srt, 0.0))
    return jnp.where(n > 0, total / jnp.maximum(alpha * n, 1e-300), jnp.inf)


def reduce(term, x, valid):
    if term.reduce == "mean":
        return mean(x, valid)
    if term.reduce == "max":
        return maximum(x, valid)
    if term.reduce == "quantile":
        return quantile(x, valid, term.level)
    return cvar(x, valid, term.level)


def term_values(metrics, terms):
    """The terms' (and constraints') metrics, one row per term: ``(T, n)``."""
    return jnp.stack([getattr(metrics, t.metric) for t in terms])


def violation(cvals, limits):
    """``sum_k max(0, c_k / max_k - 1)``: the constraints' relative violation (0 for an
    infinite limit, ``inf`` for a constraint that could not be evaluated)."""
    if cvals.shape[0] == 0:
        return jnp.zeros((), jnp.float64)
    lim = jnp.asarray(limits, jnp.float64)
    ok = jnp.isfinite(lim)
    rel = jnp.where(ok, cvals / jnp.where(ok, lim, 1.0) - 1.0, 0.0)
    return jnp.sum(jnp.maximum(rel, 0.0))


def from_values(terms, X, diverged, real, cons=(), limits=(), rho=0.0, X_fail=None):
    """``(J, values, valid mask)`` from the metrics ``X`` (``(T + K, n)``) of the terms and
    then the constraints: ``J`` penalised by the constraints at ``limits`` (``(K,)``,
    traced), ``values`` the terms' and then the constraints' reductions.

    Valid rollouts are real (not padding), not diverged, and finite in every row. With
    ``X_fail`` (``(T + K, n)``: :func:`ehss_jax.metrics.failure_values`), an invalid real
    rollout scores those values, constants of the gains (no derivative, through ``where``);
    without, it is left out of every reduction."""
    valid = real & ~diverged & jnp.all(jnp.isfinite(X), axis=0)
    scored = valid
    if X_fail is not None:
        X = jnp.where(valid[None, :], X, X_fail)
        scored = real
    rows = list(terms) + list(cons)
    values = jnp.stack([reduce(t, X[i], scored) for i, t in enumerate(rows)])
    w = jnp.asarray([t.weight for t in terms], jnp.float64)
    J = jnp.sum(w * values[: len(terms)])
    if cons:
        J = J * (1.0 + rho * violation(values[len(terms):], limits))
    return J, values, valid


def evaluate(terms, metrics, real, cons=(), limits=(), rho=0.0, X_fail=None):
    """``(J, values, valid mask)`` of :func:`from_values` for a batch of ``Metrics``."""
    rows = list(terms) + list(cons)
    return from_values(terms, term_values(metrics, rows), metrics.diverged, real, cons, limits, rho, X_fail)


def per_sample_score(terms, metrics):
    """``sum_i weight_i * metric_i`` per rollout (``inf`` if diverged): the paired
    comparison's score, the per-rollout analogue of the objective."""
    s = sum(t.weight * getattr(metrics, t.metric) for t in terms)
    return jnp.where(metrics.diverged | ~jnp.isfinite(s), jnp.inf, s)
