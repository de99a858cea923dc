import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ehss_jax.references import Chirp, Constant, Sine, SumOfSines, jvp_derivatives

REFS = [
    Constant(0.3),
    Sine(0.05, 17.0, 0.3),
    Sine(0.05, 1 / (2 * np.pi)),
    SumOfSines(0.05),
    Chirp(0.05, 1.0, 17.0, 2.0, 0.1),
]


CLOSED_FORM = [r for r in REFS if not isinstance(r, Chirp)]  # a chirp's derivatives *are* the jvp


@pytest.mark.parametrize("ref", CLOSED_FORM, ids=lambda r: type(r).__name__)
def test_closed_form_matches_nested_jvp(ref):
    for t in (0.0, 0.013, 0.7, 1.93):
        np.testing.assert_allclose(ref.derivatives(t), jvp_derivatives(ref, t), rtol=1e-10, atol=1e-12)


def test_chirp_jvp_matches_analytic_derivatives_between_the_tapers():
    """Where the taper is flat, r = A sin(phi), phi = 2 pi (f0 t + (f1 - f0) t^2 / (2 D)):
    r' = A cos(phi) phi', r'' = A (cos(phi) phi'' - sin(phi) phi'^2),
    r''' = -A (cos(phi) phi'^3 + 3 sin(phi) phi' phi'')."""
    A, f0, f1, D = 0.05, 1.0, 17.0, 2.0
    c = Chirp(A, f0, f1, D, 0.1)
    for t in (0.25, 0.9, 1.7):
        ph = 2 * np.pi * (f0 * t + (f1 - f0) * t**2 / (2 * D))
        d1 = 2 * np.pi * (f0 + (f1 - f0) * t / D)
        d2 = 2 * np.pi * (f1 - f0) / D
        want = [A * np.sin(ph), A * np.cos(ph) * d1, A * (np.cos(ph) * d2 - np.sin(ph) * d1**2),
                -A * (np.cos(ph) * d1**3 + 3 * np.sin(ph) * d1 * d2)]
        np.testing.assert_allclose(c.derivatives(t), want, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("ref", REFS, ids=lambda r: type(r).__name__)
def test_derivatives_match_finite_differences(ref):
    # Each derivative against a central difference of the one below it.
    h = 1e-6
    for t in (0.05, 0.7, 1.5):
        d0 = np.asarray(ref.derivatives(t))
        dp = np.asarray(ref.derivatives(t + h))
        dm = np.asarray(ref.derivatives(t - h))
        fd = (dp[:3] - dm[:3]) / (2 * h)
        scale = np.maximum(np.abs(d0[1:]), 1e-3)
        assert np.all(np.abs(fd - d0[1:]) / scale < 1e-5), (fd, d0[1:])


def test_sine_values():
    s = Sine(0.05, 5.0)
    d = np.asarray(s.derivatives(0.0))
    w = 2 * np.pi * 5
    np.testing.assert_allclose(d, [0.0, 0.05 * w, 0.0, -0.05 * w**3], atol=1e-12)


def test_chirp_taper_and_end():
    c = Chirp(0.05, 1.0, 17.0, 2.0, 0.1)
    assert float(c(0.0)) == 0.0
    assert float(c(2.5)) == 0.0
    ts = jnp.linspace(0, 2, 20001)
    assert float(jnp.max(jnp.abs(jax.vmap(c)(ts)))) <= 0.05 + 1e-12
