"""The hardware in the loop: valve dynamics, loop delay, sensors and the hardware profiles.

Each check is against something the code under test did not compute: analytic step
responses, scipy's matrix exponential and ``solve_ivp`` on a plant written here from
MODEL.md (4.1), grid membership, a sample standard deviation, a ramp's slope."""

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from ehss_jax.cli import main
from ehss_jax.closed_loop import broadcast, delay, simulate
from ehss_jax.hardware import PROFILES, expand
from ehss_jax.plant import PlantParams
from ehss_jax.references import derivatives
from ehss_jax.scenarios import build, build_batch
from ehss_jax.sensors import Sensor
from ehss_jax.valve import FirstOrderValve, SecondOrderValve, second_order_transition

TWO_S = {"sim.t_final": "2.0"}


def _rel(a, b):
    return abs(float(a) - float(b)) / abs(float(b))


# ------------------------------------------------------------------ the valve alone


@pytest.mark.parametrize("wh", [1e-4, 0.0628, 1.0, 6.28, 40.0, 400.0])
@pytest.mark.parametrize("zeta", [0.3, 0.7, 1.0, 2.0])
def test_second_order_transition_is_the_matrix_exponential(wh, zeta):
    got = np.array(second_order_transition(jnp.asarray(wh), jnp.asarray(zeta)))
    want = expm(np.array([[0.0, 1.0], [-1.0, -2.0 * zeta]]) * wh)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


def _step(valve, p, h, n):
    """The valve's current after each of ``n`` substeps of a unit step, and the means."""
    s, out, means = valve.init(), [], []
    for _ in range(n):
        s, m = valve.advance(s, jnp.asarray(1.0), h, p)
        out.append(float(valve.current(s)))
        means.append(float(m))
    return np.array(out), np.array(means)


def test_first_order_valve_follows_its_analytic_step_response():
    p = PlantParams(valve_bandwidth=100.0)
    tau, h = 1.0 / (2 * np.pi * 100.0), 1e-4
    i, mean = _step(FirstOrderValve(), p, h, 200)
    t = h * np.arange(1, 201)
    np.testing.assert_allclose(i, 1 - np.exp(-t / tau), rtol=0, atol=1e-13)
    # The mean over a substep is the integral of the analytic response, divided by h.
    integral = h - tau * (np.exp(-(t - h) / tau) - np.exp(-t / tau))
    np.testing.assert_allclose(mean, integral / h, rtol=0, atol=1e-12)


@pytest.mark.parametrize("zeta", [0.3, 0.7, 1.0, 2.0])
def test_second_order_valve_follows_its_analytic_step_response(zeta):
    f = 150.0
    p = PlantParams(valve_bandwidth=f, valve_damping=zeta)
    w, h = 2 * np.pi * f, 5e-5
    i, mean = _step(SecondOrderValve(), p, h, 400)

    def analytic(t):
        if zeta < 1:
            wd = w * np.sqrt(1 - zeta**2)
            return 1 - np.exp(-zeta * w * t) * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t))
        if zeta == 1:
            return 1 - np.exp(-w * t) * (1 + w * t)
        r1, r2 = -w * (zeta - np.sqrt(zeta**2 - 1)), -w * (zeta + np.sqrt(zeta**2 - 1))
        return 1 + (r2 * np.exp(r1 * t) - r1 * np.exp(r2 * t)) / (r1 - r2)

    t = h * np.arange(1, 401)
    np.testing.assert_allclose(i, analytic(t), rtol=0, atol=1e-12)
    # Means against a fine Simpson quadrature of the analytic response over each substep.
    from scipy.integrate import simpson

    for k in (0, 3, 50, 399):
        tt = np.linspace(k * h, (k + 1) * h, 201)
        assert abs(mean[k] - simpson(analytic(tt), x=tt) / h) < 1e-10
    if zeta < 1:  # the overshoot of a second-order lag
        assert i.max() > 1 + 0.5 * np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2))


def test_a_stiff_valve_stays_stable_and_tends_to_its_input():
    p = PlantParams(valve_bandwidth=1e7, valve_damping=0.7)
    for valve in (FirstOrderValve(), SecondOrderValve()):
        i, mean = _step(valve, p, 1e-4, 5)
        np.testing.assert_allclose(i, 1.0, atol=1e-12)
        assert np.all(np.isfinite(mean)) and abs(mean[0] - 1) < 1e-3


# ------------------------------------------------------------------ the closed loop


def test_the_static_valve_and_no_delay_are_the_default_loop():
    base = simulate(build("fig4.10", {"sim.ts": "1e-4", "sim.t_final": "0.5"}), warn=False)
    same = simulate(build("fig4.10", {"sim.ts": "1e-4", "sim.t_final": "0.5", "plant.valve_model": "static",
                                      "sim.delay": "0"}), warn=False)
    for k, v in base.as_dict().items():
        assert np.array_equal(np.asarray(v), np.asarray(getattr(same, k)), equal_nan=True), k


