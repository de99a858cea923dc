"""Backstepping observer of thesis chapter 5, (5.6)-(5.16) (MODEL.md 5.5), in two variants."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from ..plant import PlantParams, f64, valve_flow_factor
from ._base import AbstractObserver, copy_model, u_sup


class ThesisObserver(AbstractObserver):
    """ORACLE: observer (5.6) with the thesis's gain ``L3`` (5.16), for reproducing chapter 5.

    ``z1' = z2 + L1 (y - z1)``,
    ``z2' = (S z3 - b z2 - kl z1)/mt - L2 z1`` with ``L2 = dkl/mt`` (Theorem 5.1, so the
    copy uses the true stiffness ``kl + dkl``),
    ``z3' = (4B/Vt)(k u m(u, z3) - alpha z3/(1 + gamma|u|) - S z2) + L3 (y - z1)``, and
    ``L3 = (mt/S)(a1 e1 + a2 e2 + a3 e3 + d_max|c2| + dkl|f7| + |f6| + |g| sup|u|)`` (5.16)
    with ``a1 = 1 + kl/mt + L2`` (5.9), ``a2 = 1 - b/mt`` (5.10), ``a3 = S/mt`` (5.11),
    ``g = (4Bku/Vt)(m(u, x1) - m(u, z3))`` (5.12), ``c2 = 1 - kl/mt - L2`` (5.13),
    ``f6 = -(4 alpha S B k/(mt Vt)) e3`` (5.14), ``f7 = -((1 - b/mt)/mt) x3`` (5.15).

    ``e = (x3 - z1, x2 - z2, x1 - z3)`` are the *true* estimation errors and ``dkl`` the
    true stiffness error (MODEL.md erratum 10): no real observer can compute this gain.
    ``sup|u|`` is the valve limit ``u_max``. ``L1`` [1/s] is ours (the thesis only
    asks ``L1 >> lambda_0/2``).
    """

    state_size: ClassVar[int] = 3
    L1: jnp.ndarray = eqx.field(converter=f64, default=500.0)
    d_max: jnp.ndarray = eqx.field(converter=f64, default=0.1)

    def flow(self, t, z, y, u, x_true, params: PlantParams):
        p = params
        x1, x2, x3 = x_true[0], x_true[1], x_true[2]
        e1, e2, e3 = x3 - z[0], x2 - z[1], x1 - z[2]
        L2 = p.dkl / p.mt
        a1 = 1.0 + p.kl / p.mt + L2
        a2 = 1.0 - p.b / p.mt
        a3 = p.S / p.mt
        g = (p.hydraulic_gain * p.k * u) * (valve_flow_factor(u, x1, p) - valve_flow_factor(u, z[2], p))
        c2 = 1.0 - p.kl / p.mt - L2
        f6 = -(p.leak_force_gain * p.k / p.mt) * e3
        f7 = -((1.0 - p.b / p.mt) / p.mt) * x3
        L3 = (p.mt / p.S) * (
            a1 * e1 + a2 * e2 + a3 * e3
            + self.d_max * jnp.abs(c2) + p.dkl * jnp.abs(f7) + jnp.abs(f6) + jnp.abs(g) * u_sup(u, p)
        )
        innov = y - z[0]
        dz = copy_model(z, u, p, p.kl)
        return dz + jnp.stack([self.L1 * innov, -L2 * z[0], L3 * innov])


def high_gain_gains(omega, p: PlantParams):
    """``(L1, L2, L3) = (3 w, 3 w^2, (mt/S) w^3)``: the binomial gains of ``(s + w)^3``
    scaled to the chain ``z1 -> z2 -> (S/mt) z3``.

    Linearised about rest (``u = 0``, leakage slope ``c = 4 B alpha/Vt``), the error
    ``(x3 - z1, x2 - z2, x1 - z3)`` has the characteristic polynomial
    ``s^3 + (L1 + b/mt + c) s^2 + (L1 (b/mt + c) + bc/mt + wh^2 + L2 + kl/mt) s
    + (L1 (wh^2 + bc/mt) + (L2 + kl/mt) c + w^3)``, ``wh`` the hydraulic natural
    frequency: about ``s^3 + 3w s^2 + (3w^2 + wh^2) s + w^3 + 3w wh^2``. Routh:
    ``3w (3w^2 + wh^2) > w^3 + 3w wh^2`` for every ``w > 0``, so it is stable at any bandwidth.
    """
    return 3.0 * omega, 3.0 * omega**2, (p.mt / p.S) * omega**3


def high_gain_flow(z, y, u, p: PlantParams, omega, stiffness):
    """``copy(z, u; stiffness) + (L1, L2, L3)(y - z1)`` with the gains of :func:`high_gain_gains`."""
    return copy_model(z, u, p, stiffness) + jnp.stack(high_gain_gains(omega, p)) * (y - z[0])


class HighGainObserver(AbstractObserver):
    """IMPLEMENTABLE: observer (5.6) with constant gains from the output innovation only.

    ``z' = copy(z, u; kl) + (L1, L2, L3) (y - z1)`` with the gains of
    :func:`high_gain_gains` at bandwidth ``omega`` [rad/s]. The copy uses the nominal
    stiffness ``kl``; it never reads ``dkl`` or the true state. The stiffness error biases
    the estimates (mostly the pressure, which absorbs the force error ``dkl x3/S``);
    sensor noise enters through ``L3 ~ omega^3``: that is the bandwidth trade-off.
    """

    state_size: ClassVar[int] = 3
    omega: jnp.ndarray = eqx.field(converter=f64, default=1000.0)

    def flow(self, t, z, y, u, x_true, params: PlantParams):
        del x_true
        return high_gain_flow(z, y, u, params, self.omega, params.kl)
