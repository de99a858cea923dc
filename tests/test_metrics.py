"""Every metric against an independent numpy computation on a ``save_every = 1``
trajectory. The metrics themselves come from separate runs without a trajectory, at
block sizes that do and do not divide the horizon, so the block reduction is what is
tested (a trajectory run reduces one period at a time)."""

import numpy as np
import pytest

from ehss_jax.closed_loop import simulate
from ehss_jax.metrics import ALIVE, STROKE
from ehss_jax.scenarios import build


def _valve_steps(u, ts, f_v):
    """Per period, the change of the spool current, a first-order lag of the held current
    (exact per period), started at the first command: one period at a time."""
    a = np.exp(-2 * np.pi * f_v * ts)
    i, out = u[0], []
    for uk in u:
        nxt = a * i + (1 - a) * uk
        out.append(abs(nxt - i))
        i = nxt
    return np.asarray(out)


def _valve_variation(u, ts, f_v):
    """Total variation of the spool current (:func:`_valve_steps`)."""
    return float(np.sum(_valve_steps(u, ts, f_v)))


def numpy_metrics(scn, traj):
    ts = float(scn.sim.ts)
    n = scn.n_steps
    T = n * ts
    t = np.asarray(traj.t)[:n]
    x = np.asarray(traj.x)
    e = x[:n, 2] - np.asarray(traj.r)[:n]
    u = np.asarray(traj.u)[1:n + 1]  # traj.u[k] is the current held over the period ending at t[k]
    p = scn.plant
    # A diverged rollout is frozen at the state that began its last live period, the
    # one whose step left the stroke: the periods up to that one count.
    moved = np.any(x[1:] != x[:-1], axis=1)
    live = n if moved[-1] else int(np.nonzero(moved)[0][-1]) + 2
    t, e, u = t[:live], e[:live], u[:live]
    ss = t >= (1.0 - float(scn.sim.ss_fraction)) * T
    out = np.abs(e) > float(scn.sim.settle_band)
    m = {
        # A window the rollout never reached has no value: NaN, not a perfect 0.
        "rms_error": np.sqrt(np.mean(e[ss] ** 2)) if ss.any() else np.nan,
        "max_abs_error_ss": np.max(np.abs(e[ss])) if ss.any() else np.nan,
        "iae": np.sum(np.abs(e)) * ts,
        "ise": np.sum(e ** 2) * ts,
        "control_effort": np.sum(u ** 2) * ts,
        "max_abs_u": np.max(np.abs(u)),
        "chattering": np.sum(np.abs(np.diff(u))) / T,
        "chattering_valve": _valve_variation(u, ts, float(p.valve_bandwidth)) / T,
        # The same over the steady-state window, per second of it.
        "chattering_ss": np.sum(np.abs(np.diff(u))[ss[1:]]) / (ss.sum() * ts) if ss.any() else np.nan,
        "chattering_valve_ss": np.sum(_valve_steps(u, ts, float(p.valve_bandwidth))[ss]) / (ss.sum() * ts)
        if ss.any() else np.nan,
        # |u| sits at u_max exactly when the command exceeded it.
        "saturation_fraction": np.mean(np.abs(u) >= float(p.u_max)),
        "max_pressure_ratio": np.max(np.abs(x[:live, 0])) / float(p.Ps - p.Pr),
        # A diverged rollout never settles.
        "settling_time": T if live < n else ((t[out][-1] + ts) if out.any() else 0.0),
    }
    if traj.x_hat is not None:
        err = x[:live] - np.asarray(traj.x_hat)[:live]
        rms = np.sqrt(np.mean(err[ss] ** 2, axis=0)) if ss.any() else np.full(3, np.nan)
        m |= {"est_rms_pressure": rms[0], "est_rms_velocity": rms[1], "est_rms_position": rms[2]}
    if traj.theta is not None:
        th = np.asarray(traj.theta)
        m |= {"theta_max_abs": np.max(np.abs(th[:live])), "theta_final": th[n]}
    return m, live


CASES = [
    ("fig4.16-smc", {"sim.ts": "1e-4", "sim.t_final": "0.5", "plant.u_max": "0.01"}),   # saturates
    ("fig4.8", {"sim.ts": "1e-4", "sim.t_final": "0.73"}),                              # 7300 periods
    ("fig6.9-hg", {"sim.ts": "1e-4", "sim.t_final": "0.31", "sensor.noise_std": "1e-6"}),  # observer + adaptive
    ("fig4.10", {"sim.ts": "1e-4", "sim.t_final": "0.5", "plant.stroke": "0.03"}),      # diverges at the stroke
]


@pytest.mark.parametrize("name,ov", CASES, ids=[c[0] for c in CASES])
def test_every_metric_matches_numpy_on_the_trajectory(name, ov):
    scn = build(name, ov)
    _, traj = simulate(scn, save_every=1)
    ref, live = numpy_metrics(scn, traj)
    for block in (100, 7):
        m = simulate(scn, block=block).as_dict()
        for key, want in ref.items():
            np.testing.assert_allclose(np.asarray(m[key]), want, rtol=1e-9, atol=1e-15, err_msg=f"{key} block {block}")
        diverged = live < scn.n_steps
        assert bool(m["diverged"]) == diverged
        if diverged:
            assert int(m["diverged_cause"]) == STROKE
            np.testing.assert_allclose(float(m["diverged_time"]), live * float(scn.sim.ts), rtol=1e-12)
        else:
            assert int(m["diverged_cause"]) == ALIVE and np.isinf(float(m["diverged_time"]))
    if name == "fig4.16-smc":
        assert 0.0 < ref["saturation_fraction"] < 1.0
