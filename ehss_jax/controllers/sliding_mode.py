"""Sliding-mode benchmarks of thesis section 4.3 (Kolsi-Gdoura et al. 2014; MODEL.md 5.3, 5.4)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from .._numerics import sgn
from ..plant import PlantParams, f64
from ._base import AbstractController, valve_denominator


class SlidingModeClassical(AbstractController):
    """Sliding mode on the classical surface, thesis (4.54)-(4.56), section 4.3.1.

    ``C2 = 2 lam_s mt - b`` (4.54, erratum 6), ``C3 = lam_s^2 mt - kl``. With
    ``e = x3 - r`` the surface is ``sigma = mt (e'' + 2 lam_s e' + lam_s^2 e)`` using the
    nominal acceleration, i.e. ``sigma = S x1 - b x2 - kl x3 - mt r'' + 2 lam_s mt (x2 - r')
    + lam_s^2 mt (x3 - r)``, and ``sigma' = -W sgn(sigma)`` (leakage neglected) gives
    ``num = -W sgn(sigma) - (C2/mt)(S x1 - b x2 - kl x3) + (4BS^2/Vt - C3) x2
    + mt (r''' + 2 lam_s r'' + lam_s^2 r')``, ``u = num / ((4BSk/Vt) sqrt(Pd - sign(num) x1))``.
    For a constant reference ``xr`` this is exactly (4.55)-(4.56):
    ``sigma = S x1 + C2 x2 + C3 (x3 - xr) - kl xr``.

    The thesis gives no ``lam_s``; the default 20 rad/s is ours.
    """

    lam_s: jnp.ndarray = eqx.field(converter=f64, default=20.0)
    W: jnp.ndarray = eqx.field(converter=f64, default=1e7)
    phi: jnp.ndarray = eqx.field(converter=f64, default=0.0)
    eps: jnp.ndarray = eqx.field(converter=f64, default=1e-3)

    def step(self, t, y, state, ref, params: PlantParams):
        p = params
        x1, x2, x3 = y[0], y[1], y[2]
        r, r1, r2, r3 = ref[0], ref[1], ref[2], ref[3]
        ls = self.lam_s
        C2 = 2.0 * ls * p.mt - p.b
        C3 = ls**2 * p.mt - p.kl
        force = p.S * x1 - p.b * x2 - p.kl * x3
        sigma = force - p.mt * r2 + 2.0 * ls * p.mt * (x2 - r1) + ls**2 * p.mt * (x3 - r)
        num = (
            -self.W * sgn(sigma, self.phi)
            - (C2 / p.mt) * force
            + (p.hydraulic_stiffness - C3) * x2
            + p.mt * (r3 + 2.0 * ls * r2 + ls**2 * r1)
        )
        return num / valve_denominator(num, x1, p, self.eps), state


class SlidingModeDiscontinuous(AbstractController):
    """Sliding mode with two discontinuous surfaces, thesis (4.57)-(4.58), section 4.3.2.

    ``s1 = x2 + W3 (x3 - xr) + W2 sgn(x3 - xr)``,
    ``sigma = S x1 + (mt W3 - b) x2 - kl x3 + mt W1 sgn(s1)``,
    ``num = -W sgn(sigma) + (4BS alpha/Vt + bS/mt - S W3) x1
    + (4BS^2/Vt - b^2/mt + kl + b W3) x2 + (kl W3 - b kl/mt) x3`` (erratum 7: ``W4`` is
    ``W3``, and the ``x3`` coefficient is derived), ``u = num / ((4BSk/Vt) sqrt(Pd - sign(num) x1))``.
    The Dirac terms of (4.57)-(4.58) vanish almost everywhere and are dropped.
    A law for a constant ``xr``: ``r(t)`` is used as ``xr``, without its derivatives.
    Boundary layers: ``phi`` for ``sigma``, ``phi1`` for ``s1``, ``phi2`` for ``x3 - xr``.
    """

    W: jnp.ndarray = eqx.field(converter=f64, default=1e7)
    W1: jnp.ndarray = eqx.field(converter=f64, default=100.0)
    W2: jnp.ndarray = eqx.field(converter=f64, default=0.15)
    W3: jnp.ndarray = eqx.field(converter=f64, default=20.0)
    phi: jnp.ndarray = eqx.field(converter=f64, default=0.0)
    phi1: jnp.ndarray = eqx.field(converter=f64, default=0.0)
    phi2: jnp.ndarray = eqx.field(converter=f64, default=0.0)
    eps: jnp.ndarray = eqx.field(converter=f64, default=1e-3)

    def step(self, t, y, state, ref, params: PlantParams):
        p = params
        x1, x2, x3 = y[0], y[1], y[2]
        xr = ref[0]
        s1 = x2 + self.W3 * (x3 - xr) + self.W2 * sgn(x3 - xr, self.phi2)
        sigma = p.S * x1 + (p.mt * self.W3 - p.b) * x2 - p.kl * x3 + p.mt * self.W1 * sgn(s1, self.phi1)
        num = (
            -self.W * sgn(sigma, self.phi)
            + (p.leak_force_gain + p.b * p.S / p.mt - p.S * self.W3) * x1
            + (p.hydraulic_stiffness - p.b**2 / p.mt + p.kl + p.b * self.W3) * x2
            + (p.kl * self.W3 - p.b * p.kl / p.mt) * x3
        )
        return num / valve_denominator(num, x1, p, self.eps), state
