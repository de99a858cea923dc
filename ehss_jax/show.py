"""``ehss show NAME [--set ...] [--json]``: what a scenario resolves to.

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

# key -> (unit, meaning, source). Sources: "Table 4.1" (the thesis's parameter table),
# "MODEL.md ..." (the spec's choice where the thesis is silent or wrong), "ours" (our
# default, no source), "ours, untuned" (a gain nobody tuned).
T41 = "thesis Table 4.1"
META = {
    "plant.B": ("Pa", "bulk modulus of the oil", T41),
    "plant.Vt": ("m^3", "total actuator volume", T41),
    "plant.gamma": ("1/A", "leakage-current coefficient", T41),
    "plant.alpha": ("m^3/(s Pa)", "internal leakage coefficient", T41),
    "plant.k": ("m^3/(s A sqrt(Pa))", "valve flow gain", "Table 6.2 / MODEL.md erratum 9 (5.12e-5)"),
    "plant.Ps": ("Pa", "supply pressure", T41),
    "plant.Pr": ("Pa", "return pressure", T41),
    "plant.S": ("m^2", "piston area", T41),
    "plant.b": ("kg/s", "viscous damping (nominal: what the laws use)", T41),
    "plant.kl": ("N/m", "load stiffness (nominal: what the laws use)", T41),
    "plant.dkl": ("N/m", "stiffness error of the true plant, unknown to every law", T41),
    "plant.mt": ("kg", "moving mass (nominal: what the laws use)", T41),
    "plant.u_max": ("A", "valve current limit", "MODEL.md 1 (the thesis is silent)"),
    "plant.stroke": ("m", "|x3| beyond which a rollout counts as diverged", "MODEL.md 1"),
    "plant.db": ("kg/s", "damping error of the true plant, unknown to every law", "ours"),
    "plant.dmt": ("kg", "mass error of the true plant, unknown to every law", "ours"),
    "controller.lam": ("1/s", "backstepping gain lambda (4.12)", "thesis fig4.2-4.5"),
    "controller.lam_max": ("1/s", "final value of the time-varying gain (4.30)", "thesis fig4.6-4.17"),
    "controller.eps1": ("1/s", "rate of the time-varying gain (4.30)", "thesis fig4.6-4.17"),
    "controller.ko": ("-", "linear damping gain on h", "MODEL.md 5.1"),
    "controller.d_max": ("m/s", "the law's bound on |d| (default: the true amplitude)", "MODEL.md 4"),
    "controller.phi": ("units of the switched variable", "boundary layer of sgn (0: pure sign)", "thesis: 0"),
    "controller.phi1": ("m/s", "boundary layer of sgn(s1) (0: pure sign)", "thesis: 0"),
    "controller.phi2": ("m", "boundary layer of sgn(x3 - xr) (0: pure sign)", "thesis: 0"),
    "controller.eps": ("-", "floor of the valve factor, eps Pd", "MODEL.md 5"),
    "controller.lam_s": ("rad/s", "sliding-surface bandwidth (4.54)", "ours, untuned (the thesis gives none)"),
    "controller.W": ("N/s", "reaching gain", "thesis 4.3 (1e7)"),
    "controller.W1": ("1/s", "gain of sgn(s1) in sigma (4.57)", "thesis 4.3.2"),
    "controller.W2": ("m/s", "gain of sgn(x3 - xr) in s1 (4.57)", "thesis 4.3.2"),
    "controller.W3": ("1/s", "position gain of s1 (4.57)", "thesis 4.3.2"),
    "controller.Gamma": ("-", "adaptation gain (times the box half-width squared)", "ours (benchmarks/adaptation_gain.py)"),
    "controller.box": ("-", "estimate box, nominal +- box |nominal|", "ours"),
    "controller.g1_bound": ("N/m^3", "bound on the contact's cubic stiffness", "ours"),
    "controller.F_max": ("kg/s", "the law's bound on the contact's friction", "MODEL.md 5.7"),
    "observer.L1": ("1/s", "observer output-injection gain (5.6)", "thesis chapter 5"),
    "observer.d_max": ("m/s", "the observer's bound on |d|", "MODEL.md 5.5"),
    "observer.omega": ("rad/s", "high-gain observer bandwidth", "ours, untuned"),
    "observer.gamma1": ("-", "observer adaptation gain", "thesis Table 6.1"),
    "observer.x_n": ("m", "position normalisation of the adaptive observer", "ours"),
    "observer.dkl_bound": ("N/m", "bound on |dkl| the adaptive observer projects onto", "ours"),
    "sensor.noise_std": ("m", "position-sensor noise (Gaussian, per sample)", "ours"),
    "contact.g1": ("N/m^3", "cubic ground stiffness (6.57)", "thesis case 2"),
    "contact.F_max": ("kg/s", "ground friction amplitude (6.58)", "thesis case 2"),
    "contact.v0": ("m/s", "friction velocity scale (6.58)", "ours"),
    "reference.amplitude": ("m", "reference amplitude (the value, for a constant)", "thesis figure"),
    "reference.frequency": ("Hz", "reference frequency", "thesis figure"),
    "reference.phase": ("rad", "reference phase", "thesis figure"),
    "reference.omegas": ("rad/s", "frequencies of a sum of sines", "thesis figure"),
    "reference.f0": ("Hz", "chirp start frequency", "ours"),
    "reference.f1": ("Hz", "chirp end frequency", "ours"),
    "reference.duration": ("s", "chirp duration", "ours"),
    "reference.taper": ("-", "chirp cosine-taper fraction at each end", "ours"),
    "disturbance.amplitude": ("m/s", "disturbance amplitude (d enters x3' = x2 + d)", "thesis figure"),
    "disturbance.omega": ("rad/s", "sine disturbance frequency", "thesis figure"),
    "disturbance.bandwidth": ("Hz", "random disturbance bandwidth", "ours"),
    "sim.ts": ("s", "sample period (zero-order hold)", "thesis: 1e-5"),
    "sim.t_final": ("s", "horizon", "thesis figure"),
    "sim.ss_fraction": ("-", "steady-state window: the last fraction of the horizon", "ours"),
    "sim.settle_band": ("m", "settling band", "ours"),
    "sim.substeps": ("-", "solver steps per sample period", "ours"),
    "sim.solver": ("-", "fixed-step solver", "ours (rk4)"),
}


def _leaf(v):
    a = np.asarray(v)
    if a.ndim == 0:
        return float(a)
    return a.tolist()


def resolve(name: str, overrides: dict | None = None) -> dict:
    """Every parameter of the scenario after ``overrides``: ``{key: {value, unit, meaning, source}}``."""
    from .scenarios import build, get_spec, _numeric_fields

    overrides = dict(overrides or {})
    scn = build(name, overrides)
    spec = get_spec(name)
    out = {}

    def add(key, value, source=None):
        unit, meaning, src = META.get(key, ("-", "", "ours"))
        if key in overrides:
            src = "--set"
        elif source is not None:
            src = source
        out[key] = {"value": value, "unit": unit, "meaning": meaning, "source": src}

    for section in ("plant", "controller", "observer", "sensor", "contact", "reference", "disturbance", "sim"):
        mod = getattr(scn, section)
        if mod is None:
            continue
        for f in _numeric_fields(mod):
            key = f"{section}.{f}"
            if key in ("sensor.key",):
                continue
            src = None
            if section == "controller" and f in spec.controller_kwargs and key not in overrides:
                src = f"thesis {name} (registry)"
            add(key, _leaf(getattr(mod, f)), src)
    add("controller.kind", type(scn.controller).__name__, "scenario")
    out["controller.kind"]["meaning"] = "the law"
    add("sim.t_final", float(scn.t_final))
    add("sim.solver", scn.solver)
    add("sim.substeps", scn.substeps)
    add("sim.n_steps", scn.n_steps)
    out["sim.n_steps"].update(unit="-", meaning="sample periods, t_final / ts", source="derived")
    out["reference.kind"] = {"value": type(scn.reference).__name__, "unit": "-", "meaning": "reference type",
                             "source": "thesis figure"}
    out["disturbance.kind"] = {"value": type(scn.disturbance).__name__, "unit": "-", "meaning": "disturbance type",
                               "source": "thesis figure"}
    if scn.observer is not None:
        out["observer.kind"] = {"value": type(scn.observer).__name__, "unit": "-", "meaning": "observer type",
                                "source": "scenario"}
    return out, scn


def demand(scn) -> dict | None:
    """What a sine reference ``A sin(w t)`` asks of the actuator, at no disturbance:
    peak load pressure ``A sqrt((kl + dkl - mt w^2)^2 + (b w)^2) / S`` (a fraction of Pd),
    peak flow ``S A w``, and the current that flow needs at that pressure."""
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
    return {"peak_pressure_over_Pd": P / Pd, "peak_pressure_Pa": P, "peak_flow_m3_s": Q,
            "current_lower_bound_A": u, "u_max_A": float(p.u_max)}


def cmd_show(args) -> int:
    from ._io import dumps
    from .cli import _fail, _parse_sets
    from .scenarios import ConfigError, read_set_file

    try:
        overrides = _parse_sets(args.set)
        if args.set_file:
            overrides = {**read_set_file(args.set_file), **overrides}
        params, scn = resolve(args.name, overrides)
    except ConfigError as e:
        return _fail(str(e))
    dem = demand(scn)
    if args.json:
        print(dumps({"scenario": args.name, "parameters": params, "demand": dem}))
        return 0
    from .scenarios import get_spec

    print(f"{args.name}: {get_spec(args.name).description}")
    w = max(len(k) for k in params)
    for key, p in params.items():
        v = p["value"]
        vs = (f"{v:.6g}" if isinstance(v, float) else str(v)) if not isinstance(v, list) else \
            "[" + ", ".join(f"{x:.4g}" if isinstance(x, float) else str(x) for x in v) + "]"
        print(f"  {key:<{w}}  {vs:>12} {p['unit']:<20} {p['meaning']}  [{p['source']}]")
    if dem is not None:
        print(f"  sine reference demand at no disturbance: peak load pressure {dem['peak_pressure_over_Pd']:.2f} Pd "
              f"({dem['peak_pressure_Pa'] / 1e5:.1f} bar), peak flow {1e3 * dem['peak_flow_m3_s']:.3g} L/s, "
              f"at least {1e3 * dem['current_lower_bound_A']:.3g} mA of current (u_max {1e3 * dem['u_max_A']:.3g} mA)")
    return 0
