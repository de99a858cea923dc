"""Robust backstepping laws of thesis chapter 4 (MODEL.md 5.1, 5.2)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from ..plant import PlantParams, f64
from ._base import AbstractController, constant_gains, error_coordinates, robust_current


class BacksteppingConstant(AbstractController):
    """Backstepping with constant gain ``lam``, thesis (4.6)-(4.12), section 4.1.

    ``a1 = 3/2 + lam, a2 = 1 + 1/lam^3 + 1/(2 lam), a3 = 1/lam^4`` (4.12),
    ``h = a1 e1 + a2 e2 + a3 e3``,
    ``f1 = (e2 + lam e1) + a1 e2 + a2 e3 + a3 F0`` (4.10, erratum 4: ``r'''``),
    ``c1 = a1 - a3 kl/mt`` (4.9), ``f2 = a3 leak`` (4.11, erratum 5: with ``4B/Vt``),
    ``v = -ko h - sgn(h)(|f1| + d_max|c1| + |f2|)`` (4.7, erratum 1: ``sgn(h)``),
    ``u = v / (a3 A m_min)`` (4.6, erratum 2: ``a3`` in the denominator).

    Lyapunov function ``V = e1^2/2 + (e2 + lam e1)^2/(2 lam^4) + h^2/2``.
    ``phi`` [units of h] is the boundary layer of ``sgn`` (0: pure sign);
    ``eps`` floors ``Pd - |x1|`` at ``eps Pd`` in ``m_min``.
    """

    lam: jnp.ndarray = eqx.field(converter=f64, default=20.0)
    ko: jnp.ndarray = eqx.field(converter=f64, default=1.0)
    d_max: jnp.ndarray = eqx.field(converter=f64, default=0.1)
    phi: jnp.ndarray = eqx.field(converter=f64, default=0.0)
    eps: jnp.ndarray = eqx.field(converter=f64, default=1e-3)

    def step(self, t, y, state, ref, params: PlantParams):
        c = error_coordinates(y, ref, params, self.eps)
        lam = self.lam
        a1, a2, a3 = constant_gains(lam)
        h = a1 * c.e1 + a2 * c.e2 + a3 * c.e3
        f1 = (c.e2 + lam * c.e1) + a1 * c.e2 + a2 * c.e3 + a3 * c.F0
        c1 = a1 - a3 * params.kl / params.mt
        f2 = a3 * c.leak
        bound = jnp.abs(f1) + self.d_max * jnp.abs(c1) + jnp.abs(f2)
        return robust_current(h, bound, self.ko, self.phi, a3, c), state


def time_varying_gain(t, lam_max, eps1):
    """``lam(t) = lam_max (1 - exp(-eps1 t))`` and ``lam' = eps1 (lam_max - lam)`` (4.30)."""
    lam = lam_max * (1.0 - jnp.exp(-eps1 * t))
    return lam, eps1 * (lam_max - lam)


class BacksteppingTimeVarying(AbstractController):
    """Backstepping with time-varying gain, thesis (4.30)-(4.35), section 4.2.

    ``lam(t) = lam_max (1 - exp(-eps1 t))`` (4.30), evaluated from ``t`` itself so the
    law needs no state,
    ``a1 = 3/2 + eps1 lam_max + lam + (eps1/2) lam_max lam + lam^4/2``,
    ``a2 = 1 + lam + lam^3/2 + (eps1/2) lam_max``, ``a3 = 1``,
    ``a1' = lam' (1 + (eps1/2) lam_max + 2 lam^3)``, ``a2' = lam' (1 + (3/2) lam^2)``,
    ``h = a1 e1 + a2 e2 + a3 e3`` (erratum 3),
    ``f3 = (e2 + lam e1) + a1 e2 + a2 e3 + a3 F0 + a1' e1 + a2' e2`` (4.33, erratum 4),
    ``c2 = a1 - a3 kl/mt`` (4.35), ``f4 = a3 leak`` (4.34, erratum 5),
    ``v = -ko h - sgn(h)(|f3| + d_max|c2| + |f4|)`` (4.32, erratum 1),
    ``u = v / (a3 A m_min)``.
    """

    lam_max: jnp.ndarray = eqx.field(converter=f64, default=35.0)
    eps1: jnp.ndarray = eqx.field(converter=f64, default=0.9)
    ko: jnp.ndarray = eqx.field(converter=f64, default=1.0)
    d_max: jnp.ndarray = eqx.field(converter=f64, default=0.1)
    phi: jnp.ndarray = eqx.field(converter=f64, default=0.0)
    eps: jnp.ndarray = eqx.field(converter=f64, default=1e-3)

    def step(self, t, y, state, ref, params: PlantParams):
        c = error_coordinates(y, ref, params, self.eps)
        lam, dlam = time_varying_gain(t, self.lam_max, self.eps1)
        half_eps_lmax = 0.5 * self.eps1 * self.lam_max
        a1 = 1.5 + self.eps1 * self.lam_max + lam + half_eps_lmax * lam + 0.5 * lam**4
        a2 = 1.0 + lam + 0.5 * lam**3 + half_eps_lmax
        a3 = 1.0
        da1 = dlam * (1.0 + half_eps_lmax + 2.0 * lam**3)
        da2 = dlam * (1.0 + 1.5 * lam**2)
        h = a1 * c.e1 + a2 * c.e2 + a3 * c.e3
        f3 = (c.e2 + lam * c.e1) + a1 * c.e2 + a2 * c.e3 + a3 * c.F0 + da1 * c.e1 + da2 * c.e2
        c2 = a1 - a3 * params.kl / params.mt
        f4 = a3 * c.leak
        bound = jnp.abs(f3) + self.d_max * jnp.abs(c2) + jnp.abs(f4)
        return robust_current(h, bound, self.ko, self.phi, a3, c), state
