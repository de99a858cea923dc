"""Closed-loop throughput: rollout-steps per second (sample periods x rollouts / s).

Case: ``fig4.10`` (time-varying backstepping, 5 Hz sine) at ``Ts = 1e-5`` over
1 s (1e5 periods), 512 rollouts with ``plant.dkl`` over [-2500, 2500] and
``disturbance.amplitude`` over [0, 0.1], sharded over every local device.

Four figures from one run:
- ``api``: :func:`ehss_jax.closed_loop.simulate_batch` (diffrax solver step in a scan);
- ``fused``: the yardstick, a hand-written fixed-step RK4 closed loop in one
  ``lax.scan`` with the same controller, guards and metrics, without diffrax;
- ``oracle``: a plain fused RK4 kernel of the same law with a single ISE accumulator
  (no metrics, guard or blocks), the speed limit of this loop on the machine;
- ``python_loop``: what a user would write first, a NumPy time loop over the
  batch (timed on a few hundred periods and scaled).

Compile time is reported apart and excluded from the rates.

    python benchmarks/throughput.py [--devices N] [--batch 512] [--json]
"""

from __future__ import annotations

import json
import sys
import time


from _common import parse_args, shard


def _options(p):
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--t-final", type=float, default=1.0)
    p.add_argument("--ts", type=float, default=1e-5)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--python-steps", type=int, default=300)
    p.add_argument("--block", type=int, default=None,
                   help="periods per metrics block for the API and fused paths (default: the API's)")


ARGS = parse_args(__doc__, _options) if __name__ == "__main__" else None

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ehss_jax import metrics as M  # noqa: E402
from ehss_jax.closed_loop import DEFAULT_BLOCK, simulate_batch  # noqa: E402
from ehss_jax.plant import project_pressure, saturate, vector_field  # noqa: E402
from ehss_jax.scenarios import build, set_leaves, split_overrides, structure  # noqa: E402


def make_batch(n, ts, t_final):
    structural, _ = split_overrides({"sim.ts": ts, "sim.t_final": t_final})
    base = structure("fig4.10", structural)
    return set_leaves(base, {"plant.dkl": np.linspace(-2500.0, 2500.0, n),
                             "disturbance.amplitude": np.linspace(0.0, 0.1, n)}, batch=n)


def _rk4_period(s, dist):
    p, ts = s.plant, s.sim.ts

    def f(t, x, u):
        return vector_field(t, x, u, dist(t), p)

    def advance(t, x, u):
        k1 = f(t, x, u)
        k2 = f(t + 0.5 * ts, x + 0.5 * ts * k1, u)
        k3 = f(t + 0.5 * ts, x + 0.5 * ts * k2, u)
        k4 = f(t + ts, x + ts * k3, u)
        return project_pressure(x + (ts / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4), p)

    return advance


def fused_rollout(s, block=DEFAULT_BLOCK):
    """Hand-written RK4 sampled loop without diffrax: the same law, guard and twelve
    metrics as the API, reduced per block of periods the same way."""
    p, ctrl, ref = s.plant, s.controller, s.reference
    ts = s.sim.ts
    t_final = s.n_steps * ts
    t_ss = (1.0 - s.sim.ss_fraction) * t_final
    advance = _rk4_period(s, s.disturbance.realize())

    def step(c, k):
        x, cause = c
        t = k * ts
        rd = ref.derivatives(t)
        u_cmd, _ = ctrl.step(t, x, (), rd, p)
        u = saturate(u_cmd, p)
        xn = advance(t, x, u)
        new = jnp.where(~jnp.all(jnp.isfinite(xn)), M.NONFINITE,
                        jnp.where(jnp.abs(xn[2]) > p.stroke, M.STROKE, M.ALIVE))
        live = cause == M.ALIVE
        cause = jnp.where(live, new, cause)
        row = M.Sample(x[2] - rd[0], u, jnp.abs(u_cmd) > p.u_max, jnp.abs(x[0]) / p.Pd, live)
        return (jnp.where(cause == M.ALIVE, xn, x), cause), row

    def outer(ca, k0):
        c, acc = ca
        c, rows = jax.lax.scan(step, c, k0 + jnp.arange(block))
        return (c, M.reduce_block(acc, rows, k0, ts, t_ss, s.sim.settle_band, jnp.exp(-2.0 * jnp.pi * p.valve_bandwidth * ts))), None

    assert s.n_steps % block == 0, "the yardstick runs whole blocks only"
    n_blocks = s.n_steps // block
    (c, acc), _ = jax.lax.scan(outer, ((s.x0, jnp.asarray(M.ALIVE, jnp.int32)), M.init()),
                               jnp.arange(n_blocks) * block)
    return M.finalize(acc, c[1], ts, t_final)


def oracle_rollout(s):
    """The yardstick of issue 8: a plain fused RK4 kernel of the same law with a single
    ISE accumulator, no metrics, guards or blocks. Returns the ISE [m^2 s]."""
    p, ctrl, ref = s.plant, s.controller, s.reference
    ts = s.sim.ts
    advance = _rk4_period(s, s.disturbance.realize())

    def step(c, _):
        k, x, ise = c
        t = k * ts
        rd = ref.derivatives(t)
        u = saturate(ctrl.step(t, x, (), rd, p)[0], p)
        e = x[2] - rd[0]
        return (k + 1, advance(t, x, u), ise + e * e), None

    c, _ = jax.lax.scan(step, (jnp.zeros((), jnp.int64), s.x0, jnp.zeros(())), None, length=s.n_steps)
    return c[2] * ts


