"""Checks of settings and of results that run but mislead: one line each, never refused.
The CLI prints them (``ehss: warning: ...``), the Python API raises them as
:class:`EhssWarning` through the :mod:`warnings` module, and every run command records them."""

from __future__ import annotations

import math
import warnings

import numpy as np

from .controllers import BacksteppingTimeVarying

# A steady-state RMS error above this fraction of a constant reference's step, with the valve
# saturated on under STUCK_SATURATION of the periods: the law sits at an equilibrium of its own
# away from the setpoint (it is not trying), which reads as a plain, bad, tracking result.
STUCK_FRACTION = 0.5
STUCK_SATURATION = 0.05
# The share of sample periods with the commanded current past u_max above which a result is
# flagged "saturated" in every table (sweep and bench ``saturated_share``): a law that sits
# on the valve's limit is a bang-bang law whatever its equation says.
SATURATED_SHARE = 0.05


class EhssWarning(UserWarning):
    """A setting or a result that runs but misleads (see :mod:`ehss_jax.checks`)."""


def numerical_warnings(scn, scenario: str | None = None) -> list[str]:
    """Settings that run but mislead, one line each (printed once, never refused):

    - the steady-state window opens before the time-varying gain (4.30) has reached 95 %
      of ``lam_max`` (at ``ln(20) / eps1``), so the "steady-state" error and the chattering
      (whole horizon and ``*_ss``) still carry the start-up: the gain is still ramping, and a
      longer horizon chatters more;
    - a pure-sign law (``phi = 0``) at ``Ts >= 1e-4``: its tracking error, effort and raw
      chattering move with ``Ts``; for a registry ``scenario`` and law in the shipped table
      (:mod:`ehss_jax.convergence`) the line quotes what ``1e-4`` s changes against ``1e-5`` s.
    """
    out = []
    ts = float(np.max(np.asarray(scn.sim.ts)))
    tf = scn.n_steps * ts
    start = (1.0 - float(np.min(np.asarray(scn.sim.ss_fraction)))) * tf
    c = scn.controller
    if isinstance(c, BacksteppingTimeVarying):
        t95 = math.log(20.0) / float(np.min(np.asarray(c.eps1)))
        if t95 > start:
            out.append(f"the steady-state window opens at {start:g} s, before the time-varying gain reaches 95 % "
                       f"of lam_max ({t95:.3g} s = ln 20 / eps1): its errors and its chattering (over the horizon "
                       "and in the window, chattering_valve_ss) are those of a gain still ramping up, so a longer "
                       "horizon chatters more")
    phis = [np.asarray(getattr(c, f)) for f in ("phi", "phi1", "phi2") if hasattr(c, f)]
    if ts >= 1e-4 - 1e-12 and phis and any(np.any(p == 0) for p in phis):
        out.append(pure_sign_warning(scenario, law_kind(c), ts))
    return out + hardware_warnings(scn, ts, tf)


def hardware_warnings(scn, ts: float, tf: float) -> list[str]:
    """Loop and sensor settings that run but leave no loop to judge (a unit slip, most
    likely: the keys are in periods, metres and pascals):

    - a delay of the whole horizon or more: no command ever reaches the valve;
    - a position quantum of a tenth or more of the reference's amplitude;
    - pressure noise (state feedback) of a tenth or more of ``Ps - Pr``."""
    out = []
    if scn.delay and scn.delay >= scn.n_steps:
        out.append(f"sim.delay = {scn.delay} periods ({scn.delay * ts:g} s) is the horizon ({tf:g} s) or more: "
                   "no command reaches the valve, and the results are the open loop's")
    s = scn.sensor
    if s is None:
        return out
    res = float(np.max(np.asarray(s.position_resolution)))
    amp = getattr(scn.reference, "amplitude", None)
    a = float(np.max(np.abs(np.asarray(amp)))) if amp is not None else 0.0
    if res > 0 and a > 0 and res >= 0.1 * a:
        out.append(f"sensor.position_resolution = {res:g} m is a tenth or more of the reference's amplitude "
                   f"({a:g} m): the law reads the position in steps of {res / a:.2g} of it (the key is in metres: "
                   "a 2 um encoder is 2e-6)")
    noise = float(np.max(np.asarray(s.pressure_noise_std)))
    pd = float(np.min(np.asarray(scn.plant.Pd)))
    if scn.observer is None and noise > 0 and noise >= 0.1 * pd:
        out.append(f"sensor.pressure_noise_std = {noise:g} Pa is a tenth or more of Ps - Pr ({pd:g} Pa): the law's "
                   "pressure feedback is mostly noise (the key is in pascals: 0.4 bar is 4e4)")
    return out


def law_kind(controller) -> str | None:
    """The registry's name of a law (``controller.kind``)."""
    from .scenarios import CONTROLLERS, kind_name

    return kind_name(CONTROLLERS, controller)


