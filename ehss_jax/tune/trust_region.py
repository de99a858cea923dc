"""A model-based trust region on the law as deployed, for the descent's few gains.

The line-searched descents spend a direction estimate (``2 zo_pairs`` deployed evaluations,
or a gradient) at every accepted point and keep one secant pair of it. On a 3-gain problem
every deployed evaluation, on the same training draws, is a sample of one deterministic
function, so each can inform the model: here a quadratic model of the deployed training
objective around the current point is fitted to the evaluations nearest it by least
squares, where they do not determine it with the least change of the last model's Hessian
(after Powell's least-Frobenius-norm updating, Math. Program. 2004, as in NEWUOA), and its
step solves the trust-region subproblem (Moré and Sorensen 1983; Conn, Scheinberg and
Vicente, *Introduction to Derivative-Free Optimization*, 2009, algorithm 10.1). A step costs
one deployed evaluation, plus one to restore the points' geometry where they no longer span
the region. The radius never shrinks below a floor, the config's ``sigma`` (the scale of its
zeroth-order estimates): below it the deployed objectives of the shipped configs turn rough
(README, "Tuning methods at equal cost"), and a model fitted there fits the roughness.

The model's gradient is the zeroth-order estimate of the alpha-order method
(:class:`ehss_jax.tune.methods.Alpha`), its covariance from the fit's residuals the
inverse-variance weight against the surrogate's first-order gradient.

``optimizer = "trust_region"`` selects it; :func:`trust_region` is its state's optax-shaped
``init`` (its ``update`` is not a gradient transform: the descent calls the functions here).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

# The evaluations a descent keeps (a ring): far more than a model of a few gains uses.
CLOUD = 64
# Grow the radius after a step that reached it and whose decrease the model predicted to this
# ratio; shrink it after one below SHRINK (Conn, Scheinberg and Vicente, algorithm 10.1).
GROW, SHRINK = 0.7, 0.1
# Points within this many radii of the centre may enter the model.
REACH = 4.0
# The points span the region when the smallest singular value of their displacements, in
# radii, is at least this; else a step that failed adds a point along the direction they miss.
POISED = 0.3
MAX_RADIUS = 0.5


class TrustRegionState(NamedTuple):
    """``delta`` the radius in the normalised box; ``H`` the model's Hessian (P x P); ``X``,
    ``F`` the deployed evaluations of this descent on the training draws (a ring of
    :data:`CLOUD`; an empty slot holds ``F = inf``); ``count`` evaluations written."""

    delta: jnp.ndarray
    H: jnp.ndarray
    X: jnp.ndarray
    F: jnp.ndarray
    count: jnp.ndarray


def trust_region(radius: float):
    """The trust region's state as an ``optax.GradientTransformation`` (``init`` only: the
    checkpoints store any optimiser's state the same way); ``radius`` the initial one."""
    import optax

    def init(params):
        P = params.shape[0]
        return TrustRegionState(jnp.asarray(radius, params.dtype), jnp.zeros((P, P), params.dtype),
                                jnp.zeros((CLOUD, P), params.dtype), jnp.full((CLOUD,), jnp.inf, params.dtype),
                                jnp.zeros((), jnp.int32))

    def update(g, state, params):
        raise TypeError("the trust region steps through ehss_jax.tune.trust_region, not optax's update")

    return optax.GradientTransformation(init, update)


def add(state: TrustRegionState, xs, Js) -> TrustRegionState:
    """The state with the evaluations ``(xs, Js)`` written into the ring (non-finite ones
    left out: a rollout that diverged says nothing of the model)."""
    X, F, c = np.array(state.X), np.array(state.F), int(state.count)
    for x, J in zip(np.atleast_2d(np.asarray(xs, float)), np.atleast_1d(np.asarray(Js, float))):
        if math.isfinite(J):
            X[c % CLOUD], F[c % CLOUD], c = x, J, c + 1
    return state._replace(X=jnp.asarray(X), F=jnp.asarray(F), count=jnp.asarray(c, jnp.int32))


