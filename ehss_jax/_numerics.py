"""Guarded elementary functions whose values and gradients stay finite."""

from __future__ import annotations

import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)
# The dtype of every number the package computes; importing it from here turns float64 on.
FLOAT64 = jnp.float64

# Floor under sqrt arguments [Pa]: sqrt(1e-6) = 1e-3 against sqrt(Pd) ~ 5e3.
_SQRT_FLOOR = 1e-6
# Smallest boundary layer used inside the tanh branch; keeps d/dphi finite.
_PHI_TINY = 1e-30


def safe_sqrt(a):
    """``sqrt(max(a, floor))``: no infinite derivative at zero, no NaN below it."""
    return jnp.sqrt(jnp.maximum(a, _SQRT_FLOOR))


def sgn(s, phi):
    """``sign(s)`` when ``phi == 0``; boundary layer ``tanh(s / phi)`` when ``phi > 0``.

    ``phi`` is a numeric leaf, so one compiled program serves both cases.
    """
    smooth = jnp.tanh(s / jnp.maximum(phi, _PHI_TINY))
    return jnp.where(phi > 0, smooth, jnp.sign(s))
