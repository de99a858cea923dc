"""Fixed-step diffrax solvers, selectable by name, for the per-interval plant ODE.

The closed loop calls ``solver.step`` directly inside its scan (one call per
sample period, or ``substeps`` calls): a ``diffeqsolve`` per interval costs
about ten times more on this problem, for the same arithmetic.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import diffrax
import jax
import numpy as np
from diffrax import AbstractERK, ButcherTableau, ThirdOrderHermitePolynomialInterpolation

_rk4_tableau = ButcherTableau(
    a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    # Embedded midpoint rule: only used for error estimates, which a fixed step ignores.
    b_error=np.array([1 / 6, 1 / 3 - 1.0, 1 / 3, 1 / 6]),
    c=np.array([0.5, 0.5, 1.0]),
)


class RK4Tableau(AbstractERK):
    """Classical RK4 through diffrax's generic Runge-Kutta machinery.

    Same arithmetic as :class:`RK4`, but diffrax runs its stages in a
    ``while_loop`` with stage buffers, which costs several times more inside a
    per-period scan on CPU. Kept as the reference that :class:`RK4` is tested against.
    """

    tableau: ClassVar[ButcherTableau] = _rk4_tableau
    interpolation_cls: ClassVar[Callable[..., ThirdOrderHermitePolynomialInterpolation]] = (
        ThirdOrderHermitePolynomialInterpolation.from_k
    )

    def order(self, terms):
        del terms
        return 4


class RK4(diffrax.AbstractSolver):
    """Classical fourth-order Runge-Kutta as a diffrax solver with its four
    stages unrolled, so XLA fuses them into the closed loop's scan body.

    A drop-in ``diffrax.AbstractSolver`` (it also works in ``diffeqsolve`` with a
    constant step size); dense output is linear between step ends.
    """

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation

    def order(self, terms):
        del terms
        return 4

    def init(self, terms, t0, t1, y0, args):
        return None

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        y1 = self.advance(terms, t0, t1 - t0, y0, args)
        return y1, None, dict(y0=y0, y1=y1), None, diffrax.RESULTS.successful

    @staticmethod
    def advance(terms, t0, h, y0, args):
        """``y(t0 + h)`` by one RK4 step of size ``h``.

        The closed loop calls this with ``h = Ts / substeps``, a loop invariant: a step
        recomputed per period as ``t1 - t0`` from the period's time made every stage's
        fused kernel recompute it per element, and the loop ran at half the speed
        (benchmarks/throughput.py, stage ``solver time arithmetic``)."""
        th = t0 + 0.5 * h
        add = lambda y, c, k: jax.tree.map(lambda a, b: a + c * b, y, k)  # noqa: E731
        k1 = terms.vf(t0, y0, args)
        k2 = terms.vf(th, add(y0, 0.5 * h, k1), args)
        k3 = terms.vf(th, add(y0, 0.5 * h, k2), args)
        k4 = terms.vf(t0 + h, add(y0, h, k3), args)
        return jax.tree.map(lambda y, a, b, c, d: y + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d), y0, k1, k2, k3, k4)


SOLVERS = {
    "euler": diffrax.Euler,
    "heun": diffrax.Heun,
    "midpoint": diffrax.Midpoint,
    "ralston": diffrax.Ralston,
    "bosh3": diffrax.Bosh3,
    "rk4": RK4,
    "rk4_tableau": RK4Tableau,
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
}

DEFAULT_SOLVER = "rk4"


def get_solver(name: str):
    try:
        return SOLVERS[name]()
    except KeyError:
        raise ValueError(f"unknown solver {name!r}; allowed: {', '.join(SOLVERS)}") from None
