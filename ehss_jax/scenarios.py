"""Registry of named scenarios (the thesis's figures, MODEL.md section 8) and the
``--set KEY=VALUE`` override mapping shared by ``ehss simulate`` and ``ehss sweep``.

Keys are ``section.param`` with sections ``plant``, ``controller``,
``reference``, ``disturbance``, ``sim``, and with output feedback ``observer`` and
``sensor`` (``contact`` for the case-2 ground contact). Numeric keys set a leaf and
may take an array (one value per rollout); *structural* keys change the compiled
program (``controller.kind``, ``disturbance.kind``, ``observer.kind``, ``sim.ts``,
``sim.t_final``, ``sim.solver``, ``sim.substeps``) and take one value per compiled batch.
The keys' ranges and cross-field rules live here, once, for the CLI, the configs and
:func:`build_batch` alike; the checks that do not depend on a key (paths, integers, seeds,
sizes, TOML files) are in :mod:`ehss_jax._validate`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .closed_loop import Scenario, SimParams, broadcast
from .controllers import (
    BacksteppingConstant,
    BacksteppingTimeVarying,
    ContactAdaptive,
    RobustAdaptive,
    SlidingModeClassical,
    SlidingModeDiscontinuous,
)
from .disturbances import ConstantDisturbance, RandomDisturbance, SineDisturbance
from .observers import (
    AdaptiveHighGainObserver,
    AdaptiveThesisObserver,
    HighGainObserver,
    Sensor,
    ThesisObserver,
)
from .plant import Contact, PlantParams
from .references import Chirp, Constant, Sine, SumOfSines
from .solvers import DEFAULT_SOLVER, SOLVERS


class ConfigError(ValueError):
    """Bad user input: a one-line message naming the key and what is allowed.

    The message often quotes what the user wrote (a TOML key, a flag value), which may hold a
    newline or another control character; those are escaped so that the refusal stays one line.
    """

    def __init__(self, message="", *args):
        super().__init__(one_line(str(message)), *args)


def one_line(text: str) -> str:
    """`text` with control characters escaped, so that it prints as one line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


CONTROLLERS = {
    "bs_const": BacksteppingConstant,
    "bs_tv": BacksteppingTimeVarying,
    "smc": SlidingModeClassical,
    "smcd": SlidingModeDiscontinuous,
    "adaptive": RobustAdaptive,
    "adaptive_contact": ContactAdaptive,
}
# "thesis" variants are oracles (they read the true state); the others are implementable.
OBSERVERS = {
    "none": None,
    "thesis": ThesisObserver,
    "high_gain": HighGainObserver,
    "adaptive_thesis": AdaptiveThesisObserver,
    "adaptive_high_gain": AdaptiveHighGainObserver,
}
DISTURBANCES = {"constant": ConstantDisturbance, "sine": SineDisturbance, "random": RandomDisturbance}
REFERENCES = {"constant": Constant, "sine": Sine, "sum_of_sines": SumOfSines, "chirp": Chirp}


@dataclasses.dataclass(frozen=True)
class ScenarioSpec:
    name: str
    description: str
    controller: str
    controller_kwargs: dict
    reference: Callable
    disturbance: Callable
    t_final: float = 10.0
    ts: float = 1e-5
    observer: str = "none"
    contact: bool = False


def _ref(cls, **kw):
    return lambda: cls(**kw)


SINE_T = 1.0 / (2.0 * math.pi)  # 1 rad/s in Hz

REGISTRY: dict[str, ScenarioSpec] = {}


def _register(name, description, controller, reference, disturbance, t_final=10.0, observer="none",
              contact=False, **kw):
    REGISTRY[name] = ScenarioSpec(name, description, controller, kw, reference, disturbance, t_final,
                                  observer=observer, contact=contact)