@pytest.mark.parametrize("model", ["first_order", "second_order"])
def test_a_very_fast_valve_reproduces_the_static_one_on_fig4_10(model):
    """fig4.10 at Ts = 1e-5 over 2 s: a 1e5 Hz valve moves the errors and the effort by
    under 1e-3. (This loop is chaotic at 2 s: a 1e-12 relative change of the flow gain moves
    its control effort by 8e-4, so 1e-3 is about the floor of any comparison here.)"""
    ref = simulate(build("fig4.10", TWO_S), warn=False)
    m = simulate(build("fig4.10", {**TWO_S, "plant.valve_model": model, "plant.valve_bandwidth": "1e5"}), warn=False)
    for k in ("rms_error", "iae", "control_effort"):
        assert _rel(getattr(m, k), getattr(ref, k)) < 1e-3, (k, _rel(getattr(m, k), getattr(ref, k)))
    assert not bool(m.diverged)


@pytest.mark.parametrize("model", ["first_order", "second_order"])
def test_a_fast_valve_converges_to_the_static_one_on_the_pure_sign_smc(model):
    """fig4.16-smc (pure sign, Ts = 1e-5) over 2 s, at 1e5, 1e6 and 1e7 Hz.

    - The control effort feels the spool's lag (1.6 us first order, ``2 zeta / w`` = 2.2 us
      second order at 1e5 Hz, a fifth of a sample) and converges as about 1 / f_v: under
      2e-3, 5e-4 and 1e-4 (measured 1.4e-3 / 1.8e-3, 2.2e-4 / 2.9e-4, 3.4e-5 / 3.9e-5). A
      1e-3 agreement at 1e5 Hz does not hold.
    - The position follows the static loop's to 1e-3 of its range at 1e5 Hz.
    - The steady error is not a quantity to compare to 1e-3: it is fixed only to a band.
      On the surface ``sigma`` [N] nothing but the switch acts (``sigma' = -W sgn(sigma)``
      in the nominal model), so ``sigma`` steps by ``W Ts`` each sample and every mean of
      ``sigma`` within ``W Ts / 2`` is a period-2 orbit. With ``x3' = 0``, ``x2 = -d`` and
      the true stiffness, ``sigma = sbar`` gives the steady error
      ``e = (sbar + 2 lam_s mt d - dkl r) / (lam_s^2 mt + dkl)``: -15.4 mm within
      +-1.64 mm. Where in that band a loop settles depends on its switching history, and a
      shift persists (measured: 0.66 mm at 5.6e5 Hz, unchanged from 0.5 s to 10 s), so
      rms_error and iae move by up to 4e-2 at some bandwidths. Every loop's final error must
      lie in the band."""
    scn = build("fig4.16-smc", TWO_S)
    p, c = scn.plant, scn.controller
    lam_mt = float(c.lam_s) ** 2 * float(p.mt) + float(p.dkl)
    e_star = (2 * float(c.lam_s * p.mt * scn.disturbance.amplitude) - float(p.dkl * scn.reference.amplitude)) / lam_mt
    half_band = float(c.W * scn.sim.ts) / 2 / lam_mt
    ref, tr0 = simulate(scn, save_every=100, warn=False)
    x3_range = float(jnp.max(jnp.abs(tr0.x[:, 2])))
    runs = [("static", ref, tr0)]
    for f, tol in (("1e5", 2e-3), ("1e6", 5e-4), ("1e7", 1e-4)):
        m, tr = simulate(build("fig4.16-smc", {**TWO_S, "plant.valve_model": model, "plant.valve_bandwidth": f}),
                         save_every=100, warn=False)
        assert not bool(m.diverged)
        assert _rel(m.control_effort, ref.control_effort) < tol, (f, _rel(m.control_effort, ref.control_effort))
        if f == "1e5":
            assert float(jnp.max(jnp.abs(tr.x[:, 2] - tr0.x[:, 2]))) < 1e-3 * x3_range
        runs.append((f, m, tr))
    for f, _, tr in runs:
        e_end = float(tr.x[-1, 2] - tr.r[-1])
        assert abs(e_end - e_star) < half_band, (f, e_end, e_star, half_band)


def _plant_rhs(x, i, p: dict, d):
    """(4.1) with the spool current ``i``, written here from MODEL.md, not from ehss_jax."""
    x1, x2, x3 = x
    pd = p["Ps"] - p["Pr"]
    m = np.sqrt(max(pd - np.sign(i) * x1, 0.0))
    g = 4 * p["B"] / p["Vt"]
    dx1 = g * (p["k"] * i * m - p["alpha"] * x1 / (1 + p["gamma"] * abs(i)) - p["S"] * x2)
    dx2 = (p["S"] * x1 - p["b"] * x2 - (p["kl"] + p["dkl"]) * x3) / p["mt"]
    return [dx1, dx2, x2 + d]


