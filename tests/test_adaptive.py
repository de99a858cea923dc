"""Adaptive laws (MODEL.md 5.6, 5.7), the contact plant and the adaptive observer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ehss_jax.closed_loop import simulate
from ehss_jax.controllers import ContactAdaptive, RobustAdaptive
from ehss_jax.plant import Contact, PlantParams, valve_flow_factor, vector_field
from ehss_jax.references import Sine
from ehss_jax.scenarios import build

P = PlantParams()
B, Vt, k, S, b, mt, kl, alpha, gamma = 2.2e9, 1e-3, 5.12e-5, 1.5e-3, 590.0, 70.0, 12500.0, 4.1816e-12, 8571.0


def _theta_true(beta, u):
    """(6.2) for the measurable e3 of chapter 4 (nominal kl): only theta1 holds beta."""
    return np.array([
        b * beta / mt**2,
        -kl / mt + b**2 / mt**2 - 4 * B * S**2 / (mt * Vt),
        -b * S / mt**2 - 4 * B * S * alpha / (mt * Vt * (1 + gamma * abs(u))),
    ])


def test_regression_form_of_e3_dot_matches_autodiff():
    """e3' along the true plant (jvp through (4.1) and r(t)) equals
    theta^T xi - (kl/mt) d - r''' + A m(u, x1) u with the true theta."""
    ref = Sine(amplitude=0.1, frequency=0.7)
    rng = np.random.default_rng(1)
    A = 4 * B * S * k / (mt * Vt)
    for _ in range(5):
        x = jnp.array([rng.uniform(-1e7, 1e7), rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)])
        u, d, t = rng.uniform(-0.05, 0.05), rng.uniform(-0.2, 0.2), rng.uniform(0, 5)

        def e3(x, t):
            r2 = jax.grad(jax.grad(lambda s: ref(s)))(t)
            return (S * x[0] - b * x[1] - kl * x[2]) / mt - r2

        f = vector_field(0.0, x, u, d, P)
        _, de3 = jax.jvp(e3, (x, t), (f, 1.0))
        r3 = jax.grad(jax.grad(jax.grad(lambda s: ref(s))))(t)
        xi = np.array([x[2], x[1], x[0]])
        m = float(valve_flow_factor(u, x[0], P))
        want = _theta_true(float(P.beta), u) @ xi - (kl / mt) * d - r3 + A * m * u
        np.testing.assert_allclose(float(de3), float(want), rtol=1e-9)
    # The law starts from these values with beta = kl and u = 0.
    nominal = np.asarray(RobustAdaptive().nominal(P))
    np.testing.assert_allclose(nominal, [*_theta_true(kl, 0.0), kl / mt], rtol=1e-12)


def _box(ctrl):
    c, w = np.asarray(ctrl.nominal(P)), np.asarray(ctrl.box_halfwidth(P))
    return c - w, c + w


def test_estimates_stay_in_their_box_in_a_long_run_with_large_parameter_error():
    """60 s with dkl = 10000 (the true stiffness 1.8x nominal): every estimate stays in
    its box at every saved sample, and the error stays bounded. Without the projection
    (a box 1000x wider) the same run leaves the default box: the projection is active."""
    ov = {"plant.dkl": 10000.0, "sim.ts": 1e-4, "sim.t_final": 60.0}
    m, tr = simulate(build("fig6.2", ov), save_every=100)
    lo, hi = _box(RobustAdaptive())
    th = np.asarray(tr.theta)
    assert np.all(th >= lo) and np.all(th <= hi)
    assert float(m.theta_max_abs) <= np.max(np.abs(np.concatenate([lo, hi])))
    assert float(m.max_abs_error_ss) < 0.01 and not bool(m.diverged)
    _, tr_free = simulate(build("fig6.2", {**ov, "controller.box": 1000.0}), save_every=100)
    th_free = np.asarray(tr_free.theta)
    assert np.any((th_free < lo) | (th_free > hi))


def test_contact_estimates_stay_in_their_box():
    m, tr = simulate(build("fig6.18", {"sim.ts": 1e-4, "sim.t_final": 20.0, "controller.Gamma": 2000.0}),
                     save_every=100)
    lo, hi = _box(ContactAdaptive())
    th = np.asarray(tr.theta)
    assert np.all(th >= lo) and np.all(th <= hi)
    assert not bool(m.diverged)


def test_contact_model():
    """g1 = 0 and F_max = 0 give (4.1) back; the default stiffness doubles at 0.3 m;
    the damping perturbation is bounded by F_max."""
    x = jnp.array([2e6, 0.07, 0.12])
    flat = Contact(g1=0.0, F_max=0.0)
    np.testing.assert_allclose(vector_field(0.0, x, 0.01, 0.05, P, flat), vector_field(0.0, x, 0.01, 0.05, P),
                               rtol=1e-15)
    c = Contact()
    assert float(c.stiffness(0.3, P)) == pytest.approx(2 * float(P.beta), rel=1e-12)
    v = jnp.linspace(-5, 5, 101)
    assert float(jnp.max(jnp.abs(c.damping(v, P) - P.b))) <= float(c.F_max)


@pytest.mark.parametrize("dkl", [2500.0, -2500.0])
def test_implementable_adaptive_observer_identifies_the_stiffness_error(dkl):
    """Without disturbance (a constant velocity disturbance looks like a valve offset and
    is not observable), the innovation-driven estimate reaches dkl to 0.1 % in 10 s."""
    m = simulate(build("fig6.9-hg", {"disturbance.amplitude": 0.0, "plant.dkl": dkl, "sim.ts": 1e-4,
                                     "sim.t_final": 10.0}))
    assert float(m.theta_final[-1]) == pytest.approx(dkl, rel=1e-3)


def test_adaptive_observer_estimate_is_projected():
    """A true error beyond the documented bound: the estimate ends on the bound, not past it."""
    m, tr = simulate(build("fig6.9-hg", {"disturbance.amplitude": 0.0, "plant.dkl": 9000.0, "sim.ts": 1e-4,
                                         "sim.t_final": 3.0}), save_every=50)
    est = np.asarray(tr.theta)[:, -1]
    assert est.max() <= 6250.0 and float(m.theta_final[-1]) == pytest.approx(6250.0)


def test_contact_law_dominates_the_constant_gain_law_on_the_linear_plant():
    """With nominal estimates (kl, 0) and F_max = 0 the case-2 law (6.83)-(6.84) bounds each
    term of the constant-gain law's f1 separately (triangle inequality over the known part
    of e3'), so it pushes the same way, at least as hard."""
    from ehss_jax.controllers import BacksteppingConstant

    law, ref_law = ContactAdaptive(F_max=0.0), BacksteppingConstant()
    state = law.init(P)
    rng = np.random.default_rng(2)
    for _ in range(50):
        y = jnp.array([rng.uniform(-2e7, 2e7), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)])
        ref = jnp.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(-1, 1), rng.uniform(-3, 3)])
        u, _ = law.step(0.0, y, state, ref, P)
        u0, _ = ref_law.step(0.0, y, (), ref, P)
        assert np.sign(float(u)) == np.sign(float(u0))
        assert abs(float(u)) >= abs(float(u0)) * (1 - 1e-12)
