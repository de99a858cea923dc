"""Tuning configuration: the TOML schema and its validation.

It reuses the sweep schema where it can (``scenario``, ``seed``, ``[set]``,
``[sample."KEY"]`` with the sweep's distributions) and adds ``controller`` (one
law a run), ``n_train``/``n_test``, the ``[tune]`` table, ``[tune.params."KEY"]``
and ``[[tune.objective]]``. Every refusal is a :class:`ConfigError`: one line,
naming the key and what is allowed, before any compute.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os

from .. import _validate as V
from ..metrics import ALL_METRIC_NAMES
from ..scenarios import (
    CONTROLLERS,
    STRUCTURAL,
    STRUCTURAL_NUMERIC,
    ConfigError,
    check_range,
    get_spec,
    known_keys,
    structure,
    validate,
)
from ..sweep.config import _num, _sample_spec, _value, merged_set

TOP_KEYS = ("name", "scenario", "controller", "seed", "set", "set_file", "sample", "n_train", "n_test", "tune",
            "provenance")
TUNE_KEYS = ("steps", "optimizer", "learning_rate", "schedule", "clip", "gradient", "phi_train", "curriculum",
             "checkpoint_every", "baseline", "fd_step", "grad_outlier", "params", "objective")
# optax optimisers that take a learning rate as their first argument.
OPTIMIZERS = ("adam", "adamw", "adabelief", "amsgrad", "lion", "nadam", "radam", "rmsprop", "sgd", "yogi", "lamb")
REDUCES = ("mean", "max", "quantile", "cvar")
BASELINES = ("cmaes", "random", "none")
GRADIENTS = ("forward", "reverse", "auto")
SCHEDULES = ("constant", "cosine")
# Metrics with no useful gradient: settling_time is a last-crossing time (piecewise
# constant in the gains); the divergence flags are masks, not objectives.
NO_GRADIENT = ("settling_time", "diverged", "diverged_time", "diverged_cause", "theta_final")
# Keys a run may tune: the law's and the observer's numbers (gains, bounds, adaptation
# rates, bandwidths). The plant, reference and disturbance are what the gains must hold
# against, not design choices.
TUNABLE_SECTIONS = ("controller", "observer")


@dataclasses.dataclass(frozen=True)
class Param:
    key: str
    low: float
    high: float
    scale: str  # "log" | "linear"
    init: float


@dataclasses.dataclass(frozen=True)
class Term:
    metric: str
    reduce: str
    level: float  # alpha for cvar, q for quantile, unused otherwise
    weight: float

    @property
    def label(self) -> str:
        if self.reduce == "cvar":
            return f"cvar{self.level:g}({self.metric})"
        if self.reduce == "quantile":
            return f"q{self.level:g}({self.metric})"
        return f"{self.reduce}({self.metric})"


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    name: str
    scenario: str
    controller: str
    seed: int
    fixed: dict
    sample: dict
    n_train: int
    n_test: int
    steps: int
    optimizer: str
    learning_rate: float
    schedule: str  # "cosine": decays to 0 over the steps, so the last iterates settle
    clip: float
    gradient: str
    phi_train: dict  # key -> (start, end); empty: train on the deployed law
    curriculum: tuple  # horizons [s], the last the full one; empty: the full horizon throughout
    checkpoint_every: int
    baseline: str
    fd_step: float
    grad_outlier: float  # drop a rollout's gradient above this multiple of the median one's
    params: tuple  # Param, ...
    objective: tuple  # Term, ...
    text: str
    set_file: dict = dataclasses.field(default_factory=dict)  # the values a set file contributed

    @property
    def keys(self) -> list[str]:
        return [p.key for p in self.params]

    def fingerprint(self) -> str:
        """Hash of everything that determines the result."""
        d = dataclasses.asdict(self)
        for k in ("text", "name", "checkpoint_every", "set_file"):
            d.pop(k)
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]

    def t_final(self) -> float:
        return float(self.fixed.get("sim.t_final", get_spec(self.scenario).t_final))

    def horizon_at(self, step: int) -> float:
        """The curriculum's horizon [s] at a step: equal shares of the steps per horizon."""
        if not self.curriculum:
            return self.t_final()
        i = min(step * len(self.curriculum) // self.steps, len(self.curriculum) - 1)
        return self.curriculum[i]

    def phi_at(self, step: int) -> dict:
        """The training boundary layers at a step: geometric from start to end."""
        frac = step / max(self.steps - 1, 1)
        return {k: s * (e / s) ** frac for k, (s, e) in self.phi_train.items()}


def _int(key, v, low=1):
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise ConfigError(f"{key}: {v!r}; allowed: an integer >= {low}")
    return v


def _choice(key, v, allowed):
    if not isinstance(v, str) or v not in allowed:
        raise ConfigError(f"{key}: {v!r} is unknown; allowed: {', '.join(allowed)}")
    return v


def load(path: str, set_file: str | None = None) -> TuneConfig:
    raw, text = V.read_toml(path)
    return parse(raw, text, os.path.splitext(os.path.basename(path))[0], os.path.dirname(os.path.abspath(path)),
                 set_file)


def parse(raw: dict, text: str = "", default_name: str = "tune", base_dir: str = ".",
          set_file: str | None = None) -> TuneConfig:
    unknown = set(raw) - set(TOP_KEYS)
    if unknown:
        raise ConfigError(f"unknown top-level key {sorted(unknown)[0]!r}; allowed: {', '.join(TOP_KEYS)}")
    if "scenario" not in raw:
        raise ConfigError("scenario: missing; name a registered scenario (see 'ehss list')")
    if not isinstance(raw["scenario"], str):
        raise ConfigError(f"scenario: {raw['scenario']!r}; allowed: a scenario name (see 'ehss list')")
    spec = get_spec(raw["scenario"])
    controller = raw.get("controller", spec.controller)
    if not isinstance(controller, str):
        raise ConfigError(f"controller: {controller!r}; allowed: {', '.join(CONTROLLERS)}")
    _choice("controller", controller, tuple(CONTROLLERS))
    seed = V.seed("seed", raw.get("seed", 0))
    name = V.name("name", raw["name"]) if "name" in raw else default_name
    for sec in ("set", "sample", "tune"):
        V.table(sec, raw.get(sec, {}))
    n_train = _int("n_train", raw.get("n_train", 32))
    n_test = _int("n_test", raw.get("n_test", 64))

    setv, from_file = merged_set(raw, base_dir, set_file)
    fixed = {}
    for key, v in setv.items():
        if key == "controller.kind":
            raise ConfigError("set.controller.kind: name the law with the top-level 'controller' key")
        fixed[key] = _value(key, v)
        if key not in STRUCTURAL:
            check_range(key, fixed[key])
    sample = {}
    for key, s in (raw.get("sample") or {}).items():
        if key in STRUCTURAL or key in STRUCTURAL_NUMERIC:
            raise ConfigError(f"sample.{key}: a tuning run has one structure; allowed: fix it under [set]")
        sample[key] = _sample_spec(key, s)
        if sample[key]["dist"] == "choice":
            check_range(key, sample[key]["values"])
    explicit = raw.get("set") or {}
    overlap = set(explicit) & set(sample)
    if overlap:
        raise ConfigError(f"set.{sorted(overlap)[0]}: also sampled; a key is either fixed or sampled")
    fixed = {k: v for k, v in fixed.items() if k not in sample}  # a sampled key wins over a set file

    tune = raw.get("tune")
    if not isinstance(tune, dict):
        raise ConfigError("tune: missing; add a [tune] table with steps, optimizer, learning_rate and "
                          "[tune.params.\"KEY\"] entries")
    bad = set(tune) - set(TUNE_KEYS)
    if bad:
        raise ConfigError(f"tune.{sorted(bad)[0]}: unknown key; allowed: {', '.join(TUNE_KEYS)}")
    steps = _int("tune.steps", tune.get("steps", 50))
    optimizer = _choice("tune.optimizer", tune.get("optimizer", "adam"), OPTIMIZERS)
    lr = _num("tune.learning_rate", tune.get("learning_rate", 0.05))
    if lr <= 0:
        raise ConfigError(f"tune.learning_rate: {lr:g}; allowed: > 0 (in units of the normalised box)")
    schedule = _choice("tune.schedule", tune.get("schedule", "cosine"), SCHEDULES)
    clip = _num("tune.clip", tune.get("clip", 1.0))
    if clip <= 0:
        raise ConfigError(f"tune.clip: {clip:g}; allowed: > 0 (largest gradient norm)")
    gradient = _choice("tune.gradient", tune.get("gradient", "auto"), GRADIENTS)
    baseline = _choice("tune.baseline", tune.get("baseline", "cmaes"), BASELINES)
    ckpt = _int("tune.checkpoint_every", tune.get("checkpoint_every", 5))
    fd_step = _num("tune.fd_step", tune.get("fd_step", 1e-3))
    if not 0 < fd_step < 0.5:
        raise ConfigError(f"tune.fd_step: {fd_step:g}; allowed: 0 < fd_step < 0.5 (of the normalised box)")
    outlier = _num("tune.grad_outlier", tune.get("grad_outlier", 100.0))
    if outlier < 1:
        raise ConfigError(f"tune.grad_outlier: {outlier:g}; allowed: >= 1 (a multiple of the median rollout's "
                          "gradient norm)")

    # The structure this run builds: fixed structural keys plus the law.
    struct = {k: v for k, v in fixed.items() if k in STRUCTURAL or k in STRUCTURAL_NUMERIC}
    struct["controller.kind"] = controller
    known = known_keys(spec, controller, struct.get("disturbance.kind"), struct.get("observer.kind"))
    for key in list(fixed) + list(sample):
        if key not in known:
            where = "sample" if key in sample else "set"
            raise ConfigError(f"{where}.{key}: not a key of scenario {spec.name} with controller {controller}; "
                              f"allowed: any 'ehss simulate --set' key of that structure")
    probe = dict(fixed, **{"controller.kind": controller})
    for key, s in sample.items():
        probe[key] = s["values"][0] if s["dist"] == "choice" else s.get("low", s.get("mean"))
    validate(spec.name, probe)
    scn = structure(spec.name, struct)

    params_raw = tune.get("params")
    if not isinstance(params_raw, dict) or not params_raw:
        raise ConfigError("tune.params: missing; add at least one [tune.params.\"KEY\"] table with low and high")
    params = []
    for key, p in params_raw.items():
        section = key.split(".")[0]
        if key not in known or key in STRUCTURAL or key in STRUCTURAL_NUMERIC or section not in TUNABLE_SECTIONS:
            tunable = sorted(k for k in known if k.split(".")[0] in TUNABLE_SECTIONS and k not in STRUCTURAL
                             and k != "sensor.seed")
            raise ConfigError(f"tune.params.{key}: not a numeric gain of {controller} on {spec.name}; "
                              f"allowed: {', '.join(tunable)}")
        if key in sample or key in explicit:
            raise ConfigError(f"tune.params.{key}: also under [set] or [sample]; a key is tuned, fixed or sampled")
        if not isinstance(p, dict):
            raise ConfigError(f"tune.params.{key}: expected a table {{low = ..., high = ...}}")
        extra = set(p) - {"low", "high", "scale", "init"}
        if extra:
            raise ConfigError(f"tune.params.{key}.{sorted(extra)[0]}: unknown; allowed: low, high, scale, init")
        if "low" not in p or "high" not in p:
            raise ConfigError(f"tune.params.{key}: needs low and high")
        low, high = _num(f"tune.params.{key}.low", p["low"]), _num(f"tune.params.{key}.high", p["high"])
        if not low < high:
            raise ConfigError(f"tune.params.{key}: low must be below high (got {low:g}, {high:g})")
        scale = _choice(f"tune.params.{key}.scale", p.get("scale", "log"), ("log", "linear"))
        if scale == "log" and low <= 0:
            raise ConfigError(f"tune.params.{key}.low: {low:g}; allowed: > 0 on a log scale (or scale = \"linear\")")
        check_range(key, [low, high])
        from ..scenarios import _getter

        default = fixed.get(key, float(_getter(key)(scn)))
        init = _num(f"tune.params.{key}.init", p.get("init", default))
        if not low <= init <= high:
            raise ConfigError(f"tune.params.{key}.init: {init:g} lies outside [{low:g}, {high:g}]; allowed: "
                              "an init within the bounds (the default is the scenario's value)")
        fixed.pop(key, None)  # a set file's value for a tuned key is its init only
        params.append(Param(key, low, high, scale, init))

    phi_train = {}
    pt = tune.get("phi_train")
    if pt is not None:
        items = pt.items() if isinstance(pt, dict) else [("controller.phi", pt)]
        for key, v in items:
            label = "tune.phi_train" + (f".{key}" if isinstance(pt, dict) else "")
            if not isinstance(v, list) or len(v) != 2:
                raise ConfigError(f"{label}: {v!r}; allowed: [start, end], boundary layers > 0")
            s, e = _num(label, v[0]), _num(label, v[1])
            if s <= 0 or e <= 0:
                raise ConfigError(f"{label}: [{s:g}, {e:g}]; allowed: [start, end], boundary layers > 0")
            if key not in known or not key.split(".")[-1].startswith("phi"):
                phis = sorted(k for k in known if k.split(".")[-1].startswith("phi"))
                raise ConfigError(f"{label}: {key} is not a boundary layer of {controller}; allowed: "
                                  f"{', '.join(phis)}")
            if key in (p.key for p in params):
                raise ConfigError(f"{label}: {key} is also tuned; a boundary layer is tuned or continued")
            phi_train[key] = (s, e)

    curriculum = tune.get("curriculum", [])
    if not isinstance(curriculum, list):
        raise ConfigError("tune.curriculum: expected a list of horizons [s] ending at sim.t_final")
    curriculum = tuple(_num("tune.curriculum", h) for h in curriculum)
    ts = float(fixed.get("sim.ts", spec.ts))
    tf = float(fixed.get("sim.t_final", spec.t_final))
    if curriculum:
        if any(h < ts for h in curriculum) or list(curriculum) != sorted(curriculum) or \
                not math.isclose(curriculum[-1], tf):
            raise ConfigError(f"tune.curriculum: {list(curriculum)}; allowed: increasing horizons >= sim.ts "
                              f"ending at sim.t_final = {tf:g}")

    obj_raw = tune.get("objective")
    if not isinstance(obj_raw, list) or not obj_raw:
        raise ConfigError("tune.objective: missing; add [[tune.objective]] terms with metric, reduce and weight")
    from ..closed_loop import metric_names

    measured = set(metric_names(scn))
    allowed = [m for m in ALL_METRIC_NAMES if m in measured and m not in NO_GRADIENT]
    terms = []
    for i, t in enumerate(obj_raw):
        label = f"tune.objective[{i}]"
        if not isinstance(t, dict):
            raise ConfigError(f"{label}: expected a table with metric, reduce and weight")
        extra = set(t) - {"metric", "reduce", "alpha", "q", "weight"}
        if extra:
            raise ConfigError(f"{label}.{sorted(extra)[0]}: unknown; allowed: metric, reduce, alpha, q, weight")
        metric = t.get("metric")
        if metric not in allowed:
            why = " has no gradient" if metric in NO_GRADIENT else " is unknown or not measured here"
            raise ConfigError(f"{label}.metric: {metric!r}{why}; allowed: {', '.join(allowed)}")
        red = _choice(f"{label}.reduce", t.get("reduce", "mean"), REDUCES)
        level = 0.0
        if red == "cvar":
            level = _num(f"{label}.alpha", t.get("alpha", 0.1))
            if not 0 < level <= 1:
                raise ConfigError(f"{label}.alpha: {level:g}; allowed: 0 < alpha <= 1 (the worst fraction)")
        elif red == "quantile":
            level = _num(f"{label}.q", t.get("q", 0.95))
            if not 0 <= level <= 1:
                raise ConfigError(f"{label}.q: {level:g}; allowed: 0 <= q <= 1")
        for other in ("alpha", "q"):
            if other in t and not (red == "cvar" and other == "alpha" or red == "quantile" and other == "q"):
                raise ConfigError(f"{label}.{other}: only for reduce = "
                                  f"\"{'cvar' if other == 'alpha' else 'quantile'}\"")
        w = _num(f"{label}.weight", t.get("weight", 1.0))
        if w <= 0:
            raise ConfigError(f"{label}.weight: {w:g}; allowed: > 0 (the tuner minimises)")
        terms.append(Term(metric, red, level, w))

    V.sizes(n_train + n_test, 1, (n_train + n_test) * steps, 0)
    return TuneConfig(name, spec.name, controller, seed, fixed, sample, n_train,
                      n_test, steps, optimizer, lr, schedule, clip, gradient, phi_train, curriculum, ckpt, baseline, fd_step,
                      outlier, tuple(params), tuple(terms), text, dict(from_file))