@pytest.mark.parametrize("model,n_delay", [("second_order", 1), ("first_order", 2)])
def test_the_loop_with_a_100hz_valve_and_a_delay_agrees_with_solve_ivp(model, n_delay):
    """The whole closed loop again, with scipy's ``solve_ivp`` (DOP853, rtol 1e-10) on the
    augmented plant + valve system written here; the law is ehss_jax's, called at each
    sample on scipy's state (its equations are tested elsewhere). A boundary layer wide enough
    that the valve never saturates: with a bang-bang command (phi = 1000 here saturates a
    quarter of the periods) the loop amplifies round-off, and the two runs part after 0.1 s
    whatever the step, as any two chaotic runs do."""
    over = {"sim.ts": "1e-4", "sim.t_final": "0.3", "controller.phi": "1e5", "plant.valve_model": model,
            "plant.valve_bandwidth": "100", "sim.delay": str(n_delay), "plant.dkl": "2000",
            "disturbance.amplitude": "0.05"}
    scn = build("fig4.10", over)
    _, traj = simulate(scn, save_every=1, warn=False)
    pp = {f: float(getattr(scn.plant, f)) for f in ("B", "Vt", "gamma", "alpha", "k", "Ps", "Pr", "S", "b", "kl",
                                                    "dkl", "mt", "u_max")}
    w, zeta = 2 * np.pi * 100.0, 0.7
    d = float(scn.disturbance.amplitude)  # a constant disturbance
    ts, n = 1e-4, scn.n_steps
    law = jax.jit(lambda t, x: scn.controller.step(t, x, (), derivatives(scn.reference, t), scn.plant)[0])

    def rhs(t, X, u):
        x, i = X[:3], X[3]
        if model == "first_order":
            di = [w * (u - i)]
        else:
            di = [X[4], w * w * (u - i) - 2 * zeta * w * X[4]]
        return _plant_rhs(x, i, pp, d) + di

    X = np.zeros(4 if model == "first_order" else 5)
    queue = [0.0] * n_delay
    xs = [X[:3].copy()]
    for k in range(n):
        u = float(np.clip(law(k * ts, jnp.asarray(X[:3])), -pp["u_max"], pp["u_max"]))
        queue.append(u)
        u_app = queue.pop(0)
        X = solve_ivp(rhs, (k * ts, (k + 1) * ts), X, args=(u_app,), method="DOP853", rtol=1e-10,
                      atol=[1e-3, 1e-12, 1e-14] + [1e-14] * (len(X) - 3)).y[:, -1]
        X[0] = np.clip(X[0], -(pp["Ps"] - pp["Pr"]), pp["Ps"] - pp["Pr"])
        xs.append(X[:3].copy())
    xs = np.array(xs)
    x3, ours = xs[:, 2], np.asarray(traj.x)[:, 2]
    err = np.max(np.abs(ours - x3)) / np.max(np.abs(x3))
    assert err < 0.02, err  # the bound
    assert err < 1e-4, err
    e_ss = np.max(np.abs(x3[-900:] - 0.3))  # the steady-state error, both ways
    assert abs(float(np.max(np.abs(ours[-900:] - 0.3))) - e_ss) < 0.02 * e_ss
    # What is left is the integrator's: four substeps a period shrink it.
    _, fine = simulate(build("fig4.10", {**over, "sim.substeps": "4"}), save_every=1, warn=False)
    early = slice(0, 1000)
    e1 = np.max(np.abs(ours[early] - x3[early]))
    e4 = np.max(np.abs(np.asarray(fine.x)[early, 2] - x3[early]))
    assert e4 < e1 / 3, (e1, e4)


def test_a_delay_shifts_the_applied_current_by_exactly_n_periods():
    for n in (1, 3, 7):
        scn = build("fig4.16-smc", {"sim.ts": "1e-4", "sim.t_final": "0.05", "sim.delay": str(n)})
        _, traj = simulate(scn, save_every=1, warn=False)
        u, i = np.asarray(traj.u), np.asarray(traj.i)
        # u[k], i[k]: the law's and the valve's current over the period ending at t_k.
        assert np.all(i[1:n + 1] == 0.0)
        assert np.array_equal(i[n + 1:], u[1:-n])
        assert np.any(u[1:-n] != 0)


def test_the_delay_stage_is_a_ring_buffer():
    scn = build("fig4.10", {"sim.ts": "1e-4", "sim.t_final": "0.01", "sim.delay": "4"})
    cmds = jnp.arange(1.0, 31.0)

    def body(buf, ku):
        k, u = ku
        a, buf = delay(scn, k, u, buf)
        return buf, a

    _, applied = jax.lax.scan(body, jnp.zeros(4), (jnp.arange(30), cmds))
    np.testing.assert_array_equal(np.asarray(applied), np.r_[np.zeros(4), np.arange(1.0, 27.0)])


