"""Reference trajectories r(t) [m] (MODEL.md section 3).

Each reference defines ``r(t)``; :func:`derivatives` gives ``(r, r', r'', r''')``.
By default they come from that one definition by nested forward-mode
differentiation (:func:`jvp_derivatives`); the sines also have closed forms,
which run faster in the scan, and the tests check those against the nested jvp.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp

from .plant import f64

TWO_PI = 2.0 * jnp.pi


def jvp_derivatives(ref, t):
    """``(r, r', r'', r''')`` at ``t`` by three nested ``jax.jvp`` of ``ref(t)``."""

    def d1(s):
        return jax.jvp(ref, (s,), (jnp.ones_like(s),))

    def d2(s):
        (r, r1), (_, r2) = jax.jvp(d1, (s,), (jnp.ones_like(s),))
        return (r, r1, r2)

    t = jnp.asarray(t, jnp.float64)
    (r, r1, r2), (_, _, r3) = jax.jvp(d2, (t,), (jnp.ones_like(t),))
    return jnp.stack([r, r1, r2, r3])


class AbstractReference(eqx.Module):
    @abc.abstractmethod
    def __call__(self, t):
        """Reference position r(t) [m]."""

    def derivatives(self, t):
        """``(r, r', r'', r''')`` at ``t``."""
        return jvp_derivatives(self, t)


def derivatives(ref: AbstractReference, t):
    """``(r, r', r'', r''')`` of ``ref`` at ``t``."""
    return ref.derivatives(t)


class Constant(AbstractReference):
    """``r = amplitude`` [m] (figures 4.2, 4.6, 4.7, 4.14-4.17)."""

    amplitude: jnp.ndarray = eqx.field(converter=f64, default=0.2)

    def __call__(self, t):
        return self.amplitude + 0.0 * t

    def derivatives(self, t):
        z = 0.0 * t
        return jnp.stack([self.amplitude + z, z, z, z])


class Sine(AbstractReference):
    """``r = amplitude * sin(2 pi frequency t + phase)``; ``frequency`` in Hz.

    ``0.05 sin(t)`` is ``frequency = 1/(2 pi)``.
    """

    amplitude: jnp.ndarray = eqx.field(converter=f64, default=0.05)
    frequency: jnp.ndarray = eqx.field(converter=f64, default=1.0 / (2.0 * 3.141592653589793))
    phase: jnp.ndarray = eqx.field(converter=f64, default=0.0)

    def __call__(self, t):
        return self.amplitude * jnp.sin(TWO_PI * self.frequency * t + self.phase)

    def derivatives(self, t):
        w = TWO_PI * self.frequency
        s, c = jnp.sin(w * t + self.phase), jnp.cos(w * t + self.phase)
        a = self.amplitude
        return jnp.stack([a * s, a * w * c, -a * w**2 * s, -a * w**3 * c])


class SumOfSines(AbstractReference):
    """``r = amplitude * sum_i sin(omega_i t)``, ``omega`` in rad/s (default 1, 2, 3)."""

    amplitude: jnp.ndarray = eqx.field(converter=f64, default=0.05)
    omegas: jnp.ndarray = eqx.field(converter=f64, default=(1.0, 2.0, 3.0))

    def __call__(self, t):
        return self.amplitude * jnp.sum(jnp.sin(self.omegas * t))

    def derivatives(self, t):
        w = self.omegas
        s, c = jnp.sin(w * t), jnp.cos(w * t)
        a = self.amplitude
        return jnp.stack(
            [a * jnp.sum(s), a * jnp.sum(w * c), -a * jnp.sum(w**2 * s), -a * jnp.sum(w**3 * c)]
        )


def _taper(t, t_end, width):
    """Cosine (Tukey) window: rises over ``[0, width]``, falls over ``[t_end - width, t_end]``."""
    w = jnp.maximum(width, 1e-12)
    rise = 0.5 * (1.0 - jnp.cos(jnp.pi * jnp.clip(t / w, 0.0, 1.0)))
    fall = 0.5 * (1.0 - jnp.cos(jnp.pi * jnp.clip((t_end - t) / w, 0.0, 1.0)))
    return rise * fall


class Chirp(AbstractReference):
    """Linear sweep from ``f0`` to ``f1`` [Hz] over ``[0, duration]`` [s], cosine-tapered.

    ``r = amplitude * w(t) * sin(2 pi (f0 t + (f1 - f0) t^2 / (2 duration)))`` where
    ``w`` is a Tukey window whose cosine ramps last ``taper * duration`` at each end;
    ``r = 0`` after ``duration``. This is what a vibroseis runs. Derivatives by jvp.
    """

    amplitude: jnp.ndarray = eqx.field(converter=f64, default=0.05)
    f0: jnp.ndarray = eqx.field(converter=f64, default=1.0)
    f1: jnp.ndarray = eqx.field(converter=f64, default=17.0)
    duration: jnp.ndarray = eqx.field(converter=f64, default=2.0)
    taper: jnp.ndarray = eqx.field(converter=f64, default=0.1)

    def __call__(self, t):
        tc = jnp.clip(t, 0.0, self.duration)
        phase = TWO_PI * (self.f0 * tc + 0.5 * (self.f1 - self.f0) * tc**2 / self.duration)
        return self.amplitude * _taper(tc, self.duration, self.taper * self.duration) * jnp.sin(phase)
