"""Robust adaptive backstepping of thesis chapter 6 (MODEL.md 5.6, 5.7).

The parameter estimates are the controller's state, a continuous one: the closed
loop integrates :meth:`flow` with the plant over each sample interval and then
applies :meth:`project`, which clips every estimate into its box.

Adaptation gain. The thesis writes one scalar ``gamma``, but its estimates differ by
ten orders of magnitude in scale (``theta2 ~ -3e5 1/s^2``, ``theta3 ~ -1e-3``). The
proofs hold unchanged for any diagonal positive gain (``V4 = theta_tilde^T
Gamma^-1 theta_tilde / 2``), so we use ``Gamma_i = Gamma * w_i^2`` with ``w_i`` the
half-width of estimate ``i``'s box: ``Gamma`` [1/s per unit of normalised estimate]
adapts every estimate in units of its own box.
"""

from __future__ import annotations

import abc
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax.numpy as jnp

from ..plant import PlantParams, f64
from ._base import AbstractController, ErrorCoordinates, constant_gains, error_coordinates, robust_current


class AbstractAdaptive(AbstractController):
    """A law whose state is its parameter estimates, evolving in continuous time
    (``flow``) and clipped after each interval into the box ``nominal +- box_halfwidth``."""

    continuous: ClassVar[bool] = True

    @abc.abstractmethod
    def nominal(self, p: PlantParams):
        """The initial estimates, from the nominal model."""

    @abc.abstractmethod
    def box_halfwidth(self, p: PlantParams):
        """Half-widths of the projection box around :meth:`nominal`."""

    def init(self, params: PlantParams):
        return self.nominal(params)

    def project(self, state, params: PlantParams):
        c, w = self.nominal(params), self.box_halfwidth(params)
        return jnp.clip(state, c - w, c + w)

    def thetas(self, state):
        return state


class RobustAdaptive(AbstractAdaptive):
    """Robust adaptive backstepping, thesis case 1, (6.1)-(6.7).

    State ``theta_hat = (theta1, theta2, theta3, theta_d)`` for ``e3' = theta^T xi - theta_d d
    - r''' + A m u``, ``xi = (x3, x2, x1)``. With ``e3`` the nominal acceleration error of
    chapter 4 (``kl``, since the true stiffness is unknown), differentiating along (4.1)
    gives ``theta1 = b beta/mt^2`` (the one that holds ``dkl``),
    ``theta2 = -kl/mt + b^2/mt^2 - 4BS^2/(mt Vt)``,
    ``theta3 = -bS/mt^2 - 4BS alpha/(mt Vt (1 + gamma|u|))``, ``theta_d = kl/mt``
    (MODEL.md 5.6 writes them for a true-stiffness ``e3``; that one is not measurable).
    Estimates start at the nominal values (``beta = kl``, ``u = 0``).

    ``a1, a2, a3`` of (4.12), ``h = a1 e1 + a2 e2 + a3 e3``, ``g = lam e1 + (1 + a1) e2 + a2 e3`` (6.5),
    ``theta_hat' = Gamma a3 h xi`` (6.6, erratum 8: ``h``, not ``|h|``),
    ``theta_d_hat' = Gamma a3 |h| d_max`` (6.6),
    ``v = -ko h - sgn(h)(|g| + |a1 - a3 theta_d_hat| d_max + a3(|theta_hat^T xi| + |r'''|))``
    (6.7, errata 1 and 4), ``u = v/(a3 A m_min)`` (6.7).
    ``|r'''(t)|`` replaces ``sup |r'''|``: the bound (6.24) needs only ``|r'''(t)|``, so it
    is never weaker. Box: ``nominal +- box |nominal|`` per estimate (default ``box = 1``:
    each in ``[0, 2 nominal]``), which holds the true values for ``|dkl| < kl``.
    ``Gamma = 20`` by the experiment of ``benchmarks/adaptation_gain.py``: for ``Gamma``
    from 0 to 2000 and ``dkl`` from -10000 to 10000 the steady-state error is the same
    to 0.001 mm and no estimate approaches its true value (the robust terms, not the
    estimates, do the work), so ``Gamma`` only sets how fast the estimates wander.
    """

    lam: jnp.ndarray = eqx.field(converter=f64, default=20.0)
    ko: jnp.ndarray = eqx.field(converter=f64, default=1.0)
    d_max: jnp.ndarray = eqx.field(converter=f64, default=0.1)
    Gamma: jnp.ndarray = eqx.field(converter=f64, default=20.0)
    box: jnp.ndarray = eqx.field(converter=f64, default=1.0)
    phi: jnp.ndarray = eqx.field(converter=f64, default=0.0)
    eps: jnp.ndarray = eqx.field(converter=f64, default=1e-3)

    def nominal(self, p: PlantParams):
        return jnp.stack([
            p.b * p.kl / p.mt**2,
            -p.kl / p.mt + p.b**2 / p.mt**2 - p.hydraulic_stiffness / p.mt,
            -p.b * p.S / p.mt**2 - p.leak_force_gain / p.mt,
            p.kl / p.mt,
        ])

    def box_halfwidth(self, p: PlantParams):
        return self.box * jnp.abs(self.nominal(p))

    def _h(self, y, ref, p):
        c = error_coordinates(y, ref, p, self.eps)
        a1, a2, a3 = constant_gains(self.lam)
        xi = jnp.stack([y[2], y[1], y[0]])
        return c, a1, a2, a3, a1 * c.e1 + a2 * c.e2 + a3 * c.e3, xi

    def step(self, t, y, state, ref, params: PlantParams):
        c, a1, a2, a3, h, xi = self._h(y, ref, params)
        g = self.lam * c.e1 + (1.0 + a1) * c.e2 + a2 * c.e3
        robust = (jnp.abs(g) + jnp.abs(a1 - a3 * state[3]) * self.d_max
                  + a3 * (jnp.abs(state[:3] @ xi) + jnp.abs(ref[3])))
        return robust_current(h, robust, self.ko, self.phi, a3, c), state

    def flow(self, t, y, state, ref, u, params: PlantParams):
        _, _, _, a3, h, xi = self._h(y, ref, params)
        rate = jnp.concatenate([a3 * h * xi, (a3 * jnp.abs(h) * self.d_max)[None]])
        return self.Gamma * self.box_halfwidth(params) ** 2 * rate


