"""High-gain adaptive observer of thesis section 6.2, (6.28)-(6.37) (MODEL.md 5.8).

Both variants carry a fourth state, the stiffness-error estimate ``theta_hat`` [N/m]
(the copy's stiffness is ``kl + theta_hat``), projected onto ``[-dkl_bound, dkl_bound]``
after each sample interval, and start from ``theta_hat = 0`` (the nominal model).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from ..plant import PlantParams, f64, valve_flow_factor
from ._base import AbstractObserver, copy_model, u_sup
from .backstepping import high_gain_flow, high_gain_gains


class AbstractAdaptiveObserver(AbstractObserver):
    """An observer that also estimates the stiffness error: ``z[3]`` [N/m], projected
    onto ``|dkl_hat| <= dkl_bound``."""

    state_size: ClassVar[int] = 4
    dkl_bound: eqx.AbstractVar[jnp.ndarray]

    def project(self, z, params: PlantParams):
        z = super().project(z, params)
        return z.at[3].set(jnp.clip(z[3], -self.dkl_bound, self.dkl_bound))

    def thetas(self, z):
        return z[3:4]


class AdaptiveThesisObserver(AbstractAdaptiveObserver):
    """ORACLE: (6.28) with ``L2 = theta_hat/mt`` and ``L3`` of (6.37), for reproducing 6.9-6.16.

    With the true errors ``c = (x3 - z1, x2 - z2, x1 - z3)``:
    ``a1 = 1 - mt L2`` (6.31), ``a2 = 1 - b/mt`` (6.32), ``a3 = S/mt`` (6.33), ``mu = d_max`` (6.35),
    ``P = (kl L1/mt - a1 L1) c1 + (1 + a1 - a2 b/mt - a2 L2 - 4 a3 B S/Vt) c2 + (a2 S/mt) c3
    - (a2 kl/mt) z1 + (kl/mt) z2 + a2 L2 x3`` (6.36),
    ``h = a1 c1 + a2 c2 + a3 c3 - (kl/mt) z1``,
    ``L3 = (h + |P| + a1 mu + (a2/mt)|theta_hat| + (4 a3 alpha B/Vt)|c3|
    + (4 a3 B k/Vt)|g| sup|u|)/a3`` (6.37) with ``g = m(u, x1) - m(u, z3)`` (the factor
    ``4Bk/Vt`` that (5.12) puts in ``g`` is already outside it in (6.37)).
    The thesis prints no update law for ``theta_hat``; the one that cancels the
    ``theta_tilde`` bracket of (6.49) is ``theta_hat' = gamma1 (x3 c2 + a2 x3 h)/mt``.
    Every one of these reads the true state: no real observer can run it.
    """

    L1: jnp.ndarray = eqx.field(converter=f64, default=500.0)
    gamma1: jnp.ndarray = eqx.field(converter=f64, default=8.0)
    d_max: jnp.ndarray = eqx.field(converter=f64, default=0.1)
    dkl_bound: jnp.ndarray = eqx.field(converter=f64, default=6250.0)

    def flow(self, t, z, y, u, x_true, params: PlantParams):
        p = params
        x1, x2, x3 = x_true[0], x_true[1], x_true[2]
        th = z[3]
        c1, c2, c3 = x3 - z[0], x2 - z[1], x1 - z[2]
        L1, L2 = self.L1, th / p.mt
        a1 = 1.0 - p.mt * L2
        a2 = 1.0 - p.b / p.mt
        a3 = p.S / p.mt
        P = ((p.kl * L1 / p.mt - a1 * L1) * c1
             + (1.0 + a1 - a2 * p.b / p.mt - a2 * L2 - 4.0 * a3 * p.B * p.S / p.Vt) * c2
             + (a2 * p.S / p.mt) * c3 - (a2 * p.kl / p.mt) * z[0] + (p.kl / p.mt) * z[1] + a2 * L2 * x3)
        h = a1 * c1 + a2 * c2 + a3 * c3 - (p.kl / p.mt) * z[0]
        g = valve_flow_factor(u, x1, p) - valve_flow_factor(u, z[2], p)
        L3 = (h + jnp.abs(P) + a1 * self.d_max + (a2 / p.mt) * jnp.abs(th)
              + (4.0 * a3 * p.alpha * p.B / p.Vt) * jnp.abs(c3)
              + (4.0 * a3 * p.B * p.k / p.Vt) * jnp.abs(g) * u_sup(u, p)) / a3
        innov = y - z[0]
        dz = copy_model(z[:3], u, p, p.kl + th) + jnp.stack([L1 * innov, 0.0, L3 * innov])
        dth = self.gamma1 * (x3 * c2 + a2 * x3 * h) / p.mt
        return jnp.concatenate([dz, dth[None]])


class AdaptiveHighGainObserver(AbstractAdaptiveObserver):
    """IMPLEMENTABLE: the high-gain observer of 5.5 plus a gradient estimate of the
    stiffness error driven by the output innovation ``e_y = y - z1``.

    ``z' = copy(z, u; kl + theta_hat) + (L1, L2, L3) e_y`` (gains of
    :func:`~ehss_jax.observers.high_gain_gains`) and
    ``theta_hat' = -gamma1 (S L3 / c) e_y z1 / (z1^2 + x_n^2)``,
    ``c = (4B/Vt)(k|u| / (2 m(u, z3)) + alpha/(1 + gamma|u|))`` [1/s].

    Derivation (quasi-static, ``x2 ~ 0``): a stiffness error ``D = dkl - theta_hat`` is a
    force ``D x3`` that the pressure estimate absorbs, ``x1 - z3 ~ -D x3/S``; the pressure
    copy then leaks back at rate ``c`` (the valve and leakage slope ``-d z3'/d z3``),
    which the injection balances with ``e_y ~ c (x1 - z3)/L3``. So ``-S L3 e_y/(c x3)``
    measures ``D``, and the update is a normalised gradient on it, ``D' ~ -gamma1 D``
    for ``|x3| >> x_n``: ``gamma1`` [1/s] is the adaptation rate. ``x_n`` [m] keeps it
    quiet near ``x3 = 0``, where the stiffness is unobservable. Under fast references
    the quasi-static balance fails and the estimate is biased; the claims table
    measures it.
    """

    omega: jnp.ndarray = eqx.field(converter=f64, default=1000.0)
    gamma1: jnp.ndarray = eqx.field(converter=f64, default=8.0)
    x_n: jnp.ndarray = eqx.field(converter=f64, default=0.01)
    dkl_bound: jnp.ndarray = eqx.field(converter=f64, default=6250.0)

    def flow(self, t, z, y, u, x_true, params: PlantParams):
        del x_true
        p = params
        th = z[3]
        L3 = high_gain_gains(self.omega, p)[2]
        innov = y - z[0]
        dz = high_gain_flow(z[:3], y, u, p, self.omega, p.kl + th)
        au = jnp.abs(u)
        c = p.hydraulic_gain * (p.k * au / (2.0 * valve_flow_factor(u, z[2], p))
                                  + p.alpha / (1.0 + p.gamma * au))
        dth = -self.gamma1 * (p.S * L3 / c) * innov * z[0] / (z[0] ** 2 + self.x_n**2)
        return jnp.concatenate([dz, dth[None]])