def _register_thesis_figures():
    """Register figures 4.2-6.21 (MODEL.md section 8). A function, so that its loop
    variables stay out of the module."""
    d01 = _ref(ConstantDisturbance, amplitude=0.1)
    r02 = _ref(Constant, amplitude=0.2)
    r03 = _ref(Constant, amplitude=0.3)
    rsin = _ref(Sine, amplitude=0.05, frequency=SINE_T)
    rsum = _ref(SumOfSines, amplitude=0.05)

    _register("fig4.2", "constant-gain backstepping (lam 20), r = 0.2 m, d = 0.1", "bs_const", r02, d01, lam=20.0)
    _register("fig4.3", "constant-gain backstepping, r = 0.2 m, d = 0.1 sin t", "bs_const", r02,
              _ref(SineDisturbance, amplitude=0.1), lam=20.0)
    _register("fig4.4", "constant-gain backstepping, r = 0.05 sin t, d = 0.1", "bs_const", rsin, d01, lam=20.0)
    _register("fig4.5", "constant-gain backstepping, r = 0.05(sin t + sin 2t + sin 3t), d = 0.1", "bs_const",
              rsum, d01, lam=20.0)
    _register("fig4.6", "time-varying backstepping, r = 0.2 m, d = 0.1", "bs_tv", r02, d01)
    _register("fig4.7", "time-varying backstepping, r = 0.3 m, d = 0.1", "bs_tv", r03, d01)
    _register("fig4.8", "time-varying backstepping, r = 0.05 sin t, d = 0.1", "bs_tv", rsin, d01)
    _register("fig4.9", "time-varying backstepping, r = 0.05(sin t + sin 2t + sin 3t), d = 0.1", "bs_tv", rsum, d01)
    for fig, f_hz in (("4.10", 5.0), ("4.11", 10.0), ("4.12", 15.0), ("4.13", 17.0)):
        _register(f"fig{fig}", f"time-varying backstepping (eps1 3), r = 0.05 sin(2 pi {f_hz:g} t), d = 0.1, 2 s",
                  "bs_tv", _ref(Sine, amplitude=0.05, frequency=f_hz), d01, t_final=2.0, eps1=3.0)
    smc_label = {"smc": "classical-surface SMC", "smcd": "discontinuous-surface SMC",
                  "tv": "time-varying backstepping (lam_max 35, eps1 0.9)"}
    kind = {"smc": "smc", "smcd": "smcd", "tv": "bs_tv"}
    for fig, refn, dist, rtxt, dtxt, variants in (
        ("4.14", r02, d01, "0.2 m", "0.1", ("smc", "smcd")),
        ("4.15", r02, d01, "0.2 m", "0.1", ("tv", "smc", "smcd")),
        ("4.16", r03, d01, "0.3 m", "0.1", ("tv", "smc", "smcd")),
        ("4.17", r03, _ref(SineDisturbance, amplitude=0.3), "0.3 m", "0.3 sin t", ("tv", "smc", "smcd")),
    ):
        for v in variants:
            _register(f"fig{fig}-{v}", f"{smc_label[v]}, r = {rtxt}, d = {dtxt}", kind[v], refn, dist)

    # Chapters 5 and 6. Where the thesis's observer gain is an oracle (it reads the true
    # state), the plain name reproduces the figure and "-hg" runs the implementable
    # high-gain observer instead. Figures that show the same run twice (behaviour, then
    # errors) get one name each, so every figure number is runnable.
    r01sin = _ref(Sine, amplitude=0.1, frequency=SINE_T)
    refs = {"0.2": (r02, "r = 0.2 m"), "0.3": (r03, "r = 0.3 m"), "sin": (r01sin, "r = 0.1 sin t"),
             "sum": (rsum, "r = 0.05(sin t + sin 2t + sin 3t)")}
    obs_label = {"thesis": "oracle backstepping observer (5.16)", "high_gain": "high-gain observer",
                  "adaptive_thesis": "oracle adaptive observer (6.37)",
                  "adaptive_high_gain": "implementable adaptive high-gain observer"}
    for figs, rk, dist, dtxt in ((("5.2",), "0.2", d01, "0.1"),
                                     (("5.3",), "0.2", _ref(SineDisturbance, amplitude=0.3), "0.3 sin t"),
                                     (("5.4", "5.5"), "sin", d01, "0.1"), (("5.6", "5.7"), "sum", d01, "0.1")):
        for fig in figs:
            for sfx, obs in (("", "thesis"), ("-hg", "high_gain")):
                _register(f"fig{fig}{sfx}", f"constant-gain backstepping on the {obs_label[obs]}, "
                          f"{refs[rk][1]}, d = {dtxt}", "bs_const", refs[rk][0], dist, lam=20.0, observer=obs)
    for figs, rk in ((("6.2", "6.3"), "0.3"), (("6.4", "6.5"), "sin"), (("6.6", "6.7"), "sum")):
        for fig in figs:
            _register(f"fig{fig}", f"robust adaptive backstepping (5.6), {refs[rk][1]}, d = 0.1",
                      "adaptive", refs[rk][0], d01)
    for figs, rk in ((("6.9", "6.10"), "0.3"), (("6.11", "6.12", "6.13"), "sin"), (("6.14", "6.15", "6.16"), "sum")):
        for fig in figs:
            for sfx, obs in (("", "adaptive_thesis"), ("-hg", "adaptive_high_gain")):
                _register(f"fig{fig}{sfx}", f"robust adaptive backstepping on the {obs_label[obs]}, "
                          f"{refs[rk][1]}, d = 0.1", "adaptive", refs[rk][0], d01, observer=obs)
    # Fig. 6.21 (a)-(c) shows the three references of 6.18-6.20 again.
    for fig, rk in (("6.18", "0.3"), ("6.19", "sin"), ("6.20", "sum"), ("6.21a", "0.3"), ("6.21b", "sin"),
                      ("6.21c", "sum")):
        _register(f"fig{fig}", f"adaptive backstepping for nonlinear ground contact (5.7), {refs[rk][1]}, "
                  "d = 0.1", "adaptive_contact", refs[rk][0], d01, contact=True)