def test_a_valve_changes_the_loop_and_chattering_valve_reads_the_spool():
    base = {"sim.ts": "1e-4", "sim.t_final": "1.0", "controller.kind": "smc"}
    ideal = simulate(build("fig4.10", base), warn=False)
    fast = simulate(build("fig4.10", {**base, "plant.valve_model": "first_order", "plant.valve_bandwidth": "1e6"}),
                    warn=False)
    slow = simulate(build("fig4.10", {**base, "plant.valve_model": "first_order", "plant.valve_bandwidth": "20"}),
                    warn=False)
    # A spool that follows every command sees the raw chattering; the ideal loop's metric is
    # a 100 Hz lag of the command.
    assert _rel(fast.chattering_valve, fast.chattering) < 0.01
    assert float(slow.chattering_valve) < float(slow.chattering)
    assert _rel(slow.iae, ideal.iae) > 0.02  # and the plant sees the slow spool


# ------------------------------------------------------------------ the sensors


def _scan_sensor(sensor, xs, ts=1e-4):
    def body(filt, kx):
        k, x = kx
        xm, filt = sensor.state(x, k, ts, filt)
        return filt, xm

    _, out = jax.lax.scan(body, sensor.init(), (jnp.arange(xs.shape[0]), xs))
    return np.asarray(out)


def test_quantized_position_lies_on_the_grid():
    res = 2e-6
    s = Sensor(position_resolution=res, velocity="true")
    x3 = np.random.default_rng(0).uniform(-0.4, 0.4, 5000)
    xs = jnp.stack([jnp.zeros(5000), jnp.zeros(5000), jnp.asarray(x3)], axis=1)
    y = _scan_sensor(s, xs)[:, 2]
    steps = y / res
    np.testing.assert_allclose(steps, np.round(steps), rtol=0, atol=1e-6)
    assert np.max(np.abs(y - x3)) <= res / 2 * (1 + 1e-9)
    assert len(np.unique(np.round(steps))) > 1000


def test_pressure_noise_has_its_standard_deviation():
    std, n = 4e4, 20000
    s = Sensor(pressure_noise_std=std, key=jax.random.PRNGKey(3))
    p = _scan_sensor(s, jnp.tile(jnp.array([1e6, 0.0, 0.1]), (n, 1)))[:, 0] - 1e6
    # The sample std's own spread is std / sqrt(2 n) = 0.5 %: 3 % is six of them.
    assert abs(np.std(p) / std - 1) < 0.03
    assert abs(np.mean(p)) < 4 * std / np.sqrt(n)
    assert abs(np.corrcoef(p[:-1], p[1:])[0, 1]) < 0.03  # white: independent per sample


def test_differentiated_velocity_of_a_ramp_is_its_slope():
    slope, ts, fc = 0.07, 1e-4, 500.0
    s = Sensor(velocity="differentiated", velocity_cutoff=fc)
    t = ts * np.arange(3000)
    xs = jnp.stack([jnp.zeros_like(t), jnp.zeros_like(t), jnp.asarray(slope * t + 0.01)], axis=1)
    v = _scan_sensor(s, xs, ts)[:, 1]
    assert v[0] == 0.0
    tau_steps = 1.0 / (2 * np.pi * fc * ts)  # the filter's time constant, in samples
    settled = int(40 * tau_steps)
    np.testing.assert_allclose(v[settled:], slope, rtol=1e-9)
    # Before then it rises as the first-order filter does: a = exp(-2 pi fc ts) per sample.
    a = np.exp(-2 * np.pi * fc * ts)
    np.testing.assert_allclose(v[1:20], slope * (1 - a ** np.arange(1, 20)), rtol=1e-9)


def test_the_default_sensor_reads_the_state_exactly():
    x = jnp.array([3e6, -0.12, 0.2345678901])
    xm, filt = Sensor().state(x, jnp.asarray(5), 1e-4, None)
    assert np.array_equal(np.asarray(xm), np.asarray(x)) and filt is None


def test_sensors_in_the_loop_are_what_the_law_reads():
    base = {"sim.ts": "1e-4", "sim.t_final": "0.5"}
    exact = simulate(build("fig4.10", base), warn=False)
    same = simulate(build("fig4.10", {**base, "sensor.position_resolution": "0"}), warn=False)
    assert np.array_equal(np.asarray(exact.rms_error), np.asarray(same.rms_error))
    noisy = simulate(build("fig4.10", {**base, "sensor.pressure_noise_std": "2e5"}), warn=False)
    coarse = simulate(build("fig4.10", {**base, "sensor.position_resolution": "2e-3"}), warn=False)
    assert float(noisy.chattering) > 1.5 * float(exact.chattering)
    assert float(coarse.max_abs_error_ss) > float(exact.max_abs_error_ss)