def _nearest(state: TrustRegionState, x, delta: float) -> np.ndarray:
    """Indices of the evaluations within :data:`REACH` radii of ``x`` (not ``x`` itself),
    nearest first, at most ``P (P + 5) / 2``: the ``P (P + 3) / 2`` a full quadratic through
    ``x`` needs and ``P`` more, residuals for the model gradient's variance."""
    X, F = np.asarray(state.X), np.asarray(state.F)
    d = np.linalg.norm(X - x[None], axis=1)
    ok = np.isfinite(F) & (d > 0) & (d <= REACH * delta)
    idx = np.flatnonzero(ok)[np.argsort(d[ok], kind="stable")]
    P = x.size
    return idx[: P * (P + 5) // 2]


def fit(state: TrustRegionState, x, Jx: float) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(g, H, cov_g)``: the quadratic model ``m(s) = Jx + g.s + s.H s / 2`` through the
    centre, fitted to the nearest evaluations (:func:`_nearest`) by least squares. Where they
    do not determine it (fewer than ``P (P + 3) / 2``), the minimum-norm solution in the
    gradient, in units of the radius, and the change of ``H`` from the state's, in Frobenius
    norm: both kept small, the Hessian remembering the last fit (after Powell's least-change
    updates, 2004). ``cov_g``: the covariance of ``g`` from the residuals when the fit has
    degrees of freedom left, else ``None``."""
    x = np.asarray(x, float)
    P, delta, Hp = x.size, float(state.delta), np.asarray(state.H, float)
    idx = _nearest(state, x, delta)
    D = np.asarray(state.X, float)[idx] - x[None]
    r = np.asarray(state.F, float)[idx] - Jx - 0.5 * np.einsum("ki,ij,kj->k", D, Hp, D)
    iu = np.triu_indices(P)
    w = np.where(iu[0] == iu[1], 1.0, math.sqrt(2.0))  # Frobenius weight of each upper entry
    Q = D[:, iu[0]] * D[:, iu[1]] * np.where(iu[0] == iu[1], 0.5, 1.0)[None]
    A = np.hstack([D / delta, Q / w[None]])
    z, *_ = np.linalg.lstsq(A, r, rcond=None) if len(idx) else (np.zeros(A.shape[1]),)
    g = z[:P] / delta
    E = np.zeros((P, P))
    E[iu] = z[P:] / w
    H = Hp + E + E.T - np.diag(np.diag(E))
    cov = None
    dof = len(idx) - A.shape[1]
    if dof > 0:
        s2 = float(np.sum((A @ z - r) ** 2)) / dof
        cov = s2 * np.linalg.pinv(A.T @ A)[:P, :P] / delta**2
    return g, H, cov


def subproblem(g, H, delta: float, x) -> np.ndarray:
    """The step ``s`` minimising ``g.s + s.H s / 2`` over ``|s| <= delta`` (the Moré-Sorensen
    characterisation, solved by bisection on the shift in the eigenbasis: a few gains), then
    clipped into the box ``x + s in [0, 1]^P``."""
    g, H, x = np.asarray(g, float), np.asarray(H, float), np.asarray(x, float)
    lam, V = np.linalg.eigh(0.5 * (H + H.T))
    gt = V.T @ g

    def s_of(mu):
        return -V @ (gt / (lam + mu))

    if lam.min() > 0 and np.linalg.norm(s_of(0.0)) <= delta:
        s = s_of(0.0)
    else:
        # |s(mu)| falls monotonically for mu > -lam_min: bisect for |s| = delta (the hard
        # case, g orthogonal to the lowest eigenvector, ends at its bracket's top, a shorter step).
        a = max(0.0, -lam.min()) + 1e-12 * max(1.0, float(np.abs(lam).max()))
        b = a + _norm_or_one(g) / delta + float(np.abs(lam).max())
        for _ in range(100):
            m = 0.5 * (a + b)
            a, b = (m, b) if np.linalg.norm(s_of(m)) > delta else (a, m)
        s = s_of(b)
    return np.clip(x + s, 0.0, 1.0) - x


def _norm_or_one(g) -> float:
    n = float(np.linalg.norm(g))
    return n if n > 0 else 1.0


def missing_direction(state: TrustRegionState, x, rng) -> np.ndarray | None:
    """The unit direction the evaluations within two radii of ``x`` span least, or ``None``
    when they span the region (smallest singular value of their displacements, in radii,
    at least :data:`POISED`)."""
    x = np.asarray(x, float)
    P, delta = x.size, float(state.delta)
    X, F = np.asarray(state.X, float), np.asarray(state.F, float)
    d = np.linalg.norm(X - x[None], axis=1)
    D = (X - x[None])[np.isfinite(F) & (d > 0) & (d <= 2 * delta)] / delta
    if len(D) >= P:
        _, sv, Vt = np.linalg.svd(D)
        if sv[-1] >= POISED:
            return None
        return Vt[-1]
    # Fewer points than gains: a direction orthogonal to those there are.
    M = np.vstack([D, rng.standard_normal((P, P))]) if len(D) else rng.standard_normal((P, P))
    Qm, _ = np.linalg.qr(M.T)
    return Qm[:, len(D)]


def radius(delta: float, rho: float, step: float, poised: bool, floor: float) -> float:
    """The next radius after a step of length ``step`` whose actual decrease was ``rho`` of
    the predicted one: doubled after a good step that reached the radius, halved (not below
    ``floor``) after a poor one while the points span the region."""
    if rho >= GROW and step >= 0.9 * delta:
        return min(MAX_RADIUS, 2.0 * delta)
    if rho < SHRINK and poised:
        return max(floor, 0.5 * delta)
    return delta
