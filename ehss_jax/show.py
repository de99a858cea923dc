"""What a scenario resolves to (``ehss show NAME``), as data: no printing, no CLI.

Every parameter of the plant, controller, observer, sensor, contact, reference,
disturbance and simulation, with its value, unit, meaning and source: the
thesis's Table 4.1, a figure of the thesis, MODEL.md, or our own default (an
untuned default is marked so). For a sine reference, what it demands of the
actuator: the peak load pressure at no disturbance as a fraction of ``Pd``, the
peak flow, and the steady-state current that flow needs.
"""

from __future__ import annotations

import math

import numpy as np

def _leaf(v):
    a = np.asarray(v)
    if a.ndim == 0:
        return float(a)
    return a.tolist()


def resolve(name: str, overrides: dict | None = None, hardware: str = "ideal") -> dict:
    """Every parameter of the scenario after ``overrides`` on the ``hardware`` profile
    (:mod:`ehss_jax.hardware`): ``{key: {value, unit, meaning, source}}``; a profile's value
    names its datasheet or textbook source."""
    from .hardware import expand, profile_source
    from .scenarios import (CONTROLLERS, DISTURBANCES, META, OBSERVER_SENSOR_KEYS, OBSERVERS, REFERENCES, build,
                            get_spec, kind_name, numeric_fields)

    def kind(registry, component) -> str:
        """The name ``--set`` takes (``smc``, ``constant``), not the class's."""
        return kind_name(registry, component) or type(component).__name__

    explicit = dict(overrides or {})
    overrides = expand(hardware, name, explicit)
    profile = {k for k in overrides if k not in explicit}
    scn = build(name, overrides)
    spec = get_spec(name)
    out = {}

    def add(key, value, source=None):
        unit, meaning, src = META.get(key, ("-", "", "ours"))
        if key in overrides:
            src = "--set"
            if key in profile:
                src = f"hardware {hardware!r}: {profile_source(key)}"
        elif source is not None:
            src = source
        out[key] = {"value": value, "unit": unit, "meaning": meaning, "source": src}

    from .sensors import Sensor

    for section in ("plant", "controller", "observer", "sensor", "contact", "reference", "disturbance", "sim"):
        mod = getattr(scn, section)
        if mod is None and section == "sensor" and scn.observer is None:
            # State feedback with the exact state: the sensor keys at the values that read it so.
            mod = Sensor()
        if mod is None:
            continue
        for f in numeric_fields(mod):
            key = f"{section}.{f}"
            if key in ("sensor.key",) or (section == "sensor" and scn.observer is not None
                                          and key not in OBSERVER_SENSOR_KEYS):
                continue
            src = None
            if section == "controller" and f in spec.controller_kwargs and key not in overrides:
                src = f"thesis {name} (registry)"
            add(key, _leaf(getattr(mod, f)), src)
    add("controller.kind", kind(CONTROLLERS, scn.controller), "scenario")
    out["controller.kind"]["meaning"] = f"the law ({type(scn.controller).__name__})"
    add("sim.t_final", float(scn.t_final))
    add("sim.solver", scn.solver)
    add("sim.substeps", scn.substeps)
    add("sim.delay", scn.delay)
    add("plant.valve_model", type(scn.valve).name)
    if scn.observer is None:
        add("sensor.velocity", "true" if scn.sensor is None else scn.sensor.velocity)
    add("sim.n_steps", scn.n_steps)
    out["sim.n_steps"].update(unit="-", meaning="sample periods, t_final / ts", source="derived")
    out["reference.kind"] = {"value": kind(REFERENCES, scn.reference), "unit": "-",
                             "meaning": f"reference type ({type(scn.reference).__name__})", "source": "thesis figure"}
    out["disturbance.kind"] = {"value": kind(DISTURBANCES, scn.disturbance), "unit": "-",
                               "meaning": f"disturbance type ({type(scn.disturbance).__name__})",
                               "source": "thesis figure"}
    if scn.observer is not None:
        out["observer.kind"] = {"value": kind(OBSERVERS, scn.observer), "unit": "-",
                                "meaning": f"observer type ({type(scn.observer).__name__})", "source": "scenario"}
    return out, scn