def python_loop_rate(n, ts, steps):
    """NumPy time loop over the whole batch (the baseline a user writes first)."""
    scn = build("fig4.10")
    p = {k: float(getattr(scn.plant, k)) for k in ("B", "Vt", "gamma", "alpha", "k", "Ps", "Pr", "S", "b",
                                                   "kl", "mt", "u_max")}
    dkl = np.linspace(-2500.0, 2500.0, n)
    dam = np.linspace(0.0, 0.1, n)
    lam_max, eps1, ko = 35.0, 3.0, 1.0
    Pd = p["Ps"] - p["Pr"]
    beta = p["kl"] + dkl
    c4 = 4 * p["B"] / p["Vt"]
    mtVt = p["mt"] * p["Vt"]
    A = 4 * p["B"] * p["S"] * p["k"] / mtVt

    def f(x, u):
        x1, x2, x3 = x
        m = np.sqrt(np.maximum(Pd - np.sign(u) * x1, 1e-6))
        return np.array([c4 * (p["k"] * u * m - p["alpha"] * x1 / (1 + p["gamma"] * np.abs(u)) - p["S"] * x2),
                         (p["S"] * x1 - p["b"] * x2 - beta * x3) / p["mt"], x2 + dam])

    x = np.zeros((3, n))
    w = 2 * np.pi * 5.0
    t0 = time.perf_counter()
    for k in range(steps):
        t = k * ts
        r = 0.05 * np.array([np.sin(w * t), w * np.cos(w * t), -w**2 * np.sin(w * t), -w**3 * np.cos(w * t)])
        x1, x2, x3 = x
        e1, e2 = x3 - r[0], x2 - r[1]
        e3 = (p["S"] * x1 - p["b"] * x2 - p["kl"] * x3) / p["mt"] - r[2]
        F0 = -(4 * p["B"] * p["S"] ** 2 / mtVt) * x2 - p["b"] / p["mt"] * (e3 + r[2]) - p["kl"] / p["mt"] * x2 - r[3]
        leak = 4 * p["B"] * p["S"] * p["alpha"] / mtVt * x1
        mmin = np.sqrt(np.maximum(Pd - np.abs(x1), 1e-3 * Pd))
        lam = lam_max * (1 - np.exp(-eps1 * t))
        dl = eps1 * (lam_max - lam)
        a1 = 1.5 + eps1 * lam_max + lam + 0.5 * eps1 * lam_max * lam + 0.5 * lam**4
        a2 = 1 + lam + 0.5 * lam**3 + 0.5 * eps1 * lam_max
        h = a1 * e1 + a2 * e2 + e3
        f3 = (e2 + lam * e1) + a1 * e2 + a2 * e3 + F0 + dl * (1 + 0.5 * eps1 * lam_max + 2 * lam**3) * e1 \
            + dl * (1 + 1.5 * lam**2) * e2
        v = -ko * h - np.sign(h) * (np.abs(f3) + dam * np.abs(a1 - p["kl"] / p["mt"]) + np.abs(leak))
        u = np.clip(v / (A * mmin), -p["u_max"], p["u_max"])
        k1 = f(x, u); k2 = f(x + 0.5 * ts * k1, u); k3 = f(x + 0.5 * ts * k2, u); k4 = f(x + ts * k3, u)
        x = x + ts / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        x[0] = np.clip(x[0], -Pd, Pd)
    dt = time.perf_counter() - t0
    return n * steps / dt


def timed(fn, arg, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(arg))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(arg))
        best = min(best, time.perf_counter() - t0)
    return first - best, best


def main(a):
    batch = shard(make_batch(a.batch, a.ts, a.t_final))
    n_steps = int(round(a.t_final / a.ts))
    work = a.batch * n_steps
    block = a.block or DEFAULT_BLOCK
    api = eqx.filter_jit(lambda b: simulate_batch(b, block=block, warn=False))
    compile_api, api_s = timed(api, batch, a.repeats)
    fused = eqx.filter_jit(jax.vmap(lambda s: fused_rollout(s, block)))
    compile_fused, fused_s = timed(fused, batch, a.repeats)
    oracle = eqx.filter_jit(jax.vmap(oracle_rollout))
    compile_oracle, oracle_s = timed(oracle, batch, a.repeats)
    # The three paths compute the same loop; the pure-sign law amplifies rounding-order
    # differences over 1e5 periods, so they agree to a fraction of a percent, not bitwise.
    m_api, m_fused, ise_oracle = api(batch), fused(batch), np.asarray(oracle(batch))
    ise_rel = float(np.max(np.abs(ise_oracle - np.asarray(m_api.ise)) / ise_oracle))
    ra, rf = np.asarray(m_api.rms_error), np.asarray(m_fused.rms_error)
    max_rel_diff = float(np.max(np.abs(ra - rf) / np.abs(rf)))
    py = python_loop_rate(a.batch, a.ts, a.python_steps)
    out = {
        "api_rollout_steps_per_s": work / api_s,
        "fused_rollout_steps_per_s": work / fused_s,
        "oracle_rollout_steps_per_s": work / oracle_s,
        "python_loop_steps_per_s": py,
        "compile_s": compile_api,
        "fused_compile_s": compile_fused,
        "oracle_compile_s": compile_oracle,
        "api_over_fused": fused_s / api_s,
        "api_over_oracle": oracle_s / api_s,
        "api_vs_oracle_max_rel_diff_ise": ise_rel,
        "api_vs_fused_max_rel_diff_rms_error": max_rel_diff,
        "devices": len(jax.devices()),
        "batch": a.batch,
        "block": block,
        "n_steps": n_steps,
        "platform": jax.devices()[0].platform,
    }
    if a.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:28s} {v:.4g}" if isinstance(v, float) else f"{k:28s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main(ARGS))
