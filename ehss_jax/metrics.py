"""Per-rollout metrics accumulated online in the scan carry (MODEL.md section 7).

Every quantity is a running sum, max or time, so memory does not grow with
the horizon. Samples are taken at the sampling instants ``t_k = k Ts`` with
the state ``x_k`` and the applied (saturated) current ``u_k``; integrals are
rectangle sums ``sum(.) Ts``.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

METRIC_NAMES = (
    "rms_error",
    "max_abs_error_ss",
    "iae",
    "ise",
    "control_effort",
    "max_abs_u",
    "chattering",
    "saturation_fraction",
    "max_pressure_ratio",
    "settling_time",
    "diverged",
    "diverged_time",
)
# Added when an observer runs, and when a law (or observer) adapts parameters.
OBSERVER_METRIC_NAMES = ("est_rms_position", "est_rms_velocity", "est_rms_pressure")
ADAPTIVE_METRIC_NAMES = ("theta_final", "theta_max_abs")
ALL_METRIC_NAMES = METRIC_NAMES + OBSERVER_METRIC_NAMES + ADAPTIVE_METRIC_NAMES


class Accumulator(eqx.Module):
    """Running sums, maxima and times, packed in few arrays so that the scan
    carry stays small (one fused update per period instead of one per field)."""

    sums: jnp.ndarray   # _SUMS
    maxes: jnp.ndarray  # _MAXES
    u_prev: jnp.ndarray
    t_last_out: jnp.ndarray  # end of the last sample period with |e| above the band
    diverged: jnp.ndarray
    t_diverged: jnp.ndarray
    est2_ss: jnp.ndarray | None = None  # squared estimation errors (x1, x2, x3) in the window
    theta_max: jnp.ndarray | None = None  # running max |theta_hat|


_SUMS = ("e2_ss", "n_ss", "abs_e", "e2", "u2", "du", "sat", "n")
_MAXES = ("e_ss", "u", "p")
_S = {k: i for i, k in enumerate(_SUMS)}
_M = {k: i for i, k in enumerate(_MAXES)}


class Metrics(eqx.Module):
    """Scalar metrics of one rollout; names match ``ehss simulate --json``.

    ``rms_error``, ``max_abs_error_ss`` [m]: over the steady-state window
    ``t >= (1 - ss_fraction) t_final``. ``iae`` [m s], ``ise`` [m^2 s]: over the
    horizon. ``control_effort = int u^2 dt`` [A^2 s]; ``max_abs_u`` [A];
    ``chattering = sum |u_{k+1} - u_k| / T`` [A/s]; ``saturation_fraction``: share
    of samples whose commanded current exceeded ``u_max``; ``max_pressure_ratio =
    max |x1|/Pd``; ``settling_time`` [s]: the time after which ``|e|`` stays within
    ``settle_band`` (``t_final`` if it is outside at the end); ``diverged`` and
    ``diverged_time`` [s] (``inf`` when not diverged). A diverged rollout's other
    metrics cover only the time before divergence.
    """

    rms_error: jnp.ndarray
    max_abs_error_ss: jnp.ndarray
    iae: jnp.ndarray
    ise: jnp.ndarray
    control_effort: jnp.ndarray
    max_abs_u: jnp.ndarray
    chattering: jnp.ndarray
    saturation_fraction: jnp.ndarray
    max_pressure_ratio: jnp.ndarray
    settling_time: jnp.ndarray
    diverged: jnp.ndarray
    diverged_time: jnp.ndarray
    est_rms_position: jnp.ndarray | None = None
    est_rms_velocity: jnp.ndarray | None = None
    est_rms_pressure: jnp.ndarray | None = None
    theta_final: jnp.ndarray | None = None
    theta_max_abs: jnp.ndarray | None = None

    def as_dict(self) -> dict:
        """The metrics this rollout has, in ``ALL_METRIC_NAMES`` order."""
        return {name: getattr(self, name) for name in ALL_METRIC_NAMES if getattr(self, name) is not None}


def init(observer: bool = False, adaptive: bool = False) -> Accumulator:
    z = jnp.zeros((), jnp.float64)
    return Accumulator(
        sums=jnp.zeros(len(_SUMS)), maxes=jnp.zeros(len(_MAXES)), u_prev=z, t_last_out=z,
        diverged=jnp.zeros((), bool), t_diverged=jnp.full((), jnp.inf),
        est2_ss=jnp.zeros(3) if observer else None, theta_max=z if adaptive else None,
    )


def update(acc: Accumulator, t, ts, e, u, saturated, pressure_ratio, t_ss, band,
           est_err=None, theta=None) -> Accumulator:
    """Fold the sample at ``t`` into ``acc``; a diverged rollout stops accumulating.

    ``est_err`` is true minus estimated state (with an observer), ``theta`` the
    current parameter estimates (with adaptation)."""
    live = ~acc.diverged
    w = jnp.where(live, 1.0, 0.0)
    in_ss = jnp.where(t >= t_ss, w, 0.0)
    ae = jnp.abs(e)
    first = acc.sums[_S["n"]] == 0
    du = jnp.where(first, 0.0, jnp.abs(u - acc.u_prev))
    e2 = e * e
    sums = acc.sums + jnp.stack(
        [in_ss * e2, in_ss, w * ae, w * e2, w * u * u, w * du, w * saturated, w]
    )
    maxes = jnp.maximum(acc.maxes, jnp.stack([in_ss * ae, w * jnp.abs(u), w * pressure_ratio]))
    return Accumulator(
        sums=sums,
        maxes=maxes,
        u_prev=jnp.where(live, u, acc.u_prev),
        t_last_out=jnp.where(live & (ae > band), t + ts, acc.t_last_out),
        diverged=acc.diverged,
        t_diverged=acc.t_diverged,
        est2_ss=None if est_err is None else acc.est2_ss + in_ss * est_err * est_err,
        theta_max=None if theta is None else jnp.maximum(acc.theta_max, w * jnp.max(jnp.abs(theta))),
    )


def mark_diverged(acc: Accumulator, bad, t) -> Accumulator:
    """Flag divergence at the first ``t`` where ``bad`` holds."""
    newly = bad & ~acc.diverged
    return eqx.tree_at(
        lambda a: (a.diverged, a.t_diverged),
        acc,
        (acc.diverged | bad, jnp.where(newly, t, acc.t_diverged)),
    )


def finalize(acc: Accumulator, ts, t_final, theta_final=None) -> Metrics:
    S = {k: acc.sums[i] for k, i in _S.items()}
    M = {k: acc.maxes[i] for k, i in _M.items()}
    # A diverged run never settles, whatever its last in-band sample says.
    settling = jnp.where(acc.diverged, t_final, acc.t_last_out)
    return Metrics(
        rms_error=jnp.sqrt(S["e2_ss"] / jnp.maximum(S["n_ss"], 1.0)),
        max_abs_error_ss=M["e_ss"],
        iae=S["abs_e"] * ts,
        ise=S["e2"] * ts,
        control_effort=S["u2"] * ts,
        max_abs_u=M["u"],
        chattering=S["du"] / t_final,
        saturation_fraction=S["sat"] / jnp.maximum(S["n"], 1.0),
        max_pressure_ratio=M["p"],
        settling_time=settling,
        diverged=acc.diverged,
        diverged_time=acc.t_diverged,
        **_estimation(acc, S["n_ss"]),
        theta_final=theta_final,
        theta_max_abs=acc.theta_max,
    )


def _estimation(acc: Accumulator, n_ss) -> dict:
    if acc.est2_ss is None:
        return {}
    rms = jnp.sqrt(acc.est2_ss / jnp.maximum(n_ss, 1.0))
    return {"est_rms_pressure": rms[0], "est_rms_velocity": rms[1], "est_rms_position": rms[2]}