_register_thesis_figures()


# ---------------------------------------------------------------- overrides

def _numeric_fields(module) -> list[str]:
    return [f.name for f in dataclasses.fields(module) if not f.metadata.get("static", False)
            and f.name != "key"]


# (lower, lower_inclusive, upper, upper_inclusive); None is unbounded.
_POS = (0.0, False, None, False)
_NONNEG = (0.0, True, None, False)
_REAL = (None, False, None, False)
_RANGES: dict[str, tuple] = {
    "plant.B": _POS, "plant.Vt": _POS, "plant.gamma": _NONNEG, "plant.alpha": _NONNEG,
    "plant.k": _POS, "plant.Ps": _POS, "plant.Pr": _NONNEG, "plant.S": _POS, "plant.b": _NONNEG,
    "plant.kl": _POS, "plant.dkl": _REAL, "plant.db": _REAL, "plant.dmt": _REAL, "plant.mt": _POS, "plant.u_max": _POS, "plant.stroke": _POS,
    "controller.lam": _POS, "controller.lam_max": _POS, "controller.eps1": _POS,
    "controller.ko": _NONNEG, "controller.d_max": _NONNEG, "controller.phi": _NONNEG,
    "controller.phi1": _NONNEG, "controller.phi2": _NONNEG, "controller.lam_s": _POS,
    "controller.W": _NONNEG, "controller.W1": _NONNEG, "controller.W2": _NONNEG,
    "controller.W3": _POS, "controller.eps": (0.0, False, 1.0, False),
    "reference.amplitude": _REAL, "reference.frequency": _NONNEG, "reference.phase": _REAL,
    "reference.f0": _NONNEG, "reference.f1": _NONNEG, "reference.duration": _POS,
    "reference.taper": (0.0, True, 0.5, True),
    "disturbance.amplitude": _REAL, "disturbance.omega": _NONNEG, "disturbance.bandwidth": _POS,
    "disturbance.seed": (0.0, True, None, False),
    "sim.ts": _POS, "sim.t_final": _POS, "sim.ss_fraction": (0.0, False, 1.0, True),
    "sim.settle_band": _POS, "sim.substeps": (1.0, True, 100.0, True),
    "controller.Gamma": _NONNEG, "controller.box": _POS, "controller.g1_bound": _NONNEG,
    "controller.F_max": _NONNEG,
    "observer.L1": _POS, "observer.d_max": _NONNEG, "observer.omega": _POS, "observer.gamma1": _NONNEG,
    "observer.x_n": _POS, "observer.dkl_bound": _NONNEG,
    "sensor.noise_std": _NONNEG, "sensor.seed": (0.0, True, None, False),
    "contact.g1": _NONNEG, "contact.F_max": _NONNEG, "contact.v0": _POS,
}
STRUCTURAL = {"controller.kind": tuple(CONTROLLERS), "disturbance.kind": tuple(DISTURBANCES),
              "observer.kind": tuple(OBSERVERS), "sim.solver": tuple(SOLVERS)}
