"""A dense BFGS direction as an optax transform, for the descent's few gains.

Adam scales each gain by its own gradient history and moves at most about its learning
rate per step; BFGS learns the objective's curvature from the secant pairs of the accepted
steps (Nocedal and Wright, *Numerical Optimization*, 2nd ed., algorithm 6.1 and eq. 6.17),
so that a unit step along its direction is a Newton step once the pairs have seen a
valley, however it lies across the gains. With at most a few gains the P x P inverse
Hessian is cheaper than any limited-memory form. What it did on the shipped configs is
measured in the README ("Tuning methods at equal cost"); a test checks its convergence on
an ill-conditioned quadratic and the secant condition.

The transform returns the step (the negative direction, to be added to the parameters);
the caller's line search scales it down. A pair whose curvature ``s.y`` is not positive (a
non-convex region, or a step searched along another estimate) is skipped, so the inverse
Hessian stays positive definite.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


class BFGSState(NamedTuple):
    """``count`` updates seen; ``params`` and ``grad`` at the last one; ``H`` the inverse
    Hessian estimate in units of the normalised box (P x P)."""

    count: jnp.ndarray
    params: jnp.ndarray
    grad: jnp.ndarray
    H: jnp.ndarray


def bfgs(learning_rate: float, max_step: float = 0.5):
    """``optax.GradientTransformation`` of the BFGS step ``-H g`` for a 1-D parameter vector.

    The first step is the gradient's direction with length ``learning_rate``; the first
    secant pair rescales the identity by ``s.y / y.y`` (Nocedal and Wright eq. 6.20) before
    its update. Every step is capped at ``max_step`` in norm (a trust radius in the box)."""
    import optax

    def init(params):
        P = params.shape[0]
        z = jnp.zeros_like(params)
        return BFGSState(jnp.zeros((), jnp.int32), z, z, jnp.eye(P, dtype=params.dtype))

    def update(g, state, params):
        s, y = params - state.params, g - state.grad
        sy, yy = s @ y, y @ y
        ok = (state.count > 0) & (sy > 1e-12 * jnp.sqrt((s @ s) * yy)) & jnp.isfinite(sy) & (yy > 0)
        eye = jnp.eye(state.H.shape[0], dtype=state.H.dtype)
        fresh = jnp.all(state.H == eye)  # no secant pair accepted yet
        H = jnp.where(fresh & ok, (sy / jnp.where(yy > 0, yy, 1.0)) * eye, state.H)
        rho = 1.0 / jnp.where(ok, sy, 1.0)
        V = eye - rho * jnp.outer(s, y)
        H = jnp.where(ok, V @ H @ V.T + rho * jnp.outer(s, s), H)
        gn = jnp.sqrt(g @ g)
        first = learning_rate * g / jnp.where(gn > 0, gn, 1.0)
        # The first step, and every step while no secant pair has been accepted, follows the
        # gradient at the learning rate: H is still the identity in units the gradient fixes.
        d = jnp.where(jnp.all(H == eye), first, H @ g)
        dn = jnp.sqrt(d @ d)
        d = d * jnp.minimum(1.0, max_step / jnp.where(dn > 0, dn, 1.0))
        return -d, BFGSState(state.count + 1, params, g, H)

    return optax.GradientTransformation(init, update)
