"""The controller interface and the algebra every backstepping law shares."""

from __future__ import annotations

import abc
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax.numpy as jnp

from .._numerics import safe_sqrt, sgn
from ..plant import PlantParams


class AbstractController(eqx.Module):
    """One control law. Gains are numeric fields; anything that evolves is ``state``.

    ``init(params) -> state`` gives the initial controller state, and
    ``step(t, y, state, ref, params) -> (u, state)`` maps the measurement ``y``
    (here the full state ``(x1, x2, x3)``, or its estimate under output
    feedback) and ``ref = (r, r', r'', r''')`` at time ``t`` to the valve current
    ``u`` [A] held over the next sample period. ``params`` is the *nominal*
    model: a law may read ``kl`` but never ``dkl``.

    A law with ``continuous = True`` (the adaptive ones) has a state that evolves in
    continuous time: the closed loop integrates ``flow(t, y, state, ref, u, params)``
    with the plant over each sample interval (``y`` and ``ref`` at the solver's stage
    time, ``u`` held) and then applies ``project(state, params)``.
    ``thetas(state)`` exposes parameter estimates to the metrics (``None``: none).
    """

    continuous: ClassVar[bool] = False

    def init(self, params: PlantParams) -> Any:
        del params
        return ()

    def flow(self, t, y, state, ref, u, params: PlantParams):
        raise NotImplementedError

    def project(self, state, params: PlantParams):
        del params
        return state

    def thetas(self, state):
        del state
        return None

    @abc.abstractmethod
    def step(self, t, y, state, ref, params: PlantParams):
        ...


class ErrorCoordinates(NamedTuple):
    """Backstepping error coordinates of MODEL.md section 5 (nominal ``beta_hat = kl``)."""

    e1: jnp.ndarray    # position error x3 - r [m]
    e2: jnp.ndarray    # velocity error x2 - r' [m/s]
    e3: jnp.ndarray    # nominal acceleration error [m/s^2]
    F0: jnp.ndarray    # known part of e3' without u, leakage or d [m/s^3]
    leak: jnp.ndarray  # leakage term; enters e3' as -leak/(1 + gamma|u|) [m/s^3]
    A: jnp.ndarray     # input gain 4 B S k / (mt Vt)
    m_min: jnp.ndarray  # sqrt(max(Pd - |x1|, eps Pd)), lower bound on m(u, x1)


def error_coordinates(y, ref, p: PlantParams, eps) -> ErrorCoordinates:
    """``e1, e2, e3, F0, leak, A, m_min`` from state ``y = (x1, x2, x3)``.

    With ``a = (S x1 - b x2 - kl x3)/mt`` the nominal acceleration, ``e3 = a - r''``
    and, differentiating ``a`` along (4.1), ``e3' = F0 + A m u - leak/(1 + gamma|u|)
    - (kl/mt) d`` with ``F0 = -(4BS^2/(mt Vt)) x2 - (b/mt)(e3 + r'') - (kl/mt) x2 - r'''``
    (erratum 4: the thesis writes ``r''`` for ``r'''``).
    """
    x1, x2, x3 = y[0], y[1], y[2]
    r, r1, r2, r3 = ref[0], ref[1], ref[2], ref[3]
    e1 = x3 - r
    e2 = x2 - r1
    e3 = (p.S * x1 - p.b * x2 - p.kl * x3) / p.mt - r2
    F0 = (
        -(p.hydraulic_stiffness / p.mt) * x2
        - (p.b / p.mt) * (e3 + r2)
        - (p.kl / p.mt) * x2
        - r3
    )
    leak = (p.leak_force_gain / p.mt) * x1
    A = p.valve_force_gain / p.mt
    m_min = safe_sqrt(jnp.maximum(p.Pd - jnp.abs(x1), eps * p.Pd))
    return ErrorCoordinates(e1, e2, e3, F0, leak, A, m_min)


def valve_denominator(num, x1, p: PlantParams, eps):
    """``(4BSk/Vt) sqrt(max(Pd - sign(num) x1, eps Pd))`` of (4.56)/(4.58).

    The denominator is positive, so ``sign(u) = sign(num)``, which resolves the
    two cases of the thesis's SMC laws.
    """
    return p.valve_force_gain * safe_sqrt(
        jnp.maximum(p.Pd - jnp.sign(num) * x1, eps * p.Pd)
    )


def constant_gains(lam):
    """``a1 = 3/2 + lam, a2 = 1 + 1/lam^3 + 1/(2 lam), a3 = 1/lam^4`` of (4.12) = (6.71)."""
    return 1.5 + lam, 1.0 + 1.0 / lam**3 + 1.0 / (2.0 * lam), 1.0 / lam**4


def robust_current(h, bound, ko, phi, a3, c: ErrorCoordinates):
    """The robust tail every backstepping law ends with: ``v = -ko h - sgn(h) bound``
    ((4.7), (4.32), (6.7), (6.84), erratum 1: with ``sgn(h)``) and the current
    ``u = v / (a3 A m_min)`` [A] ((4.6), erratum 2: ``a3`` in the denominator)."""
    v = -ko * h - sgn(h, phi) * bound
    return v / (a3 * c.A * c.m_min)