def pure_sign_warning(scenario: str | None, law: str | None, ts: float) -> str:
    """What a pure-sign law's results owe to ``Ts``: the shipped table's numbers for this
    scenario and law (:func:`ehss_jax.convergence.lookup`), or how to measure them."""
    from . import convergence as C

    rows = C.lookup(scenario, law, ts)
    head = f"Ts = {ts:g} s with a pure-sign law (phi = 0): its tracking error, effort and raw chattering move with Ts"
    check = f"'ehss simulate {scenario or 'NAME'} --set ... --ts-check' measures them for your settings"
    if not rows:
        return f"{head} (not measured for {law} on {scenario or 'this scenario'} at this Ts); {check}"
    t = C.table()["ts"]

    def err(r):
        a, b = r["max_abs_error_ss"]
        q = C.ratio(r["max_abs_error_ss"])
        return ("diverged" if a is None or b is None else
                f"{1e3 * a:.3g} mm against {1e3 * b:.3g} mm" + (f" ({q:.3g}x)" if q else ""))

    where = {"figure": "the figure's plant", "undisturbed": "the undisturbed nominal plant"}
    parts = [f"on {where.get(p, p)} max |e| in the steady-state window {err(r)}" for p, r in rows.items()]
    r0 = rows.get("figure") or next(iter(rows.values()))
    extra = ", ".join(f"{name} {q:.2g}x" for name, q in
                      (("control effort", C.ratio(r0["control_effort"])), ("raw chattering", C.ratio(r0["chattering"])),
                       ("chattering_valve", C.ratio(r0["chattering_valve"]))) if q is not None)
    return (f"{head}: measured for {law} on {scenario} at Ts = {t[0]:g} s against {t[1]:g} s "
            f"(results/ts-convergence.md): " + "; ".join(parts) + (f"; {extra} on the figure's plant" if extra else "")
            + f"; {check}")


def _floats(v) -> np.ndarray:
    """Per-rollout values as floats, a missing one (None in a results table) NaN."""
    return np.asarray([np.nan if x is None else x for x in np.atleast_1d(v)], float)


def _live_saturation(saturation_fraction, diverged=None) -> np.ndarray:
    """The finite ``saturation_fraction`` of the rollouts that did not diverge."""
    v = _floats(saturation_fraction)
    if diverged is not None:
        v = v[~np.asarray(np.atleast_1d(diverged), bool)]
    return v[np.isfinite(v)]


def stuck(metrics: dict, amplitude) -> np.ndarray:
    """Per rollout: not diverged, a steady-state RMS error above ``STUCK_FRACTION`` of the
    reference amplitude ``amplitude`` [m], and the valve saturated on under
    ``STUCK_SATURATION`` of the periods. ``metrics``: per-rollout arrays by name."""
    rms = _floats(metrics["rms_error"])
    sat = np.asarray(np.atleast_1d(metrics["saturation_fraction"]), float)
    div = np.asarray(np.atleast_1d(metrics["diverged"]), bool)
    amp = np.abs(np.broadcast_to(np.asarray(amplitude, float), rms.shape))
    with np.errstate(invalid="ignore"):
        return ~div & (rms > STUCK_FRACTION * amp) & (amp > 0) & (sat < STUCK_SATURATION)


def result_warnings(metrics: dict, amplitude) -> list[str]:
    """The results that read as valid but are not tracking: stuck equilibria."""
    s = stuck(metrics, amplitude)
    if not s.any():
        return []
    rms = _floats(metrics["rms_error"])[s]
    return [f"{int(s.sum())} of {s.size} rollouts stayed {1e3 * float(np.median(rms)):.3g} mm (median RMS over the "
            "steady-state window) from the step with the valve unsaturated: not tracking there (stuck at an "
            "equilibrium of the law's gains, or still on its way: a longer horizon tells which)"]


def saturation_warnings(metrics: dict, share: float = SATURATED_SHARE) -> list[str]:
    """The valve on its limit (``saturation_fraction`` above ``share``, the level every sweep
    and bench table flags "sat."), for ``simulate``, which has no table: its errors, effort
    and chattering are then a bang-bang law's, whatever the law's equation says."""
    sat = _live_saturation(metrics["saturation_fraction"], metrics["diverged"])
    over = sat > share
    if not over.any():
        return []
    who = "the valve" if sat.size == 1 else f"{int(over.sum())} of {sat.size} rollouts: the valve"
    return [f"{who} saturated on {100 * float(np.median(sat[over])):.3g} % of the sample periods"
            f"{' (median)' if over.sum() > 1 else ''} (sweep and bench tables flag \"sat.\" past "
            f"{100 * share:g} %): the law acts bang-bang there, so its error, effort and chattering are set by "
            "the valve's limit"]


def saturated(saturation_fraction, diverged=None, share: float = SATURATED_SHARE) -> bool:
    """Whether a group of rollouts is saturated: the median ``saturation_fraction`` over its
    non-diverged rollouts exceeds ``share`` (False when every one diverged)."""
    v = _live_saturation(saturation_fraction, diverged)
    return bool(v.size and float(np.median(v)) > share)


def saturation_share(v) -> float:
    """A config's ``saturated_share``: a number in (0, 1]."""
    from .errors import ConfigError

    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= 1:
        raise ConfigError(f"saturated_share: {v!r}; allowed: a number in (0, 1] (the median share of sample "
                          "periods with the valve saturated above which a result is flagged)")
    return float(v)


def warn(lines: list[str]) -> None:
    """Raise each line as an :class:`EhssWarning` (the Python API's way of saying it)."""
    for line in lines:
        warnings.warn(line, EhssWarning, stacklevel=3)


def reference_amplitude(scn) -> np.ndarray:
    """The step [m] of a constant reference per rollout; NaN for a moving one, which the stuck
    check leaves alone (a law that lags a sine is not at an equilibrium of its own)."""
    from .references import Constant

    if not isinstance(scn.reference, Constant):
        return np.asarray(np.nan)
    return np.abs(np.asarray(scn.reference.amplitude, float))