class _ContactTerms(NamedTuple):
    c: ErrorCoordinates
    phi: jnp.ndarray       # (1, x3^2)
    beta_hat: jnp.ndarray  # theta_hat^T phi [N/m]
    e3: jnp.ndarray
    a1: jnp.ndarray
    a2: jnp.ndarray
    a3: jnp.ndarray
    h: jnp.ndarray
    A1: jnp.ndarray        # a3 b/mt^2 (6.74)
    A2: jnp.ndarray        # a3/mt
    F1: jnp.ndarray        # F_max/mt^2, bound of Delta F1 (6.60)


class ContactAdaptive(AbstractAdaptive):
    """Adaptive backstepping for the nonlinear ground contact, thesis case 2, (6.57)-(6.84).

    Stiffness ``beta = theta^T phi(x3)``, ``phi = (1, x3^2)`` (our contact model, see
    :class:`~ehss_jax.plant.Contact`), damping ``b + Df`` with ``|Df| <= F_max`` [kg/s].
    State ``(theta_1, theta_2, theta_d1, theta_d2)``: ``theta_hat`` for ``theta`` and
    ``theta_d_hat`` for ``theta_d = theta/mt``, starting at ``(kl, 0)`` and ``(kl/mt, 0)``.

    ``beta_hat = theta_hat^T phi``; ``e3 = (S x1 - b x2 - beta_hat x3)/mt - r''`` (the
    certainty-equivalence acceleration error); ``a1, a2, a3`` of (6.71);
    ``h = a1 e1 + a2 e2 + a3 e3``;
    ``g = (e2 + lam e1) + a1 e2 + a2 e3 + a3 ((b^2/mt^2 - 4BS^2/(mt Vt)) x2 - (bS/mt^2) x1)``
    (6.73: its last term is printed ``(b0 S/mt) xi3``; (6.61) gives ``-a3 (b0 S/mt^2) xi3``);
    ``A1 = a3 b/mt^2``, ``A2 = a3/mt`` (6.74);
    the perturbation bounds of (6.60) follow from ``|Df| <= F_max``: ``F1 = F_max/mt^2``,
    ``F2 = (2 b F_max + F_max^2)/mt^2``, ``F3 = S F_max/mt^2`` (the thesis's ``F_max^3`` and
    ``S/mt`` are dimensionally wrong);
    ``Phi = A1|beta_hat||x3| + A2|beta_hat||x2| + a3 F1|beta_hat||x3| + a3|r'''|`` (6.80);
    ``v = -ko h - sgn(h)(|g| + |a1 - a3 theta_d_hat^T phi| d_max + Phi + a3 F3|x1| + a3 F2|x2|
    + a3 leak)`` (6.84 with erratum 1, and the leakage bound ``A3|h||xi3|`` the thesis
    derives below (6.82) but leaves out of (6.84)); ``u = v/(a3 A m_min)`` (6.83).
    Update (6.79): ``theta_hat' = Gamma (A1 h phi x3 - A2 h phi x2 + a3 F1 |h||x3| phi)``,
    ``theta_d_hat' = Gamma a3 |h| phi d_max`` (the thesis's ``F_max|xi1|phi`` and
    ``-gamma2 a3 phi d_max`` lack the ``|h|`` without which neither cross term of (6.78)
    cancels, and the second has the sign of 5.6's ``theta_d`` law). Box:
    ``theta_1 in kl (1 +- box)``, ``theta_2 in +-g1_bound``, ``theta_d = theta box / mt``.
    """

    lam: jnp.ndarray = eqx.field(converter=f64, default=20.0)
    ko: jnp.ndarray = eqx.field(converter=f64, default=1.0)
    d_max: jnp.ndarray = eqx.field(converter=f64, default=0.1)
    F_max: jnp.ndarray = eqx.field(converter=f64, default=118.0)
    Gamma: jnp.ndarray = eqx.field(converter=f64, default=20.0)
    box: jnp.ndarray = eqx.field(converter=f64, default=0.5)
    g1_bound: jnp.ndarray = eqx.field(converter=f64, default=5e5)
    phi: jnp.ndarray = eqx.field(converter=f64, default=0.0)
    eps: jnp.ndarray = eqx.field(converter=f64, default=1e-3)

    def nominal(self, p: PlantParams):
        z = jnp.zeros(())
        return jnp.stack([p.kl, z, p.kl / p.mt, z])

    def box_halfwidth(self, p: PlantParams):
        w = jnp.stack([self.box * p.kl, self.g1_bound])
        return jnp.concatenate([w, w / p.mt])

    def _terms(self, y, state, ref, p) -> "_ContactTerms":
        x1, x2, x3 = y[0], y[1], y[2]
        phi = jnp.stack([jnp.ones_like(x3), x3 * x3])
        beta_hat = state[:2] @ phi
        c = error_coordinates(y, ref, p, self.eps)
        e3 = (p.S * x1 - p.b * x2 - beta_hat * x3) / p.mt - ref[2]
        a1, a2, a3 = constant_gains(self.lam)
        h = a1 * c.e1 + a2 * c.e2 + a3 * e3
        return _ContactTerms(c, phi, beta_hat, e3, a1, a2, a3, h,
                             A1=a3 * p.b / p.mt**2, A2=a3 / p.mt, F1=self.F_max / p.mt**2)

    def step(self, t, y, state, ref, params: PlantParams):
        p = params
        x1, x2, x3 = y[0], y[1], y[2]
        k = self._terms(y, state, ref, p)
        g = ((k.c.e2 + self.lam * k.c.e1) + k.a1 * k.c.e2 + k.a2 * k.e3
             + k.a3 * ((p.b**2 / p.mt**2 - p.hydraulic_stiffness / p.mt) * x2 - (p.b * p.S / p.mt**2) * x1))
        F2 = (2.0 * p.b * self.F_max + self.F_max**2) / p.mt**2
        F3 = p.S * self.F_max / p.mt**2
        ab = jnp.abs(k.beta_hat)
        Phi = (k.A1 * ab * jnp.abs(x3) + k.A2 * ab * jnp.abs(x2) + k.a3 * k.F1 * ab * jnp.abs(x3)
               + k.a3 * jnp.abs(ref[3]))
        robust = (jnp.abs(g) + jnp.abs(k.a1 - k.a3 * (state[2:] @ k.phi)) * self.d_max + Phi
                  + k.a3 * F3 * jnp.abs(x1) + k.a3 * F2 * jnp.abs(x2) + k.a3 * jnp.abs(k.c.leak))
        return robust_current(k.h, robust, self.ko, self.phi, k.a3, k.c), state

    def flow(self, t, y, state, ref, u, params: PlantParams):
        x2, x3 = y[1], y[2]
        k = self._terms(y, state, ref, params)
        dth = (k.A1 * k.h * x3 - k.A2 * k.h * x2 + k.a3 * k.F1 * jnp.abs(k.h) * jnp.abs(x3)) * k.phi
        dthd = k.a3 * jnp.abs(k.h) * self.d_max * k.phi
        return self.Gamma * self.box_halfwidth(params) ** 2 * jnp.concatenate([dth, dthd])