STRUCTURAL_NUMERIC = ("sim.ts", "sim.t_final", "sim.substeps")
MAX_STEPS = 50_000_000


def _range_text(rng) -> str:
    lo, loi, hi, hii = rng
    parts = []
    if lo is not None:
        parts.append(f"{'>=' if loi else '>'} {lo:g}")
    if hi is not None:
        parts.append(f"{'<=' if hii else '<'} {hi:g}")
    return "a finite number " + " and ".join(parts) if parts else "a finite number"


def _observer_kind(spec: ScenarioSpec, structural: Mapping[str, object]) -> str:
    return str(structural.get("observer.kind", spec.observer))


def _section_keys(section: str, module) -> set[str]:
    return {f"{section}.{n}" for n in _numeric_fields(module)}


def known_keys(spec: ScenarioSpec, controller_kind: str | None = None, disturbance_kind: str | None = None,
               observer_kind: str | None = None):
    """Every key ``--set`` accepts for this scenario (with the given structure)."""
    ctrl = CONTROLLERS[controller_kind or spec.controller]
    dist = spec.disturbance() if disturbance_kind is None else _disturbance(disturbance_kind, 0.1)
    keys = _section_keys("plant", PlantParams()) | _section_keys("controller", ctrl())
    keys |= _section_keys("reference", spec.reference()) | _section_keys("disturbance", dist)
    if isinstance(dist, RandomDisturbance):
        keys.add("disturbance.seed")
    obs = OBSERVERS[observer_kind or spec.observer]
    if obs is not None:
        # disturbance.seed also seeds the sensor noise (set_leaves), as in a sweep's rows.
        keys |= _section_keys("observer", obs()) | {"sensor.noise_std", "sensor.seed", "disturbance.seed"}
    if spec.contact:
        keys |= _section_keys("contact", Contact())
    keys |= {"sim.ts", "sim.t_final", "sim.ss_fraction", "sim.settle_band", "sim.substeps"}
    keys |= set(STRUCTURAL)
    return keys


@functools.cache
def all_keys() -> frozenset[str]:
    """Keys valid for at least one scenario and structure (what a sweep may name).
    Fixed by the registry, so computed once."""
    keys = set(STRUCTURAL) | _section_keys("plant", PlantParams()) | _section_keys("contact", Contact())
    keys |= {"sim.ts", "sim.t_final", "sim.ss_fraction", "sim.settle_band", "sim.substeps",
             "disturbance.seed", "sensor.noise_std", "sensor.seed"}
    for ctrl in CONTROLLERS.values():
        keys |= _section_keys("controller", ctrl())
    for kind in DISTURBANCES:
        keys |= _section_keys("disturbance", _disturbance(kind, 0.1))
    for obs in OBSERVERS.values():
        if obs is not None:
            keys |= _section_keys("observer", obs())
    for spec in REGISTRY.values():
        keys |= _section_keys("reference", spec.reference())
    return frozenset(keys)