def demand(scn) -> dict | None:
    """What a sine reference ``A sin(w t)`` asks of the actuator, at no disturbance:
    peak load pressure ``A sqrt((kl + dkl - mt w^2)^2 + (b w)^2) / S`` (a fraction of Pd),
    peak flow ``S A w``, and the current that flow needs at that pressure. Infeasible when
    either exceeds its limit (``Pd``, ``u_max``): ``largest_amplitude_m`` is the largest
    amplitude both admit at this frequency, necessary conditions both (no disturbance)."""
    from .references import Sine

    ref = scn.reference
    if not isinstance(ref, Sine):
        return None
    p = scn.plant
    A = abs(float(ref.amplitude))
    w = 2 * math.pi * float(ref.frequency)
    beta, mt, b, S = float(p.beta), float(p.mt_true), float(p.b_true), float(p.S)
    P = A * math.sqrt((beta - mt * w * w) ** 2 + (b * w) ** 2) / S
    Pd = float(p.Pd)
    Q = S * A * w
    # Q = k u sqrt(Pd - sign(u) x1): with the whole supply difference across the valve
    # (no load pressure) the current is smallest, so this is a lower bound.
    u = Q / (float(p.k) * math.sqrt(Pd))
    need, largest, limit = _sine_limits(A, w, beta, mt, b, S, float(p.k), Pd, float(p.u_max))
    return {"peak_pressure_over_Pd": P / Pd, "peak_pressure_Pa": P, "peak_flow_m3_s": Q,
            "current_lower_bound_A": u, "current_needed_A": need, "u_max_A": float(p.u_max),
            "feasible": bool(A <= largest), "largest_amplitude_m": largest, "limited_by": limit}


def _sine_limits(A, w, beta, mt, b, S, k, Pd, u_max, n=4096):
    """``(current needed [A], largest feasible amplitude [m], the limit that sets it)`` of
    ``x3 = A sin(w t)`` on the rigid, leak-free cylinder: the load pressure
    ``x1 = (beta x3 + b x3' + mt x3'') / S`` must stay within ``Pd``, and the valve must pass
    the flow ``S x3'`` through ``k u sqrt(Pd - sign(u) x1)`` (4.1) with ``|u| <= u_max``. Both
    are necessary conditions; the current needed grows with ``A``, so the largest amplitude
    is found by bisection over one period sampled at ``n`` phases."""
    th = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    p1 = (beta * np.sin(th) + b * w * np.cos(th) - mt * w * w * np.sin(th)) / S  # load pressure per metre
    q1 = S * w * np.cos(th)  # flow per metre

    def current(a):
        drop = Pd - np.sign(q1) * a * p1
        return np.inf if np.any(drop <= 0) else float(np.max(a * np.abs(q1) / (k * np.sqrt(drop))))

    a_pressure = Pd / np.max(np.abs(p1)) if np.max(np.abs(p1)) > 0 else math.inf
    lo, hi = 0.0, min(a_pressure, 1e3)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if current(mid) <= u_max else (lo, mid)
    limit = "supply pressure" if hi >= a_pressure * (1 - 1e-9) else "valve current"
    return current(A), lo, limit


# ``ehss show --solve KEY``: the keys a sine's feasibility bounds, and which way.
SOLVE = {"reference.frequency": "max", "reference.amplitude": "max", "plant.u_max": "min"}
F_LOW, F_HIGH = 1e-3, 1e4  # the frequency search's range [Hz]


