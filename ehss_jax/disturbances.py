"""Disturbances d(t) [m/s] entering the position equation (MODEL.md section 4).

A disturbance is evaluated at every solver stage, so :meth:`realize` is
called once per rollout to turn a random specification into cheap
deterministic numbers (frequencies, phases, weights) before the scan.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp

from .plant import f64


class AbstractDisturbance(eqx.Module):
    @abc.abstractmethod
    def __call__(self, t):
        """Disturbance d(t) [m/s]."""

    def realize(self) -> "AbstractDisturbance":
        """A deterministic disturbance equal to this one (random ones draw here)."""
        return self


class ConstantDisturbance(AbstractDisturbance):
    """``d = amplitude`` (thesis: 0.1)."""

    amplitude: jnp.ndarray = eqx.field(converter=f64, default=0.1)

    def __call__(self, t):
        return self.amplitude + 0.0 * t


class SineDisturbance(AbstractDisturbance):
    """``d = amplitude * sin(omega t)``, ``omega`` in rad/s (thesis: 0.1 sin t, 0.3 sin t)."""

    amplitude: jnp.ndarray = eqx.field(converter=f64, default=0.1)
    omega: jnp.ndarray = eqx.field(converter=f64, default=1.0)

    def __call__(self, t):
        return self.amplitude * jnp.sin(self.omega * t)


class _SineSum(AbstractDisturbance):
    amplitudes: jnp.ndarray
    omegas: jnp.ndarray
    phases: jnp.ndarray

    def __call__(self, t):
        return jnp.sum(self.amplitudes * jnp.sin(self.omegas * t + self.phases))


class RandomDisturbance(AbstractDisturbance):
    """Bounded band-limited random disturbance, ``|d(t)| <= amplitude`` for all t.

    A sum of ``n_components`` sines with frequencies uniform in
    ``[0, bandwidth]`` Hz, uniform phases and positive weights that sum to
    ``amplitude``, so the bound holds by the triangle inequality and the
    spectrum has no energy above ``bandwidth``. ``key`` (a raw uint32[2] PRNG
    key) is a leaf: a batch of keys vmaps, and a seed reproduces the draw.
    """

    key: jnp.ndarray
    amplitude: jnp.ndarray = eqx.field(converter=f64, default=0.1)
    bandwidth: jnp.ndarray = eqx.field(converter=f64, default=5.0)
    n_components: int = eqx.field(static=True, default=16)

    def __call__(self, t):
        return self.realize()(t)

    def realize(self):
        kf, kp, kw = jax.random.split(self.key, 3)
        n = self.n_components
        freqs = jax.random.uniform(kf, (n,), dtype=jnp.float64) * self.bandwidth
        phases = jax.random.uniform(kp, (n,), dtype=jnp.float64) * 2.0 * jnp.pi
        w = jax.random.uniform(kw, (n,), dtype=jnp.float64, minval=0.1, maxval=1.0)
        return _SineSum(self.amplitude * w / jnp.sum(w), 2.0 * jnp.pi * freqs, phases)
