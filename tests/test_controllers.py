"""Controllers against independent computations and analytic steady states."""

import jax.numpy as jnp
import numpy as np
import pytest

from ehss_jax.closed_loop import simulate
from ehss_jax.controllers import (
    BacksteppingConstant,
    BacksteppingTimeVarying,
    SlidingModeClassical,
    SlidingModeDiscontinuous,
)
from ehss_jax.plant import PlantParams
from ehss_jax.scenarios import build

P = PlantParams()
B, Vt, k, S, b, mt, kl, Pd = 2.2e9, 1e-3, 5.12e-5, 1.5e-3, 590.0, 70.0, 12500.0, 299e5
X = jnp.array([3e6, 0.05, 0.18])


def test_classical_smc_reduces_to_thesis_constant_form():
    """(4.55)-(4.56) written out for a constant xr, against the generalised law."""
    lam, W, xr = 20.0, 1e7, 0.2
    ctrl = SlidingModeClassical(lam_s=lam, W=W)
    u, _ = ctrl.step(0.0, X, (), jnp.array([xr, 0.0, 0.0, 0.0]), P)
    x1, x2, x3 = np.asarray(X)
    C2, C3 = 2 * lam * mt - b, lam**2 * mt - kl
    sigma = S * x1 + C2 * x2 + C3 * (x3 - xr) - kl * xr
    num = -W * np.sign(sigma) - (C2 / mt) * (S * x1 - b * x2 - kl * x3) + (4 * B * S**2 / Vt - C3) * x2
    den = 4 * B * S * k / Vt * np.sqrt(Pd - np.sign(num) * x1)
    np.testing.assert_allclose(float(u), num / den, rtol=1e-12)


def test_discontinuous_smc_against_written_out_law():
    ctrl = SlidingModeDiscontinuous()
    xr = 0.3
    u, _ = ctrl.step(0.0, X, (), jnp.array([xr, 0.0, 0.0, 0.0]), P)
    x1, x2, x3 = np.asarray(X)
    W, W1, W2, W3, alpha = 1e7, 100.0, 0.15, 20.0, 4.1816e-12
    s1 = x2 + W3 * (x3 - xr) + W2 * np.sign(x3 - xr)
    sigma = S * x1 + (mt * W3 - b) * x2 - kl * x3 + mt * W1 * np.sign(s1)
    num = (-W * np.sign(sigma) + (4 * B * S * alpha / Vt + b * S / mt - S * W3) * x1
           + (4 * B * S**2 / Vt - b**2 / mt + kl + b * W3) * x2 + (kl * W3 - b * kl / mt) * x3)
    den = 4 * B * S * k / Vt * np.sqrt(Pd - np.sign(num) * x1)
    np.testing.assert_allclose(float(u), num / den, rtol=1e-12)


def test_backstepping_sign_convention_and_boundary_layer():
    """Below the reference the law pushes up; a wide boundary layer shrinks the robust term."""
    ref = jnp.array([0.2, 0.0, 0.0, 0.0])
    x = jnp.zeros(3)
    for ctrl in (BacksteppingConstant(), BacksteppingTimeVarying()):
        u, _ = ctrl.step(0.5, x, (), ref, P)
        assert float(u) > 0
    u_sign, _ = BacksteppingConstant().step(0.0, x, (), ref, P)
    u_bl, _ = BacksteppingConstant(phi=1e6).step(0.0, x, (), ref, P)
    assert 0 < float(u_bl) < float(u_sign)


def _ss_error(name, **over):
    m = simulate(build(name, over))
    assert not bool(m.diverged)
    return float(m.max_abs_error_ss), m


def test_constant_gain_steady_state_matches_analysis():
    """At rest under constant d: x2 = -d, e2 = -d, e3 -> 0 and h -> 0, so
    e1 = d a2 / a1 with (4.12) at lam = 20: 0.1 * 1.025125 / 21.5 = 4.768 mm."""
    err, m = _ss_error("fig4.2")
    a1, a2 = 21.5, 1 + 1 / 20**3 + 1 / 40
    assert err == pytest.approx(0.1 * a2 / a1, rel=0.01)
    assert 1e-4 < err < 1e-2  # thesis: millimetre range
    assert float(m.saturation_fraction) > 0.2  # its control oscillates at the valve limit


def test_time_varying_steady_state_matches_analysis():
    """Same balance with lam -> lam_max = 35, eps1 = 0.9: e1 = d a2 / a1 = 2.86 mm."""
    err, m = _ss_error("fig4.6")
    lm, e1 = 35.0, 0.9
    a1 = 1.5 + e1 * lm + lm + 0.5 * e1 * lm * lm + lm**4 / 2
    a2 = 1 + lm + lm**3 / 2 + 0.5 * e1 * lm
    assert err == pytest.approx(0.1 * a2 / a1, rel=0.01)
    err_const, m_const = _ss_error("fig4.2")
    assert err < err_const and float(m.chattering) < float(m_const.chattering)


def test_classical_smc_steady_state_matches_analysis():
    """On sigma = 0 at rest (x2 = -d, S x1 = b x2 + (kl + dkl) x3):
    e = (2 lam mt d - dkl xr) / (lam^2 mt + dkl) = -15.41 mm at xr = 0.3 m."""
    err, _ = _ss_error("fig4.16-smc")
    lam, d, dkl, xr = 20.0, 0.1, 2500.0, 0.3
    assert err == pytest.approx(abs((2 * lam * mt * d - dkl * xr) / (lam**2 * mt + dkl)), rel=0.01)
    err_tv, _ = _ss_error("fig4.16-tv")
    assert err > err_tv  # thesis: classical SMC keeps the larger error at 0.3 m


@pytest.mark.parametrize("fig", ["fig4.10", "fig4.13"])
def test_time_varying_tracks_up_to_17hz(fig):
    m = simulate(build(fig))
    assert not bool(m.diverged)
    assert float(m.rms_error) < 0.005  # below 10 % of the 0.05 m amplitude


def test_discontinuous_smc_settles_at_constant():
    err, m = _ss_error("fig4.14-smcd")
    assert err < 1e-3
    assert float(m.settling_time) < 1.0