# ------------------------------------------------------------------ gradients, batches


@pytest.mark.slow
def test_gradients_are_finite_through_the_valve_delay_and_sensors():
    from ehss_jax.gradients import value_and_grad

    # A boundary layer wide enough that the valve never saturates: a smooth objective.
    scn = build("fig4.10", {"sim.ts": "1e-4", "sim.t_final": "0.3", "controller.phi": "1e5",
                            "plant.valve_model": "second_order", "plant.valve_bandwidth": "120", "sim.delay": "1",
                            "sensor.velocity": "differentiated", "sensor.pressure_noise_std": "1e4"})

    def f(theta):
        s = eqx.tree_at(lambda s: (s.controller.lam_max, s.plant.valve_bandwidth, s.plant.valve_damping), scn,
                        (theta[0], theta[1], theta[2]))
        from ehss_jax.closed_loop import rollout

        return rollout(s).iae

    theta = jnp.array([35.0, 120.0, 0.7])
    for mode in ("forward", "reverse"):
        v, g = value_and_grad(f, mode)(theta)
        assert np.all(np.isfinite(np.asarray(g))), (mode, g)
    # Each derivative (the gain, the valve's bandwidth and damping) against a central difference.
    for j, h in ((0, 0.035), (1, 0.12), (2, 1e-3)):
        fd = (float(f(theta.at[j].add(h))) - float(f(theta.at[j].add(-h)))) / (2 * h)
        assert abs(float(g[j]) - fd) < 1e-4 * abs(fd), (j, g[j], fd)


def test_new_valve_values_never_retrace(trace_counter):
    base = build("fig4.10", {"sim.ts": "1e-4", "sim.t_final": "0.1", "plant.valve_model": "second_order"})
    b1 = eqx.tree_at(lambda s: s.plant.valve_bandwidth, broadcast(base, 3), jnp.array([80.0, 150.0, 300.0]))
    m1 = trace_counter.batch(b1)
    b2 = eqx.tree_at(lambda s: (s.plant.valve_bandwidth, s.plant.valve_damping), b1,
                     (jnp.array([60.0, 90.0, 200.0]), jnp.full(3, 0.5)))
    m2 = trace_counter.batch(b2)
    assert trace_counter.n == 1
    assert not np.allclose(np.asarray(m1.rms_error), np.asarray(m2.rms_error))
    trace_counter.batch(broadcast(build("fig4.10", {"sim.ts": "1e-4", "sim.t_final": "0.1",
                                                    "plant.valve_model": "first_order"}), 3))
    assert trace_counter.n == 2


def test_a_batch_draws_the_valve_bandwidth_per_rollout():
    bw = np.array([80.0, 150.0, 300.0])
    b = build_batch("fig4.10", {"sim.ts": 1e-4, "sim.t_final": 0.2, "plant.valve_model": "second_order",
                                "plant.valve_bandwidth": bw}, 3)
    from ehss_jax import simulate_batch

    m = simulate_batch(b, warn=False)
    for j in range(3):
        one = simulate(build("fig4.10", {"sim.ts": "1e-4", "sim.t_final": "0.2", "plant.valve_model": "second_order",
                                         "plant.valve_bandwidth": str(bw[j])}), warn=False)
        assert _rel(m.rms_error[j], one.rms_error) < 1e-9


# ------------------------------------------------------------------ profiles and input


def test_the_typical_profile_sets_its_keys_under_explicit_ones():
    out = expand("typical", "fig4.10", {"sim.delay": 3})
    assert out["sim.delay"] == 3 and out["plant.valve_model"] == "second_order"
    assert {k for k in PROFILES["typical"]} <= set(out)
    obs = expand("typical", "fig5.2-hg", {})
    assert "sensor.velocity" not in obs and "sensor.pressure_noise_std" not in obs
    assert obs["plant.valve_model"] == "second_order"
    assert expand("ideal", "fig4.10", {"plant.dkl": 1.0}) == {"plant.dkl": 1.0}
    scn = build("fig4.10", expand("typical", "fig4.10", {}))
    assert scn.delay == 1 and type(scn.valve).name == "second_order" and scn.sensor.velocity == "differentiated"
    build("fig5.2-hg", expand("typical", "fig5.2-hg", {"sim.ts": 1e-4, "sim.t_final": 0.1}))


