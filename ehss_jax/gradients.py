"""Gradients of rollout objectives with respect to a few parameters, in either mode.

A tuner differentiates ``objective(params) = reduce(metrics of a batch of rollouts)``
with respect to 2-6 gains. Two ways, both exact up to rounding:

- ``"forward"``: one ``jax.jvp`` per parameter, vmapped over the basis of the
  flattened parameters, so the primal loop runs once and each tangent rides along.
  It stores no trajectory, so memory is that of the forward pass.
- ``"reverse"``: ``jax.value_and_grad``. The rollout checkpoints each block of
  ``block`` periods, so the backward pass stores one carry per block plus the
  residuals of one block: memory grows with ``n_steps / block + block``.

``benchmarks/gradient.py`` measures both; :data:`AUTO_FORWARD_MAX` records the
largest parameter count for which forward mode won there, and ``"auto"`` uses it.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

MODES = ("forward", "reverse", "auto")
# Forward mode costs a tangent pass per parameter, reverse mode a recompute plus a
# backward pass whatever their number. On the 2-core CPU (benchmarks/gradient.py's
# ``by_gain_count``, 32 rollouts as the tuner trains, interleaved best of 5, 2026-12-18):
# forward mode 4.5 / 4.8 / 5.5 forward passes with 2 / 3 / 4 gains, reverse mode (blocks of
# 100) 6.2 / 6.6 / 6.8, so forward mode wins up to four parameters.
AUTO_FORWARD_MAX = 4


def resolve_mode(mode: str, n_params: int) -> str:
    """``"forward"`` or ``"reverse"``; ``"auto"`` picks by the parameter count."""
    if mode not in MODES:
        raise ValueError(f"gradient mode {mode!r}; allowed: {', '.join(MODES)}")
    if mode == "auto":
        return "forward" if n_params <= AUTO_FORWARD_MAX else "reverse"
    return mode


def value_and_grad(f: Callable, mode: str = "auto", has_aux: bool = False) -> Callable:
    """Like :func:`jax.value_and_grad` for ``f(params, *args) -> scalar`` (or
    ``(scalar, aux)`` with ``has_aux``), differentiating with respect to ``params`` (a
    pytree of float arrays) in the given mode. Not jitted: wrap the result in
    ``jax.jit`` / ``eqx.filter_jit``."""

    def vg(params, *args):
        flat, unravel = ravel_pytree(params)
        m = resolve_mode(mode, flat.size)
        if m == "reverse":
            return jax.value_and_grad(f, has_aux=has_aux)(params, *args)

        def f_flat(v):
            out = f(unravel(v), *args)
            return out if has_aux else (out, None)

        basis = jnp.eye(flat.size, dtype=flat.dtype)
        val, grads, aux = jax.vmap(lambda v: jax.jvp(f_flat, (flat,), (v,), has_aux=True),
                                   out_axes=(None, 0, None))(basis)
        g = unravel(grads)
        return ((val, aux), g) if has_aux else (val, g)

    return vg
