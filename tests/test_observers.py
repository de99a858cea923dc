"""Observers (MODEL.md 5.5, 5.8) and output feedback."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ehss_jax.closed_loop import simulate, simulate_batch, stack
from ehss_jax.observers import (
    AdaptiveHighGainObserver,
    AdaptiveThesisObserver,
    HighGainObserver,
    ThesisObserver,
    copy_model,
    high_gain_gains,
)
from ehss_jax.plant import PlantParams, vector_field
from ehss_jax.scenarios import build, set_leaves, structure

P = PlantParams()


def test_copy_model_is_the_plant_in_observer_order():
    """With the true stiffness and no disturbance the copy is (4.1) itself, reordered."""
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = jnp.array([rng.uniform(-2e7, 2e7), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)])
        u = rng.uniform(-0.05, 0.05)
        dx = vector_field(0.0, x, u, 0.0, P)
        dz = copy_model(jnp.array([x[2], x[1], x[0]]), u, P, P.beta)
        np.testing.assert_allclose(dz, [dx[2], dx[1], dx[0]], rtol=1e-13)


@pytest.mark.parametrize("omega", [50.0, 532.0, 5000.0])
def test_high_gain_error_dynamics_are_stable_at_rest(omega):
    """Linearise true-minus-estimate dynamics at rest (u = 0) by autodiff: all eigenvalues
    lie in the left half plane, and their sum and product match the characteristic
    polynomial derived by hand in ``high_gain_gains``."""
    obs = HighGainObserver(omega=omega)
    x = jnp.zeros(3)

    def err_dot(e):
        z = jnp.array([x[2], x[1], x[0]]) - e  # e = (x3, x2, x1) - z
        y = x[2]
        dx = vector_field(0.0, x, 0.0, 0.0, P)
        return jnp.array([dx[2], dx[1], dx[0]]) - obs.flow(0.0, z, y, 0.0, x, P)

    J = jax.jacfwd(err_dot)(jnp.zeros(3))
    eig = np.linalg.eigvals(np.asarray(J))
    assert np.all(eig.real < 0), eig
    L1, L2, _ = (float(g) for g in high_gain_gains(omega, P))
    c, bm, km, wh2 = 4 * 2.2e9 * 4.1816e-12 / 1e-3, 590 / 70, 12500 / 70, 4 * 2.2e9 * 1.5e-3**2 / (1e-3 * 70)
    assert -np.sum(eig).real == pytest.approx(L1 + bm + c, rel=1e-9)
    assert -np.prod(eig).real == pytest.approx(L1 * (wh2 + bm * c) + (L2 + km) * c + omega**3, rel=1e-9)


def test_implementable_observers_never_read_the_true_state():
    z = jnp.array([0.1, 0.02, 3e6, 100.0])
    x_a, x_b = jnp.array([1e6, 0.0, 0.1]), jnp.array([-5e6, 0.3, -0.2])
    for obs in (HighGainObserver(), AdaptiveHighGainObserver()):
        zz = z[: obs.state_size]
        np.testing.assert_array_equal(obs.flow(0.0, zz, 0.12, 0.01, x_a, P), obs.flow(0.0, zz, 0.12, 0.01, x_b, P))
    # ...while the thesis's gains are oracles: they do.
    for obs in (ThesisObserver(), AdaptiveThesisObserver()):
        zz = z[: obs.state_size]
        assert not np.allclose(obs.flow(0.0, zz, 0.12, 0.01, x_a, P), obs.flow(0.0, zz, 0.12, 0.01, x_b, P))


def test_high_gain_error_decays_with_exact_parameters():
    """dkl = 0, no noise, no disturbance; the plant starts at 20 bar and 5 cm, the observer at
    (y0, 0, 0): every estimation error falls by > 1e6 within 50 ms and stays there."""
    scn = build("fig5.2-hg", {"sim.ts": 1e-4, "sim.t_final": 1.0, "plant.dkl": 0, "disturbance.amplitude": 0})
    scn = eqx.tree_at(lambda s: s.x0, scn, jnp.array([2e6, 0.0, 0.05]))
    m, tr = simulate(scn, save_every=10)
    e = np.abs(np.asarray(tr.x) - np.asarray(tr.x_hat))
    t = np.asarray(tr.t)
    assert e[0, 0] == 2e6
    late = e[t >= 0.05]
    assert late[:, 0].max() < 2.0          # Pa, from 2e6
    assert late[:, 1].max() < 1e-6         # m/s (the initial transient reaches mm/s)
    assert late[:, 2].max() < 1e-9         # m
    assert float(m.est_rms_pressure) < 1.0 and not bool(m.diverged)


def _trade_off(omegas, noises):
    scn = structure("fig5.4-hg", {"sim.ts": 1e-4, "sim.t_final": 2.0})
    O, N = np.meshgrid(omegas, noises, indexing="ij")
    b = set_leaves(scn, {"observer.omega": O.ravel(), "sensor.noise_std": N.ravel()}, batch=O.size)
    m = simulate_batch(b)
    assert not np.any(np.asarray(m.diverged))
    return np.asarray(m.est_rms_position).reshape(O.shape)


def test_noise_and_bandwidth_trade_off():
    """Steady position-estimate error grows with sensor noise at every bandwidth and, with
    10 um noise, shrinks as the bandwidth rises from 100 to 800 rad/s, then grows again."""
    omegas = np.array([100.0, 800.0, 6400.0])
    noises = np.array([0.0, 1e-5, 1e-4])
    e = _trade_off(omegas, noises)
    assert np.all(np.diff(e, axis=1) > 0), e      # more noise, more error
    mid = e[:, 1]
    assert mid[1] < mid[0] and mid[1] < mid[2], mid  # an interior best bandwidth


def test_high_gain_output_feedback_tracks_0p3_m():
    """Stated tolerance: |x3 - 0.3| <= 1 mm over the last 30 % of 3 s (Ts = 1e-4), with
    the default stiffness error and d = 0.1, on position measurement alone."""
    for noise in (0.0, 1e-5):
        m = simulate(build("fig5.2-hg", {"reference.amplitude": 0.3, "sim.ts": 1e-4, "sim.t_final": 3.0,
                                          "sensor.noise_std": noise}))
        assert float(m.max_abs_error_ss) < 1e-3 and not bool(m.diverged), noise


def test_observer_batch_equals_single():
    vals = [(300.0, 0.0, 1), (1000.0, 1e-5, 2), (3000.0, 1e-4, 3)]
    singles = [build("fig6.11-hg", {"sim.ts": 1e-4, "sim.t_final": 0.5, "observer.omega": w,
                                    "sensor.noise_std": n, "sensor.seed": s}) for w, n, s in vals]
    batch = simulate_batch(stack(singles)).as_dict()
    for i, s in enumerate(singles):
        for k, v in simulate(s).as_dict().items():
            # Batch and single are two compiled programs (vector and scalar code, other FMA
            # contractions); this pure-sign law carries their rounding to 1e-10 over 5000 periods.
            np.testing.assert_allclose(np.asarray(batch[k])[i], np.asarray(v), rtol=1e-9, atol=0)


def test_sensor_noise_is_reproducible_from_its_seed():
    run = lambda seed: float(simulate(build("fig5.2-hg", {"sim.ts": 1e-4, "sim.t_final": 0.3,  # noqa: E731
                                                          "sensor.noise_std": 1e-5, "sensor.seed": seed}))
                             .est_rms_position)
    assert run(7) == run(7)
    assert run(7) != run(8)


def test_no_retrace_when_observer_values_change(trace_counter):
    s1 = build("fig6.9-hg", {"sim.ts": 1e-4, "sim.t_final": 0.05})
    m1 = trace_counter.single(s1)
    assert trace_counter.n == 1
    s2 = eqx.tree_at(lambda s: (s.observer.omega, s.sensor.noise_std, s.controller.Gamma), s1,
                     (jnp.asarray(500.0), jnp.asarray(1e-5), jnp.asarray(3.0)))
    m2 = trace_counter.single(s2)
    assert trace_counter.n == 1
    assert float(m2.est_rms_position) != float(m1.est_rms_position)


def test_unstable_observer_discretisation_is_flagged_not_crashed():
    """omega = 1e6 rad/s is far outside RK4's stability region at Ts = 1e-4: the observer
    state blows up, the rollout is flagged with its time, and a batch beside a healthy
    rollout keeps every metric finite."""
    scn = structure("fig5.2-hg", {"sim.ts": 1e-4, "sim.t_final": 0.5})
    m = simulate_batch(set_leaves(scn, {"observer.omega": np.array([1e6, 1000.0])}, batch=2))
    assert list(np.asarray(m.diverged)) == [True, False]
    assert 0 < float(m.diverged_time[0]) < 0.5 and np.isinf(float(m.diverged_time[1]))
    from ehss_jax.metrics import WINDOW_METRICS

    reached = float(m.diverged_time[0]) >= 0.7 * 0.5  # the steady-state window opens at 0.35 s
    for k, v in m.as_dict().items():
        if k in ("diverged", "diverged_time"):
            continue
        v = np.asarray(v)
        if k in WINDOW_METRICS or k.startswith("est_rms"):
            # Metrics of the window: NaN exactly when the rollout never reached it.
            assert np.isfinite(v[1]) and (np.isfinite(v[0]) == reached), k
        else:
            assert np.all(np.isfinite(v)), k