def test_a_sweep_config_takes_the_profile_and_its_draws(tmp_path):
    from ehss_jax.sweep import config as C

    cfg = tmp_path / "s.toml"
    cfg.write_text('scenario = "fig4.10"\nhardware = "typical"\n[set]\n"sim.ts" = 1e-4\n"sim.t_final" = 0.2\n'
                   '[sample."plant.valve_bandwidth"]\ndist = "uniform"\nlow = 80\nhigh = 300\n')
    c = C.load(str(cfg))
    assert c.fixed["plant.valve_model"] == "second_order" and "plant.valve_bandwidth" not in c.fixed
    assert C.load(str(cfg), hardware="typical").fingerprint() == c.fingerprint()
    from ehss_jax.errors import ConfigError

    with pytest.raises(ConfigError, match="hardware"):
        C.load(str(cfg), hardware="ideal")
    plain = tmp_path / "p.toml"
    plain.write_text('scenario = "fig4.10"\n[set]\n"sim.ts" = 1e-4\n"sim.t_final" = 0.2\n')
    flagged = C.load(str(plain), hardware="typical")
    assert flagged.fixed["sim.delay"] == 1 and flagged.text.startswith('hardware = "typical"')



def _sweep_rows(tmp_path, name, head):
    import pyarrow.parquet as pq

    cfg = tmp_path / f"{name}.toml"
    cfg.write_text(f'scenario = "fig4.16-tv"\ncontrollers = ["bs_tv", "smc"]\nn_samples = 3\nseed = 5\n{head}'
                   '[set]\n"sim.ts" = 1e-4\n"sim.t_final" = 0.05\n'
                   '[sample."plant.dkl"]\ndist = "uniform"\nlow = -2500.0\nhigh = 2500.0\n')
    assert main(["sweep", str(cfg), "--out", str(tmp_path / name), "--no-progress"]) == 0
    return pq.read_table(tmp_path / name / "results.parquet").to_pydict()


def test_a_grid_over_hardware_runs_each_profile_as_its_own_sweep_would(tmp_path):
    """grid.hardware = ["ideal", "typical"] pairs the profiles on the same draws: its ideal rows
    are a plain sweep's and its typical rows a hardware = "typical" sweep's, bit for bit, and
    the pressure noise of each row is seeded by its recorded disturbance.seed."""
    both = _sweep_rows(tmp_path, "both", '[grid]\nhardware = ["ideal", "typical"]\n')
    alone = {"ideal": _sweep_rows(tmp_path, "ideal", ""), "typical": _sweep_rows(tmp_path, "typical",
                                                                                'hardware = "typical"\n')}
    assert sorted(set(both["hardware"])) == ["ideal", "typical"] and "disturbance.seed" in both
    for hw, ref in alone.items():
        rows = [i for i, h in enumerate(both["hardware"]) if h == hw]
        for m in ("rms_error", "max_abs_error_ss", "control_effort", "chattering_valve", "saturation_fraction"):
            assert [both[m][i] for i in rows] == ref[m], (hw, m)
        assert [both["plant.dkl"][i] for i in rows] == ref["plant.dkl"]
    assert alone["ideal"]["rms_error"] != alone["typical"]["rms_error"]  # the profile changes the loop
    seeds = {hw: [s for s, h, c in zip(both["disturbance.seed"], both["hardware"], both["controller"])
                  if h == hw and c == "smc"] for hw in alone}
    assert len(set(seeds["ideal"])) == 3 and seeds["ideal"] == seeds["typical"]  # one per draw, paired
    # Each summary names the loop its numbers come from, in the text and the LaTeX caption.
    md = {name: (tmp_path / name / "summary.md").read_text() for name in ("both", "ideal", "typical")}
    assert "Loop: the thesis's ideal one" in md["ideal"] and "Loop: the `typical` hardware profile" in md["typical"]
    assert "`hardware` (a profile per grid point)" in md["both"] and "Loop: the `typical`" not in md["both"]
    assert "Loop: the typical hardware profile" in (tmp_path / "typical" / "summary.tex").read_text()