def parse_value(key: str, raw):
    """Turn a CLI/TOML value into a float (or a string for structural choices)."""
    if key in STRUCTURAL:
        if raw not in STRUCTURAL[key]:
            raise ConfigError(f"{key}: {raw!r} is not allowed; allowed: {', '.join(STRUCTURAL[key])}")
        return raw
    if key == "plant.u_max" and isinstance(raw, str) and raw.strip().lower() in ("none", "inf"):
        return math.inf
    if isinstance(raw, bool):
        raise ConfigError(f"{key}: {raw!r} is not a number; allowed: {_range_text(_RANGES.get(key, _REAL))}")
    try:
        value = float(raw)
    except (TypeError, ValueError, OverflowError):
        allowed = _range_text(_RANGES.get(key, _REAL))
        if key == "plant.u_max":
            allowed += ", or 'none'"
        raise ConfigError(f"{key}: {raw!r} is not a number; allowed: {allowed}") from None
    return value


# Keys whose values are counts or seeds: integral, within bounds (a seed beyond 2^32 - 1
# would alias another once cast to the PRNG's uint32).
INTEGER_KEYS = {"sim.substeps": (1, 100), "disturbance.seed": (0, 2**32 - 1), "sensor.seed": (0, 2**32 - 1)}


def check_range(key: str, values) -> None:
    """Refuse values outside the key's physical range (scalars or arrays)."""
    if key in STRUCTURAL:
        return
    try:
        v = np.asarray(values, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(f"{key}: {values!r} is not a number; allowed: {_range_text(_RANGES.get(key, _REAL))}") from None
    if key in INTEGER_KEYS:
        lo, hi = INTEGER_KEYS[key]
        bad = ~np.isfinite(v) | (v != np.round(v)) | (v < lo) | (v > hi)
        if np.any(bad):
            raise ConfigError(f"{key}: {v[bad].ravel()[0]:g}; allowed: an integer from {lo} to {hi}")
    rng = _RANGES.get(key, _REAL)
    lo, loi, hi, hii = rng
    finite = np.isfinite(v) | ((key == "plant.u_max") & (v == np.inf))
    ok = finite.copy()
    if lo is not None:
        ok &= (v >= lo) if loi else (v > lo)
    if hi is not None:
        ok &= (v <= hi) if hii else (v < hi)
    if not np.all(ok):
        bad = v[~ok].ravel()[0]
        allowed = _range_text(rng) + (", or 'none'" if key == "plant.u_max" else "")
        raise ConfigError(f"{key}: {bad:g} is out of range; allowed: {allowed}")


def _disturbance(kind: str, amplitude, seed=0):
    if kind == "random":
        return RandomDisturbance(key=jax.random.PRNGKey(int(seed)), amplitude=amplitude)
    return DISTURBANCES[kind](amplitude=amplitude)


def get_spec(name: str) -> ScenarioSpec:
    try:
        return REGISTRY[name]
    except KeyError:
        raise ConfigError(f"unknown scenario {name!r}; allowed: {', '.join(REGISTRY)} (see 'ehss list')") from None


def split_overrides(overrides: Mapping[str, object]):
    """(structural, numeric) parts of an override mapping."""
    structural = {k: v for k, v in overrides.items() if k in STRUCTURAL or k in STRUCTURAL_NUMERIC}
    numeric = {k: v for k, v in overrides.items() if k not in structural}
    return structural, numeric


def validate(name: str, overrides: Mapping[str, object], lenient_controller_keys: bool = False) -> None:
    """Check every key and value against the scenario before any compute."""
    spec = get_spec(name)
    ck = overrides.get("controller.kind", spec.controller)
    dk = overrides.get("disturbance.kind")
    ok = _observer_kind(spec, overrides)
    keys = all_keys() if lenient_controller_keys else known_keys(spec, ck, dk, ok)
    for key, value in overrides.items():
        if key not in keys and key.split(".")[0] in ("observer", "sensor") and ok == "none" and not lenient_controller_keys:
            raise ConfigError(f"{key}: scenario {name} runs no observer; allowed: set observer.kind first "
                              f"({', '.join(k for k in OBSERVERS if k != 'none')})")
        if key not in keys:
            near = sorted(k for k in keys if k.split(".")[0] == key.split(".")[0])
            raise ConfigError(
                f"unknown key {key!r} for scenario {name}; allowed: {', '.join(near) if near else ', '.join(sorted(keys))}"
            )
        if key in STRUCTURAL:
            parse_value(key, value)
        else:
            check_range(key, value)
    ts = float(overrides.get("sim.ts", spec.ts))
    tf = float(overrides.get("sim.t_final", spec.t_final))
    if ts > tf:
        raise ConfigError(f"sim.ts: {ts:g} exceeds sim.t_final = {tf:g}; allowed: 0 < sim.ts <= sim.t_final")
    if round(tf / ts) > MAX_STEPS:
        raise ConfigError(f"sim.t_final/sim.ts: {tf / ts:.3g} sample periods; allowed: at most {MAX_STEPS:g}")
    if abs(tf / ts - round(tf / ts)) > 1e-6 * max(1.0, tf / ts):
        raise ConfigError(f"sim.t_final: {tf:g} s is {tf / ts:.6g} sample periods of {ts:g} s; allowed: a whole "
                          f"number of periods (e.g. {round(tf / ts) * ts:g} s)")
    nominal = PlantParams()
    ps = np.asarray(overrides.get("plant.Ps", float(nominal.Ps)), float)
    pr = np.asarray(overrides.get("plant.Pr", float(nominal.Pr)), float)
    if np.any(ps <= pr):
        raise ConfigError("plant.Ps: must exceed plant.Pr (the supply difference Ps - Pr must be positive)")
    dkl = np.asarray(overrides.get("plant.dkl", 0.0), float)
    kl = np.asarray(overrides.get("plant.kl", float(nominal.kl)), float)
    if np.any(kl + dkl <= 0):
        raise ConfigError("plant.dkl: kl + dkl must be positive (the true stiffness); allowed: dkl > -kl")
    for err, base, what in (("plant.dmt", "plant.mt", "mass"), ("plant.db", "plant.b", "damping")):
        e = np.asarray(overrides.get(err, 0.0), float)
        v = np.asarray(overrides.get(base, float(getattr(nominal, base.split(".")[1]))), float)
        if np.any(v + e <= 0 if what == "mass" else v + e < 0):
            raise ConfigError(f"{err}: {base.split('.')[1]} + {err.split('.')[1]} must be "
                              f"{'positive' if what == 'mass' else 'non-negative'} (the true {what}); "
                              f"allowed: {err.split('.')[1]} {'>' if what == 'mass' else '>='} "
                              f"-{base.split('.')[1]}")


def structure(name: str, structural: Mapping[str, object]) -> Scenario:
    """The scenario with its structure fixed and every leaf at its default."""
    spec = get_spec(name)
    ck = structural.get("controller.kind", spec.controller)
    kwargs = spec.controller_kwargs if ck == spec.controller else {}
    base_dist = spec.disturbance()
    if "disturbance.kind" in structural:
        dist = _disturbance(structural["disturbance.kind"], base_dist.amplitude)
    else:
        dist = base_dist
    # A law's (and an oracle observer's) disturbance bound defaults to the true amplitude.
    ctrl_cls = CONTROLLERS[ck]
    if "d_max" in _numeric_fields(ctrl_cls):
        kwargs = {**kwargs, "d_max": jnp.abs(dist.amplitude)}
    ctrl = ctrl_cls(**kwargs)
    obs_cls = OBSERVERS[_observer_kind(spec, structural)]
    obs = None
    if obs_cls is not None:
        obs = obs_cls(**({"d_max": jnp.abs(dist.amplitude)} if "d_max" in _numeric_fields(obs_cls) else {}))
    ts = float(structural.get("sim.ts", spec.ts))
    tf = float(structural.get("sim.t_final", spec.t_final))
    return Scenario(
        plant=PlantParams(),
        controller=ctrl,
        reference=spec.reference(),
        disturbance=dist,
        sim=SimParams(ts=ts),
        n_steps=int(round(tf / ts)),
        solver=str(structural.get("sim.solver", DEFAULT_SOLVER)),
        substeps=int(structural.get("sim.substeps", 1)),
        observer=obs,
        sensor=None if obs is None else Sensor(),
        contact=Contact() if spec.contact else None,
    )


def _getter(key: str):
    section, param = key.split(".", 1)
    return lambda s: getattr(getattr(s, section), param)


def set_leaves(scn: Scenario, numeric: Mapping[str, object], batch: int | None = None,
               skip_missing: bool = False) -> Scenario:
    """Set numeric leaves; values are scalars, or arrays of length ``batch``.

    ``controller.d_max`` and ``observer.d_max`` follow ``disturbance.amplitude`` (as
    ``|amplitude|``), and ``controller.F_max`` follows ``contact.F_max``, unless set
    themselves. ``disturbance.seed`` becomes the random disturbance's key
    (``PRNGKey(seed)``) and, under output feedback, also seeds the sensor noise
    (``fold_in(PRNGKey(seed), 1)``) unless ``sensor.seed`` is set. With
    ``skip_missing`` a key that this structure lacks is ignored (a paired sweep over
    several laws or observers).
    """
    if batch is not None:
        scn = broadcast(scn, batch)
    values = dict(numeric)
    for follower, leader in (("controller.d_max", "disturbance.amplitude"), ("observer.d_max", "disturbance.amplitude"),
                             ("controller.F_max", "contact.F_max")):
        section, param = follower.split(".")
        if leader in values and follower not in values and hasattr(getattr(scn, section), param):
            values[follower] = np.abs(np.asarray(values[leader], float))

    def keys_from(value, salt=None):
        seeds = jnp.atleast_1d(jnp.asarray(np.asarray(value).astype(np.uint32)))
        keys = jax.vmap(jax.random.PRNGKey)(seeds)
        if salt is not None:
            keys = jax.vmap(lambda k: jax.random.fold_in(k, salt))(keys)
        return keys if batch is not None else keys[0]

    for key, value in values.items():
        if key == "disturbance.seed":
            if isinstance(scn.disturbance, RandomDisturbance):
                scn = eqx.tree_at(lambda s: s.disturbance.key, scn, keys_from(value))
            if scn.sensor is not None and "sensor.seed" not in values:
                scn = eqx.tree_at(lambda s: s.sensor.key, scn, keys_from(value, 1))
            continue
        if key == "sensor.seed":
            if scn.sensor is not None:
                scn = eqx.tree_at(lambda s: s.sensor.key, scn, keys_from(value))
            continue
        section, param = key.split(".", 1)
        if getattr(scn, section) is None or not hasattr(getattr(scn, section), param):
            if skip_missing:
                continue
            raise ConfigError(f"unknown key {key!r}")
        arr = jnp.asarray(value, jnp.float64)
        if batch is not None:
            arr = jnp.broadcast_to(arr, (batch,))
        scn = eqx.tree_at(_getter(key), scn, arr)
    return scn


def build(name: str, overrides: Mapping[str, object] | None = None) -> Scenario:
    """One scenario with validated scalar overrides (``ehss simulate``)."""
    overrides = {k: parse_value(k, v) for k, v in (overrides or {}).items()}
    validate(name, overrides)
    structural, numeric = split_overrides(overrides)
    numeric.pop("sim.t_final", None)
    return set_leaves(structure(name, structural), numeric)


def read_set_file(path: str) -> dict:
    """The ``[set]`` table of a TOML file (a tuner's ``gains.toml``), values unparsed.

    Other tables (``[tuned]``: where the gains came from) are informational."""
    from ._validate import read_toml

    raw, _ = read_toml(path, "--set-file ")
    table = raw.get("set")
    if not isinstance(table, dict) or not table:
        raise ConfigError(f"--set-file {path}: no [set] table of KEY = VALUE; allowed: a file such as an "
                          "'ehss tune' run's gains.toml")
    for key, value in table.items():
        if isinstance(value, (dict, list)):
            raise ConfigError(f"--set-file {path}: set.{key} is a {type(value).__name__}; allowed: a number or a name")
    return dict(table)


def build_batch(name: str, values: Mapping[str, object] | None = None, n: int | None = None) -> Scenario:
    """A batch of ``n`` rollouts of scenario ``name``, with the CLI's rules: each value is a
    scalar (every rollout) or an array of length ``n``, checked against its key's range
    and the cross-field rules (``kl + dkl > 0``, ...), and ``controller.d_max`` follows
    ``disturbance.amplitude`` unless set itself. Structural keys (``controller.kind``,
    ``sim.ts``, ...) must be scalars. Raises :class:`ConfigError` on a bad key or value.

    ``build_batch("fig4.10", {"plant.dkl": np.linspace(-2500, 2500, 64)}, 64)``
    """
    values = dict(values or {})
    if n is None:
        sizes = {np.size(v) for v in values.values() if not isinstance(v, str) and np.ndim(v) > 0}
        n = sizes.pop() if len(sizes) == 1 else 1
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigError(f"n: {n!r}; allowed: a positive integer, the batch size")
    parsed = {}
    for key, v in values.items():
        if key in STRUCTURAL or key in STRUCTURAL_NUMERIC:
            if np.ndim(v) > 0:
                raise ConfigError(f"{key}: an array; allowed: one value (a structural key fixes the compiled program)")
            parsed[key] = parse_value(key, v)
            continue
        if isinstance(v, str):
            parsed[key] = parse_value(key, v)
            continue
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: {v!r} is not a number or an array of numbers") from None
        if a.ndim > 1 or (a.ndim == 1 and a.shape[0] != n):
            raise ConfigError(f"{key}: shape {a.shape}; allowed: a scalar or an array of length n = {n}")
        parsed[key] = a if a.ndim else float(a)
    validate(name, parsed)
    structural, numeric = split_overrides(parsed)
    numeric.pop("sim.t_final", None)
    return set_leaves(structure(name, structural), numeric, batch=n)


def numerical_warnings(scn: Scenario) -> list[str]:
    """Settings that run but mislead, one line each (printed once, never refused):

    - the steady-state window opens before the time-varying gain (4.30) has reached 95 %
      of ``lam_max`` (at ``ln(20) / eps1``), so the "steady-state" error still carries
      the start-up;
    - a pure-sign law (``phi = 0``) at ``Ts >= 1e-4``: its chattering and control effort
      are 10-100 times their converged values (README, convergence in Ts).
    """
    from .controllers import BacksteppingTimeVarying

    out = []
    ts = float(np.max(np.asarray(scn.sim.ts)))
    tf = scn.n_steps * ts
    start = (1.0 - float(np.min(np.asarray(scn.sim.ss_fraction)))) * tf
    c = scn.controller
    if isinstance(c, BacksteppingTimeVarying):
        t95 = math.log(20.0) / float(np.min(np.asarray(c.eps1)))
        if t95 > start:
            out.append(f"the steady-state window opens at {start:g} s, before the time-varying gain reaches 95 % "
                       f"of lam_max ({t95:.3g} s = ln 20 / eps1): its errors include the start-up")
    phis = [np.asarray(getattr(c, f)) for f in ("phi", "phi1", "phi2") if hasattr(c, f)]
    if ts >= 1e-4 - 1e-12 and phis and any(np.any(p == 0) for p in phis):
        out.append(f"Ts = {ts:g} s with a pure-sign law (phi = 0): chattering and control effort are 10-100x "
                   "their converged values (README, convergence in Ts); the tracking errors are not")
    return out
