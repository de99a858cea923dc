import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ehss_jax.closed_loop import broadcast, simulate, simulate_batch, stack
from ehss_jax.plant import project_pressure, saturate, vector_field
from ehss_jax.scenarios import build
from ehss_jax.solvers import RK4, RK4Tableau

SHORT = {"sim.ts": "1e-4", "sim.t_final": "0.5"}


def _metrics_np(m):
    return {k: np.asarray(v) for k, v in m.as_dict().items()}


def test_batch_equals_loop_of_single_runs():
    values = [(-2500.0, 0.0), (0.0, 0.05), (2500.0, 0.1)]
    singles = [build("fig4.10", {**SHORT, "plant.dkl": a, "disturbance.amplitude": d}) for a, d in values]
    batch = simulate_batch(stack(singles))
    for i, s in enumerate(singles):
        one = _metrics_np(simulate(s))
        for k, v in _metrics_np(batch).items():
            np.testing.assert_allclose(v[i], one[k], rtol=1e-12, atol=0)


def test_no_retrace_with_new_values(trace_counter):
    base = build("fig4.6", SHORT)
    b1 = eqx.tree_at(lambda s: s.plant.dkl, broadcast(base, 4), jnp.array([0.0, 1.0, 2.0, 3.0]))
    m1 = trace_counter.batch(b1)
    assert trace_counter.n == 1
    # New values, one of them weakly typed (jnp.full of a Python float): no new trace.
    b2 = eqx.tree_at(lambda s: (s.plant.dkl, s.controller.lam_max), b1,
                     (jnp.array([-5.0, 1e3, 2e3, 0.0]), jnp.full(4, 30.0)))
    m2 = trace_counter.batch(b2)
    assert trace_counter.n == 1
    assert not np.allclose(np.asarray(m2.rms_error), np.asarray(m1.rms_error))
    # A new structure does trace: the counter can fail.
    trace_counter.batch(broadcast(build("fig4.6", {**SHORT, "sim.t_final": "0.4"}), 4))
    assert trace_counter.n == 2


def test_metrics_converge_as_ts_halves_at_the_observed_order():
    """Successive differences fall by 2^p as Ts halves. Fit p from the first two ratios
    and check that it predicts the third difference (Richardson), that p is at least
    about one (zero-order-hold sampling is first order), and the finest change is small."""
    vals = []
    for ts in ("8e-5", "4e-5", "2e-5", "1e-5"):
        m = simulate(build("fig4.10", {"sim.ts": ts, "sim.t_final": "1.0", "controller.phi": "1000"}))
        vals.append(np.array([float(m.rms_error), float(m.iae)]))
    vals = np.array(vals)
    d = np.abs(np.diff(vals, axis=0))
    order = np.log2(d[:-1] / d[1:])
    p = order.mean(axis=0)
    assert np.all(p > 0.8), order
    predicted = d[1] / 2.0**p
    assert np.all(np.abs(np.log2(d[2] / predicted)) < 0.5), (d, p)
    assert np.all(np.abs(vals[-1] - vals[-2]) / np.abs(vals[-1]) < 0.01)


def test_closed_loop_matches_hand_written_loop():
    """An independent Python-level sampled loop with RK4 gives the same trajectory."""
    scn = build("fig4.4", {"sim.ts": "1e-4", "sim.t_final": "0.05"})
    m, traj = simulate(scn, save_every=1)
    p, ctrl, ref, dist = scn.plant, scn.controller, scn.reference, scn.disturbance
    ts = float(scn.sim.ts)
    f = jax.jit(lambda t, x, u: vector_field(t, x, u, dist(t), p))
    step = jax.jit(lambda t, x: ctrl.step(t, x, (), ref.derivatives(t), p)[0])
    x = jnp.zeros(3)
    xs = [np.asarray(x)]
    for kk in range(scn.n_steps):
        t = kk * ts
        u = saturate(step(t, x), p)
        k1 = f(t, x, u); k2 = f(t + ts / 2, x + ts / 2 * k1, u)
        k3 = f(t + ts / 2, x + ts / 2 * k2, u); k4 = f(t + ts, x + ts * k3, u)
        x = project_pressure(x + ts / 6 * (k1 + 2 * k2 + 2 * k3 + k4), p)
        xs.append(np.asarray(x))
    np.testing.assert_allclose(np.asarray(traj.x), np.array(xs), rtol=1e-9, atol=1e-12)


def test_unrolled_rk4_equals_diffrax_tableau_rk4():
    term = diffrax.ODETerm(lambda t, y, a: jnp.stack([y[1], -jnp.sin(y[0]) + jnp.cos(3 * t)]))
    y0 = jnp.array([0.3, 0.0])
    sols = [diffrax.diffeqsolve(term, s, 0.0, 2.0, 0.01, y0, saveat=diffrax.SaveAt(t1=True)).ys
            for s in (RK4(), RK4Tableau())]
    np.testing.assert_allclose(sols[0], sols[1], rtol=1e-13)


@pytest.mark.parametrize("solver", ["tsit5", "heun"])
def test_other_diffrax_solvers_agree(solver):
    ref = simulate(build("fig4.6", SHORT))
    other = simulate(build("fig4.6", {**SHORT, "sim.solver": solver}))
    np.testing.assert_allclose(float(other.rms_error), float(ref.rms_error), rtol=1e-3)


