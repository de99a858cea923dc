"""Per-rollout metrics (MODEL.md section 7), reduced once per block of sample periods.

The loop's record stage emits one :class:`Sample` per period (the tracking error,
the applied current, whether the command saturated, the pressure ratio, whether the
rollout was still live, the valve spool's change (:func:`valve_step`, carried per period),
and the estimation errors and the largest estimate magnitude where those exist).
:func:`reduce_block` folds a block's rows into the :class:`Accumulator` with one variadic
reduction. Measured on the 2-core CPU (benchmarks/throughput.py): as fast as folding each
period into one scalar per running sum in the carry, with 19 fused kernels per period
against 27 (one per running sum); the valve lag as an associative scan over the block, as
before issue 19, cost more than the loop body.

Samples are taken at ``t_k = k Ts`` with the state ``x_k`` and the applied
(saturated) current ``u_k``; integrals are rectangle sums ``sum(.) Ts``.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

METRIC_NAMES = (
    "rms_error",
    "max_abs_error_ss",
    "iae",
    "ise",
    "control_effort",
    "max_abs_u",
    "chattering",
    "chattering_valve",
    "chattering_ss",
    "chattering_valve_ss",
    "saturation_fraction",
    "max_pressure_ratio",
    "settling_time",
    "diverged",
    "diverged_time",
    "diverged_cause",
)
# The metrics of the steady-state window: NaN for a rollout that diverged before it opened.
WINDOW_METRICS = ("rms_error", "max_abs_error_ss", "chattering_ss", "chattering_valve_ss")
# Added when an observer runs, and when a law (or observer) adapts parameters.
OBSERVER_METRIC_NAMES = ("est_rms_position", "est_rms_velocity", "est_rms_pressure")
ADAPTIVE_METRIC_NAMES = ("theta_final", "theta_max_abs")
ALL_METRIC_NAMES = METRIC_NAMES + OBSERVER_METRIC_NAMES + ADAPTIVE_METRIC_NAMES

# SI unit of each metric, and how a table or text output shows it (scale, unit): errors
# in mm and currents in mA, the units a servo engineer reads them in.
UNITS = {
    "rms_error": "m", "max_abs_error_ss": "m", "iae": "m s", "ise": "m^2 s", "control_effort": "A^2 s",
    "max_abs_u": "A", "chattering": "A/s", "chattering_valve": "A/s",
    "chattering_ss": "A/s", "chattering_valve_ss": "A/s", "saturation_fraction": "-", "max_pressure_ratio": "-",
    "settling_time": "s", "diverged": "", "diverged_time": "s", "diverged_cause": "",
    "est_rms_position": "m", "est_rms_velocity": "m/s", "est_rms_pressure": "Pa",
    "theta_final": "-", "theta_max_abs": "-",
}
DISPLAY = {"rms_error": (1e3, "mm"), "max_abs_error_ss": (1e3, "mm"), "iae": (1e3, "mm s"),
           "est_rms_position": (1e3, "mm"), "est_rms_velocity": (1e3, "mm/s"), "max_abs_u": (1e3, "mA"),
           "est_rms_pressure": (1e-5, "bar")}


# How a table names a metric: the raw chattering, a property of the sample period as much as of
# the law, is called raw wherever it is shown beside the valve-side one.
LABELS = {"chattering": "chattering (raw)", "chattering_ss": "chattering_ss (raw)"}


def failure_values(scn) -> dict:
    """What a diverged rollout of ``scn`` scores in a tuning objective, per metric: a bound no
    rollout that stayed inside the stroke can pass, so that a gain set which diverges on a draw
    ranks below every set that holds it (a mask would rank it on its surviving draws alone).
    Errors: twice the stroke (``|r - x3| <= |r| + stroke``); their integrals over the horizon
    ``T``; the effort and the current at the valve's limit (``inf`` without one); the chattering
    of a current swinging over ``2 u_max`` every period; shares and ratios 1; an adaptive
    estimate ``inf`` (no bound: such a term makes a diverged draw's objective infinite)."""
    T = scn.n_steps * scn.sim.ts
    e, u = 2.0 * scn.plant.stroke, scn.plant.u_max
    chat = 2.0 * u / scn.sim.ts
    return {"rms_error": e, "max_abs_error_ss": e, "iae": e * T, "ise": e * e * T, "control_effort": u * u * T,
            "max_abs_u": u, "chattering": chat, "chattering_valve": chat, "chattering_ss": chat,
            "chattering_valve_ss": chat, "saturation_fraction": 1.0, "max_pressure_ratio": 1.0, "settling_time": T,
            "est_rms_position": e, "est_rms_velocity": e / scn.sim.ts, "est_rms_pressure": scn.plant.Ps - scn.plant.Pr,
            "theta_final": jnp.inf, "theta_max_abs": jnp.inf}


def label(name: str) -> str:
    """The name a table shows for metric ``name`` (:data:`LABELS`)."""
    return LABELS.get(name, name)


def display(name: str) -> tuple[float, str]:
    """``(scale, unit)`` to show metric ``name`` in: ``value * scale`` [unit]."""
    return DISPLAY.get(name, (1.0, UNITS.get(name, "")))


# ``diverged_cause`` codes: the guard's verdict, kept in the loop carry.
ALIVE, NONFINITE, STROKE = 0, 1, 2
CAUSES = {ALIVE: "none", NONFINITE: "non-finite state", STROKE: "beyond the stroke"}



class Sample(NamedTuple):
    """What the loop's record stage emits per period (a block of them, stacked, is what
    :func:`reduce_block` reads)."""

    e: jnp.ndarray          # tracking error x3 - r [m]
    u: jnp.ndarray          # applied current [A]
    saturated: jnp.ndarray  # |u_cmd| > u_max
    pressure_ratio: jnp.ndarray  # |x1| / Pd
    live: jnp.ndarray       # not diverged before this period
    est_err: jnp.ndarray | None = None  # true minus estimated state (x1, x2, x3)
    theta_abs: jnp.ndarray | None = None  # largest estimate magnitude
    dv: jnp.ndarray | None = None  # the valve spool current's change over the period [A]


class Accumulator(eqx.Module):
    """Sums, maxima and times over the periods reduced so far."""

    # One scalar per running sum and maximum, not a stacked vector: a tangent (forward-mode
    # gradient) of a metric the objective does not read is then dead code, and the
    # counters' tangents stay symbolic zeros, where a stacked vector carried them all.
    sums: tuple  # _SUMS
    maxes: tuple  # _MAXES
    u_prev: jnp.ndarray  # the last live applied current [A]
    t_last_out: jnp.ndarray  # end of the last live sample period with |e| above the band [s]
    est2_ss: jnp.ndarray | None = None  # squared estimation errors (x1, x2, x3) in the window
    theta_max: jnp.ndarray | None = None  # running max |theta_hat|


_SUMS = ("e2_ss", "n_ss", "abs_e", "e2", "u2", "du", "sat", "n", "dv", "du_ss", "dv_ss")
_MAXES = ("e_ss", "u", "p")
_S = {k: i for i, k in enumerate(_SUMS)}
_M = {k: i for i, k in enumerate(_MAXES)}


class Metrics(eqx.Module):
    """Scalar metrics of one rollout; names match ``ehss simulate --json``.

    ``rms_error``, ``max_abs_error_ss`` [m]: over the steady-state window
    ``t >= (1 - ss_fraction) t_final``; NaN when the rollout diverged before it. ``iae`` [m s], ``ise`` [m^2 s]: over the
    horizon. ``control_effort = int u^2 dt`` [A^2 s]; ``max_abs_u`` [A];
    ``chattering = sum |u_{k+1} - u_k| / T`` [A/s], the applied current's total variation per
    second: for a switching law it grows as ``Ts`` shrinks and has no converged value;
    ``chattering_valve`` [A/s], the total variation per second of that current through the
    valve spool's first-order lag (bandwidth ``plant.valve_bandwidth``, an assumption): what a
    spool that cannot follow the sample rate sees, converging as ``Ts`` shrinks (at ``1e-4`` s
    not yet for every law: ``results/ts-convergence.md``); with a valve that has
    dynamics (:mod:`ehss_jax.valve`), of the spool's own current at the samples; ``chattering_ss``,
    ``chattering_valve_ss`` [A/s]: the same two over the steady-state window only (its total
    variation over the window's duration; NaN when the rollout diverged before it), without the
    start-up transient, which is what a limit on a law's chattering in operation should read;
    ``saturation_fraction``: share
    of samples whose commanded current exceeded ``u_max``; ``max_pressure_ratio =
    max |x1|/Pd``; ``settling_time`` [s]: the time after which ``|e|`` stays within
    ``settle_band`` (``t_final`` if it is outside at the end); ``diverged``,
    ``diverged_time`` [s] (``inf`` when not diverged) and ``diverged_cause`` (0 none,
    1 a non-finite state, 2 travel beyond the stroke). A diverged rollout's other
    metrics cover only the time before divergence.
    """

    rms_error: jnp.ndarray
    max_abs_error_ss: jnp.ndarray
    iae: jnp.ndarray
    ise: jnp.ndarray
    control_effort: jnp.ndarray
    max_abs_u: jnp.ndarray
    chattering: jnp.ndarray
    chattering_valve: jnp.ndarray
    chattering_ss: jnp.ndarray
    chattering_valve_ss: jnp.ndarray
    saturation_fraction: jnp.ndarray
    max_pressure_ratio: jnp.ndarray
    settling_time: jnp.ndarray
    diverged: jnp.ndarray
    diverged_time: jnp.ndarray
    diverged_cause: jnp.ndarray
    est_rms_position: jnp.ndarray | None = None
    est_rms_velocity: jnp.ndarray | None = None
    est_rms_pressure: jnp.ndarray | None = None
    theta_final: jnp.ndarray | None = None
    theta_max_abs: jnp.ndarray | None = None

    def as_dict(self) -> dict:
        """The metrics this rollout (or batch) has, in ``ALL_METRIC_NAMES`` order."""
        return {name: getattr(self, name) for name in ALL_METRIC_NAMES if getattr(self, name) is not None}

    def to_dict(self) -> dict:
        """Plain Python values (lists for a batch), NaN and inf as ``None`` as in ``--json``."""
        import math

        import numpy as np

        def plain(v):
            v = np.asarray(v).tolist()
            if isinstance(v, list):
                return [plain(x) for x in v]
            return None if isinstance(v, float) and not math.isfinite(v) else v

        return {k: plain(v) for k, v in self.as_dict().items()}

    def to_table(self, inputs=None):
        """A ``pyarrow.Table``, one row per rollout, the sweep's column names and types.

        ``inputs``: the (batched) :class:`~ehss_jax.closed_loop.Scenario` these metrics came
        from; each of its numbers that varies across the rollouts becomes a column first
        (``plant.dkl``, ``controller.lam_max``, ...), as a sweep's swept keys do."""
        import numpy as np
        import pyarrow as pa

        d = self.as_dict()
        n = int(np.size(d["diverged"]))
        m = self if np.ndim(d["diverged"]) else jax.tree.map(lambda a: jnp.asarray(a)[None], self)
        cols = {} if inputs is None else varying_inputs(inputs, n)
        return pa.table({k: pa.array(v) for k, v in {**cols, **to_columns(m, n)}.items()})

    def __repr__(self) -> str:
        import numpy as np

        rows = []
        for k, v in self.as_dict().items():
            scale, unit = display(k)
            a = np.asarray(v)
            if a.ndim == 0 and k not in ("diverged", "diverged_cause"):
                rows.append(f"{k}={float(a) * scale:.4g} {unit}".rstrip())
            elif a.ndim == 0:
                rows.append(f"{k}={a.item()}")
            else:
                rows.append(f"{k}=<{a.shape}>")
        return "Metrics(" + ", ".join(rows) + ")"


def init(observer: bool = False, adaptive: bool = False) -> Accumulator:
    z = jnp.zeros((), jnp.float64)
    return Accumulator(
        sums=(z,) * len(_SUMS), maxes=(z,) * len(_MAXES), u_prev=z, t_last_out=z,
        est2_ss=jnp.zeros(3) if observer else None, theta_max=z if adaptive else None,
    )


@jax.custom_jvp
def _sums_and_maxes(S: tuple, M: tuple):
    """Sums of the arrays ``S`` and maxima of the (non-negative) arrays ``M`` along
    axis 0, as one variadic reduction: one pass over the block. A reduction per metric
    costs about as much as the loop itself on CPU."""
    ns = len(S)

    def combine(a, b):
        return (tuple(a[i] + b[i] for i in range(ns))
                + tuple(jnp.maximum(a[i], b[i]) for i in range(ns, len(a))))

    zero = jnp.zeros((), jnp.float64)
    red = jax.lax.reduce(S + M, (zero,) * (ns + len(M)), combine, (0,))
    return red[:ns], red[ns:]


@_sums_and_maxes.defjvp
def _sums_and_maxes_jvp(primals, tangents):
    # jax cannot differentiate a variadic reduce: a sum's tangent is the sum of the
    # tangents, a maximum's the tangent at its argmax (both linear, so reverse mode works).
    (S, M), (dS, dM) = primals, tangents
    out = _sums_and_maxes(S, M)
    ds = tuple(jnp.sum(d, axis=0) for d in dS)
    dm = tuple(jnp.take(d, jnp.argmax(a, axis=0), axis=0) for a, d in zip(M, dM))
    return out, (ds, dm)


def valve_step(iv, u, live, k, valve_a):
    """``(i_{k+1}, |i_{k+1} - i_k|)``: the valve spool's current after period ``k``,
    ``i_{k+1} = a i_k + (1 - a) u_k`` (``a = valve_a = exp(-2 pi f_v Ts)``: the exact
    first-order lag under a held current), starting at the first command; a period that
    does not count (diverged, or a non-finite current) leaves it."""
    ok = live & jnp.isfinite(u)
    i0 = jnp.where(k == 0, jnp.where(ok, u, 0.0), iv)
    i1 = jnp.where(ok, valve_a * i0 + (1.0 - valve_a) * u, i0)
    return i1, jnp.abs(i1 - i0)


def reduce_block(acc: Accumulator, s: Sample, k0, ts, t_ss, band) -> Accumulator:
    """Fold a block of per-period samples ``s`` (periods ``k0 .. k0 + n - 1``) into ``acc``.

    ``live`` is a prefix of ones (a diverged rollout stays diverged), so the last live
    current is the one before the first zero, and only live periods count. The valve
    spool's variation per period ``s.dv`` comes from :func:`valve_step` in the loop."""
    k = k0 + jnp.arange(s.e.shape[0])
    t = k * ts
    # Masks select with ``where``, never multiply: a state that grew huge before it
    # went non-finite has an infinite square, and 0 * inf is NaN.
    live = s.live
    in_ss = live & (t >= t_ss)
    e, u = s.e, s.u
    ae, e2 = jnp.abs(e), e * e
    u_before = jnp.concatenate([acc.u_prev[None], u[:-1]])
    du = jnp.abs(u - u_before)
    # A law that returned a non-finite current (it read a plant whose constants overflow) has
    # diverged there; the whole-horizon current metrics cover the finite currents only.
    u_ok = live & jnp.isfinite(u)
    du_ok = u_ok & jnp.isfinite(du)
    is_last = live & ~jnp.concatenate([live[1:], jnp.zeros(1, bool)])
    zero = jnp.zeros((), e.dtype)

    def on(mask, v):
        return jnp.where(mask, v, zero)

    # The _SUMS, then the last live current and the squared estimation errors.
    sum_terms = [on(in_ss, e2), on(in_ss, 1.0), on(live, ae), on(live, e2), on(u_ok, u * u),
                 on(du_ok & (k > 0), du), on(live & s.saturated, 1.0), on(live, 1.0), on(u_ok, s.dv),
                 on(du_ok & (k > 0) & in_ss, du), on(u_ok & in_ss, s.dv), on(is_last & u_ok, u)]
    if acc.est2_ss is not None:
        sum_terms += [on(in_ss, s.est_err[:, i] ** 2) for i in range(3)]
    # The _MAXES, then the end of the last period out of the band and the largest estimate.
    max_terms = [on(in_ss, ae), on(u_ok, jnp.abs(u)), on(live, s.pressure_ratio), on(live & (ae > band), t + ts)]
    if acc.theta_max is not None:
        max_terms.append(on(live, s.theta_abs))
    sm, mx = _sums_and_maxes(tuple(sum_terms), tuple(max_terms))
    ns, nm = len(_SUMS), len(_MAXES)
    sums = tuple(a + b for a, b in zip(acc.sums, sm[:ns]))
    u_prev = jnp.where(sm[_S["n"]] > 0, sm[ns], acc.u_prev)
    est2 = None if acc.est2_ss is None else acc.est2_ss + jnp.stack(sm[ns + 1:ns + 4])
    maxes = tuple(jnp.maximum(a, b) for a, b in zip(acc.maxes, mx[:nm]))
    t_last_out = jnp.maximum(acc.t_last_out, mx[nm])
    theta_max = None if acc.theta_max is None else jnp.maximum(acc.theta_max, mx[nm + 1])
    return Accumulator(sums, maxes, u_prev, t_last_out, est2, theta_max)


def finalize(acc: Accumulator, cause, ts, t_final, theta_final=None) -> Metrics:
    """``Metrics`` from the accumulator and the guard's ``cause`` code.

    A diverged rollout counted every period up to and including the one that
    diverged, so it diverged at ``n Ts``, ``n`` the live periods."""
    S = {k: acc.sums[i] for k, i in _S.items()}
    M = {k: acc.maxes[i] for k, i in _M.items()}
    diverged = cause != ALIVE
    # A diverged run never settles, whatever its last in-band sample says.
    settling = jnp.where(diverged, t_final, acc.t_last_out)
    # A rollout that diverged before the steady-state window has no steady-state error:
    # NaN (null in JSON and Parquet), never a 0 that reads as perfect tracking.
    reached = S["n_ss"] > 0
    return Metrics(
        rms_error=jnp.where(reached, jnp.sqrt(S["e2_ss"] / jnp.maximum(S["n_ss"], 1.0)), jnp.nan),
        max_abs_error_ss=jnp.where(reached, M["e_ss"], jnp.nan),
        iae=S["abs_e"] * ts,
        ise=S["e2"] * ts,
        control_effort=S["u2"] * ts,
        max_abs_u=M["u"],
        chattering=S["du"] / t_final,
        chattering_valve=S["dv"] / t_final,
        chattering_ss=jnp.where(reached, S["du_ss"] / (jnp.maximum(S["n_ss"], 1.0) * ts), jnp.nan),
        chattering_valve_ss=jnp.where(reached, S["dv_ss"] / (jnp.maximum(S["n_ss"], 1.0) * ts), jnp.nan),
        saturation_fraction=S["sat"] / jnp.maximum(S["n"], 1.0),
        max_pressure_ratio=M["p"],
        settling_time=settling,
        diverged=diverged,
        diverged_time=jnp.where(diverged, S["n"] * ts, jnp.inf),
        diverged_cause=jnp.asarray(cause, jnp.int32),
        **_estimation(acc, S["n_ss"]),
        theta_final=theta_final,
        theta_max_abs=acc.theta_max,
    )


def _estimation(acc: Accumulator, n_ss) -> dict:
    if acc.est2_ss is None:
        return {}
    rms = jnp.where(n_ss > 0, jnp.sqrt(acc.est2_ss / jnp.maximum(n_ss, 1.0)), jnp.nan)
    return {"est_rms_pressure": rms[0], "est_rms_velocity": rms[1], "est_rms_position": rms[2]}


def to_columns(m: Metrics, n: int) -> dict:
    """One column per scalar metric; a vector metric (``theta_final``) becomes
    ``theta_final_0``, ``theta_final_1``, ... Structures without a metric lack its column."""
    import numpy as np

    out = {}
    for name, v in m.as_dict().items():
        v = np.asarray(v)[:n]
        if v.ndim == 2:
            for i in range(v.shape[1]):
                out[f"{name}_{i}"] = v[:, i].astype(np.float64)
        else:
            out[name] = (v.astype(bool) if name == "diverged" else v.astype(np.int32) if name == "diverged_cause"
                         else v.astype(np.float64))
    return out


def varying_inputs(scn, n: int) -> dict:
    """``section.param -> values`` of a batched scenario's numeric leaves that differ across
    its ``n`` rollouts (a random disturbance's and the sensor's keys excluded)."""
    import dataclasses

    import numpy as np

    out = {}
    for section in ("plant", "controller", "observer", "sensor", "contact", "reference", "disturbance", "sim"):
        mod = getattr(scn, section, None)
        if mod is None:
            continue
        for f in dataclasses.fields(mod):
            if f.metadata.get("static", False) or f.name == "key":
                continue
            v = np.asarray(getattr(mod, f.name))
            if v.ndim == 1 and v.shape[0] == n and v.dtype.kind == "f" and np.ptp(v) > 0:
                out[f"{section}.{f.name}"] = v.astype(np.float64)
    return out