def test_the_loop_line_names_the_profile_its_values_and_what_is_drawn():
    """Every run's report says which loop its numbers come from: the ideal one, or the profile
    with each value in effect (an explicit key's over the profile's) and the keys drawn."""
    from ehss_jax.hardware import loop_line
    from ehss_jax.sweep import config as C
    from ehss_jax.tune import config as T

    raw = {"scenario": "fig4.10", "hardware": "typical", "set": {"sim.delay": 3},
           "sample": {"plant.valve_bandwidth": {"dist": "uniform", "low": 80.0, "high": 300.0}}}
    c = C.parse(raw)
    line = loop_line(c.hardware, c.fixed, c.swept_keys, c.scenario)
    fixed, drawn = line.split("; swept or drawn: ")
    assert fixed.startswith("Loop: the `typical` hardware profile: ") and "--hardware typical" in drawn
    for key, v in PROFILES["typical"].items():
        if key == "plant.valve_bandwidth":
            assert f"`{key}` =" not in fixed and drawn.startswith(f"`{key}`")
        elif key == "sim.delay":
            assert "`sim.delay` = 3 periods" in fixed
        else:
            assert (f"`{key}` = {v:g}" if isinstance(v, float) else f"`{key}` = {v}") in fixed, key
    assert loop_line("ideal", C.parse({"scenario": "fig4.10"}).fixed) == (
        "Loop: the thesis's ideal one (a static valve, no delay, exact sensors).")
    own = C.parse({"scenario": "fig4.10", "set": {"plant.valve_model": "first_order", "sim.delay": 1}})
    assert loop_line(own.hardware, own.fixed) == "Loop: `plant.valve_model` = first_order, `sim.delay` = 1 period."
    t = T.parse({"scenario": "fig4.10", "hardware": "typical", "tune": {
        "params": {"controller.lam_max": {"low": 1.0, "high": 100.0}},
        "objective": [{"metric": "rms_error", "reduce": "mean", "weight": 1.0}]}})
    assert t.hardware == "typical" and t.fixed["sim.delay"] == 1
    assert t.fingerprint() == T.parse({"scenario": "fig4.10", "set": dict(t.fixed), "tune": {
        "params": {"controller.lam_max": {"low": 1.0, "high": 100.0}},
        "objective": [{"metric": "rms_error", "reduce": "mean", "weight": 1.0}]}}).fingerprint()


BAD_HW = [
    (["simulate", "fig4.10", "--set", "plant.valve_model=third_order"], "plant.valve_model"),
    (["simulate", "fig4.10", "--set", "plant.valve_bandwidth=0"], "plant.valve_bandwidth"),
    (["simulate", "fig4.10", "--set", "plant.valve_bandwidth=-5"], "plant.valve_bandwidth"),
    (["simulate", "fig4.10", "--set", "plant.valve_bandwidth=nan"], "plant.valve_bandwidth"),
    (["simulate", "fig4.10", "--set", "plant.valve_bandwidth=inf"], "plant.valve_bandwidth"),
    (["simulate", "fig4.10", "--set", "plant.valve_damping=0"], "plant.valve_damping"),
    (["simulate", "fig4.10", "--set", "sim.delay=-1"], "sim.delay"),
    (["simulate", "fig4.10", "--set", "sim.delay=1.5"], "sim.delay"),
    (["simulate", "fig4.10", "--set", "sim.delay=101"], "sim.delay"),
    (["simulate", "fig4.10", "--set", "sensor.position_resolution=-1e-6"], "sensor.position_resolution"),
    (["simulate", "fig4.10", "--set", "sensor.pressure_noise_std=-1"], "sensor.pressure_noise_std"),
    (["simulate", "fig4.10", "--set", "sensor.velocity=tachometer"], "sensor.velocity"),
    (["simulate", "fig4.10", "--set", "sensor.velocity_cutoff=0"], "sensor.velocity_cutoff"),
    (["simulate", "fig5.2-hg", "--set", "sensor.velocity=differentiated"], "sensor.velocity"),
    (["simulate", "fig4.10", "--hardware", "premium"], "hardware"),
    (["show", "fig4.10", "--hardware", "premium"], "hardware"),
    (["claims", "--hardware", "premium"], "hardware"),
    (["sweep", "sweeps/default.toml", "--hardware", "premium", "--dry-run"], "hardware"),
    (["bench", "sweeps/bench-smc-vs-backstepping.toml", "--hardware", "premium", "--dry-run"], "hardware"),
]


@pytest.mark.parametrize("args,needle", BAD_HW, ids=[" ".join(a[2:]) for a, _ in BAD_HW])
def test_bad_hardware_input_is_refused_in_one_line(tmp_path, capsys, monkeypatch, args, needle):
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    args = [os.path.join(repo, a) if a.startswith("sweeps/") else a for a in args]
    monkeypatch.chdir(tmp_path)
    rc = main([*args, *(["--save-trajectory", str(tmp_path / "t.npz")] if args[0] == "simulate" else [])])
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in err, err
    assert os.listdir(tmp_path) == []


BAD_HW_GRID = [
    ('[grid]\nhardware = ["ideal", "lab"]\n', "grid.hardware: ['ideal', 'lab']; allowed: a list of profiles"),
    ('[grid]\nhardware = ["typical", "typical"]\n', "names a profile twice"),
    ('[grid]\nhardware = "typical"\n', "grid.hardware: 'typical'; allowed: a list"),
    ('hardware = "typical"\n[grid]\nhardware = ["ideal", "typical"]\n', "the config also says hardware"),
    ('[sample.hardware]\ndist = "choice"\nvalues = ["ideal", "typical"]\n', "sample.hardware: names a profile"),
    ('[set]\nhardware = "typical"\n', "set.hardware: names a profile"),
]