def test_divergence_is_flagged_with_time_and_stays_finite():
    base = build("fig4.6", SHORT)
    # A stroke limit of 5 cm is crossed on the way to 0.2 m; a normal one is not.
    b = eqx.tree_at(lambda s: s.plant.stroke, broadcast(base, 2), jnp.array([0.05, 1.0]))
    m = simulate_batch(b)
    assert list(np.asarray(m.diverged)) == [True, False]
    t_div = float(m.diverged_time[0])
    assert 0 < t_div < 0.5 and np.isinf(float(m.diverged_time[1]))
    # Every metric finite except those of the steady-state window, which the rollout
    # never reached (it diverged before 0.7 t_final): those are NaN, not a perfect 0.
    from ehss_jax.metrics import WINDOW_METRICS as window

    assert len(window) == 4
    assert t_div < 0.7 * 0.5
    for k, v in _metrics_np(m).items():
        if k in window:
            assert np.isnan(float(v[0])) and np.isfinite(float(v[1])), k
        else:
            assert np.all(np.isfinite(v[0].astype(float))) or v.dtype == bool, k


def test_unstable_gain_diverges_without_nan():
    # ko = 1e6 without valve saturation at Ts = 1 ms blows up in the first period.
    over = {"sim.ts": "1e-3", "sim.t_final": "2", "controller.ko": "1e6", "plant.u_max": "none"}
    m = simulate(build("fig4.2", over))
    assert bool(m.diverged)
    assert float(m.diverged_time) == pytest.approx(1e-3)
    for k, v in _metrics_np(m).items():
        # Diverged in the first period: the steady-state window was never reached.
        from ehss_jax.metrics import WINDOW_METRICS

        assert np.isnan(float(v)) if k in WINDOW_METRICS else np.isfinite(float(v)), k


def test_trajectory_decimation_and_metrics_unchanged():
    scn = build("fig4.6", SHORT)
    m0 = simulate(scn)
    m1, traj = simulate(scn, save_every=7)  # 5000 steps: 714 blocks and a remainder of 2
    assert traj.t.shape == (1 + 5000 // 7,)
    np.testing.assert_allclose(np.diff(np.asarray(traj.t)), 7e-4, rtol=1e-9)
    for k, v in _metrics_np(m0).items():
        np.testing.assert_allclose(np.asarray(getattr(m1, k)), v, rtol=1e-12)


def test_shared_leaves_give_the_per_rollout_result_and_compile_once_per_split():
    """A batch's shared leaves run as scalars (``split_batch``); on a smooth law (boundary layer
    1000) that program and the one with every leaf a per-rollout copy agree to round-off, and
    the keys named per-rollout stay so whatever their values (one program per split)."""
    from ehss_jax.closed_loop import leaf_keys, rollout, split_batch
    from ehss_jax.scenarios import build_batch

    sets = {**SHORT, "controller.phi": 1000.0}
    b = build_batch("fig4.16-tv", {**sets, "plant.dkl": np.array([-2000.0, 0.0, 2000.0, 1000.0])}, 4)
    split = split_batch(b)
    assert [k for k in jax.tree.leaves(leaf_keys(split.per))] == ["plant.dkl"]
    every = split_batch(b, set(jax.tree.leaves(leaf_keys(b))))
    assert len(jax.tree.leaves(every.per)) == len(jax.tree.leaves(b))
    m, m_all = _metrics_np(simulate_batch(split)), _metrics_np(simulate_batch(every))
    for k in m:
        np.testing.assert_allclose(m[k], m_all[k], rtol=1e-9, atol=0, err_msg=k)
    n = []

    def counted(s):
        n.append(1)
        return rollout(s)

    run = eqx.filter_jit(lambda sb: sb.map(counted))
    same = build_batch("fig4.16-tv", {**sets, "plant.dkl": np.zeros(4)}, 4)
    run(split_batch(same, {"plant.dkl"}))
    run(split)
    assert len(n) == 1
    run(split_batch(same))  # dkl shared: another split, another program
    assert len(n) == 2


@pytest.mark.parametrize("crowded,delay", [(False, 37), (True, 38)])
def test_a_loop_of_api_calls_frees_a_crowded_process(monkeypatch, crowded, delay):
    """A notebook that calls ``simulate`` over hundreds of structures meets Linux's limit on
    memory mappings as a sweep does (``ehss_jax/_memory.py``): every ``CHECK_EVERY`` new
    programs the API looks, and a crowded process frees them, so the same structure compiles
    again; an uncrowded one keeps them. Freeing changes no result."""
    import ehss_jax._memory as memory
    import ehss_jax.closed_loop as closed_loop

    traces, real = [], memory.note_compile
    monkeypatch.setattr(closed_loop, "note_compile", lambda: (traces.append(1), real())[1])
    monkeypatch.setattr(memory, "CHECK_EVERY", 1)
    monkeypatch.setattr(memory, "map_limit", lambda: 0 if crowded else 1 << 40)
    scn = build("fig4.10", {"sim.ts": 1e-3, "sim.t_final": 0.05, "sim.delay": delay})  # compiled nowhere else
    first, again = simulate(scn, warn=False), simulate(scn)
    assert len(traces) == (2 if crowded else 1)
    assert first.as_dict() == again.as_dict()
    batch = broadcast(scn, 2)
    simulate_batch(batch, warn=False), simulate_batch(batch, warn=False)
    assert len(traces) == (4 if crowded else 2)