def solve(scn, key: str) -> dict:
    """The largest (``reference.frequency``, ``reference.amplitude``) or smallest
    (``plant.u_max``) value of ``key`` at which the sine reference is feasible by
    :func:`demand`'s necessary conditions, every other number as in ``scn``:
    ``{"key", "direction", "value", "limited_by"}``; ``value`` None where no value is
    feasible. The frequency is the largest up to which every lower one is feasible (a scan of
    a log grid, then bisection); feasibility falls monotonically with amplitude and rises with
    ``u_max``, so those two are closed-form bisections of :func:`_sine_limits`."""
    from .errors import ConfigError
    from .references import Sine

    if key not in SOLVE:
        raise ConfigError(f"--solve: {key!r}; allowed: {', '.join(SOLVE)}")
    ref = scn.reference
    if not isinstance(ref, Sine):
        raise ConfigError(f"--solve {key}: the scenario's reference is not a sine; allowed: a sine reference "
                          "(fig4.10 to fig4.13)")
    p = scn.plant
    A = abs(float(ref.amplitude))
    args = (float(p.beta), float(p.mt_true), float(p.b_true), float(p.S), float(p.k), float(p.Pd))

    def limits(w, u_max):
        return _sine_limits(A, w, *args[:4], args[4], args[5], u_max)

    u_max = float(p.u_max)
    w0 = 2 * math.pi * float(ref.frequency)
    out = {"key": key, "direction": SOLVE[key], "value": None, "limited_by": None}
    if key == "reference.amplitude":
        _, largest, lim = limits(w0, u_max)
        out.update(value=largest, limited_by=lim)
    elif key == "plant.u_max":
        need, largest, lim = limits(w0, math.inf)
        if A <= largest and math.isfinite(need):
            out.update(value=need, limited_by="valve current")
        else:
            out.update(limited_by="supply pressure")
    else:
        def ok(f):
            return A <= limits(2 * math.pi * f, u_max)[1]

        grid = np.logspace(math.log10(F_LOW), math.log10(F_HIGH), 400)
        good = np.array([ok(f) for f in grid])
        if not good[0]:
            return out
        if good.all():
            out.update(value=math.inf, limited_by=f"none below {F_HIGH:g} Hz")
            return out
        i = int(np.argmin(good))  # the first infeasible grid frequency
        lo, hi = float(grid[i - 1]), float(grid[i])
        for _ in range(100):
            mid = math.sqrt(lo * hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        out.update(value=lo, limited_by=limits(2 * math.pi * hi, u_max)[2])
    return out


def law_gains(scenario: str, law: str, fixed: dict | None = None, swept: tuple = ()) -> list[dict]:
    """Each numeric ``controller.*`` value a law runs with on a scenario under ``fixed`` (a
    config's ``[set]``, a gain file's values): ``{key, value, source, untuned}`` each; a key in
    ``swept`` has no single value (``value`` None, source ``swept``)."""
    from .scenarios import ORACLE, STRUCTURAL, STRUCTURAL_NUMERIC, get_spec, is_oracle, known_keys

    spec = get_spec(scenario)
    keys = known_keys(spec, law, (fixed or {}).get("disturbance.kind"), (fixed or {}).get("observer.kind"))
    over = {k: v for k, v in (fixed or {}).items()
            if k in keys and k not in swept and (k in STRUCTURAL or k in STRUCTURAL_NUMERIC or k.split(".")[0] in
                                                  ("controller", "plant", "disturbance", "observer", "reference"))}
    params, _ = resolve(scenario, {**over, "controller.kind": law})
    out = []
    for key, p in params.items():
        if not key.startswith("controller.") or key == "controller.kind":
            continue
        if key in swept:
            out.append({"key": key, "value": None, "source": "swept", "untuned": False})
        elif is_oracle(key, (fixed or {}).get(key)):
            out.append({"key": key, "value": ORACLE, "source": "oracle: each rollout's |amplitude|", "untuned": False})
        else:
            out.append({"key": key, "value": p["value"], "source": p["source"],
                        "untuned": "untuned" in p["source"] and key not in (fixed or {})})
    return out


def gains_text(gains: list[dict]) -> str:
    """``lam_s=20*, W=1e+07, ...`` (``*``: an untuned default; a swept key as ``swept``, an
    oracle bound as ``true``)."""
    return ", ".join(f"{g['key'].split('.', 1)[1]}=" + ("swept" if g["value"] is None else g["value"]
                                                       if isinstance(g["value"], str) else f"{g['value']:.4g}")
                     + ("*" if g["untuned"] else "") for g in gains)