@pytest.mark.parametrize("body,needle", BAD_HW_GRID)
def test_a_bad_grid_over_hardware_is_refused(tmp_path, refused, body, needle):
    (tmp_path / "s.toml").write_text('scenario = "fig4.10"\n' + body)
    refused(["sweep", str(tmp_path / "s.toml"), "--out", str(tmp_path / "out")], tmp_path / "out", needle)
    (tmp_path / "g.toml").write_text('scenario = "fig4.10"\n[grid]\nhardware = ["ideal", "typical"]\n')
    refused(["sweep", str(tmp_path / "g.toml"), "--hardware", "typical", "--out", str(tmp_path / "out")],
            tmp_path / "out", "the config also says hardware")


def test_a_config_with_an_unknown_profile_is_refused(tmp_path):
    from ehss_jax.errors import ConfigError
    from ehss_jax.sweep import config as C
    from ehss_jax.tune import config as T

    cfg = tmp_path / "s.toml"
    cfg.write_text('scenario = "fig4.10"\nhardware = "lab"\n')
    with pytest.raises(ConfigError, match="hardware: 'lab' is not a profile"):
        C.load(str(cfg))
    tcfg = tmp_path / "t.toml"
    tcfg.write_text('scenario = "fig4.10"\nhardware = 3\n[tune]\nsteps = 2\n')
    with pytest.raises(ConfigError, match="hardware"):
        T.load(str(tcfg))


def test_show_lists_the_hardware_keys_with_units_and_sources():
    from ehss_jax.show import resolve

    params, _ = resolve("fig4.10", {}, "typical")
    for key in PROFILES["typical"]:
        assert params[key]["unit"] and params[key]["source"].startswith("hardware 'typical': "), key
    assert params["plant.valve_bandwidth"]["unit"] == "Hz" and params["sim.delay"]["value"] == 1
    ideal, _ = resolve("fig4.10", {})
    assert ideal["plant.valve_model"]["value"] == "static" and ideal["sensor.velocity"]["value"] == "true"
    assert ideal["sensor.position_resolution"]["value"] == 0.0
    obs, _ = resolve("fig5.2-hg", {}, "typical")
    assert "sensor.pressure_noise_std" not in obs and obs["sensor.position_resolution"]["value"] == 2e-6


def test_the_observers_position_is_quantized_only_when_a_resolution_is_set():
    plain = build("fig5.2-hg", {"sim.ts": "1e-4", "sim.t_final": "0.1"})
    assert not plain.sensor.quantized
    q = build("fig5.2-hg", {"sim.ts": "1e-4", "sim.t_final": "0.1", "sensor.position_resolution": "1e-3",
                            "sensor.noise_std": "1e-5"})
    assert q.sensor.quantized
    for x3 in (0.12345, -0.0004, 0.3):
        y, err = q.sensor.position(jnp.asarray(x3), jnp.asarray(7))
        assert abs(float(y) / 1e-3 - round(float(y) / 1e-3)) < 1e-9 and abs(float(err) - (float(y) - x3)) < 1e-15
    m = simulate(q, warn=False)
    assert not bool(m.diverged) and float(m.est_rms_position) > float(simulate(plain, warn=False).est_rms_position)


def test_settings_that_leave_no_loop_to_judge_warn_and_the_typical_profile_does_not():
    """A unit slip in a hardware key runs but judges no loop: a delay of the whole horizon (no
    command arrives), a position quantum of a tenth of the step or more (fig4.16-tv: 0.3 m),
    pressure noise of a tenth of Ps - Pr or more (2.99e7 Pa). Just under each bound, and on the
    `typical` profile, nothing is said."""
    from ehss_jax.checks import numerical_warnings

    def said(over, what):
        scn = build("fig4.16-tv", {"sim.t_final": "0.005", "sim.ts": "1e-4", **over})
        return [w for w in numerical_warnings(scn, "fig4.16-tv") if w.startswith(what)]

    assert len(said({"sim.delay": "50"}, "sim.delay")) == 1  # 50 periods = the horizon
    assert said({"sim.delay": "49"}, "sim.delay") == []
    pd = float(PlantParams().Pd)
    assert len(said({"sensor.position_resolution": "0.03"}, "sensor.position_resolution")) == 1
    assert said({"sensor.position_resolution": "0.0299"}, "sensor.position_resolution") == []
    assert len(said({"sensor.pressure_noise_std": repr(0.1 * pd)}, "sensor.pressure_noise_std")) == 1
    assert said({"sensor.pressure_noise_std": repr(0.099 * pd)}, "sensor.pressure_noise_std") == []
    typical = build("fig4.16-tv", expand("typical", "fig4.16-tv", {}))
    assert not [w for w in numerical_warnings(typical, "fig4.16-tv") if w.startswith(("sim.delay", "sensor."))]
