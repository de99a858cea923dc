"""Sweep configuration: TOML schema, validation and the deterministic plan.

Every refusal raises :class:`~ehss_jax.scenarios.ConfigError` with one line
naming the key and what is allowed, before any compute.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os

from ..closed_loop import metric_names
from .. import _validate as V
from ..metrics import ALL_METRIC_NAMES
from ..scenarios import (
    CONTROLLERS,
    STRUCTURAL,
    STRUCTURAL_NUMERIC,
    ConfigError,
    all_keys,
    check_range,
    get_spec,
    known_keys,
    parse_value,
    read_set_file,
    structure,
    validate,
)

DISTRIBUTIONS = ("uniform", "normal", "loguniform", "choice")
AGGREGATES = ("mean", "median", "max", "cvar")
TOP_KEYS = ("name", "scenario", "controllers", "n_samples", "seed", "tolerance", "quantiles", "metric", "metrics",
            "aggregate",
            "chunk_size", "set", "set_file", "sample", "grid", "provenance")
_DIST_FIELDS = {
    "uniform": ({"low", "high"}, set()),
    "normal": ({"mean", "std"}, {"low", "high"}),
    "loguniform": ({"low", "high"}, set()),
    "choice": ({"values"}, set()),
}


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    name: str
    scenario: str
    controllers: tuple[str, ...]
    n_samples: int
    seed: int
    tolerance: float
    quantiles: tuple[float, ...]
    metric: str
    chunk_size: int
    fixed: dict
    sample: dict
    grid: dict
    text: str
    set_file: dict = dataclasses.field(default_factory=dict)  # the values a set file contributed
    metrics: tuple = ()  # the summary's tables (default: the one ``metric``)
    aggregate: str = "mean"  # what a heatmap cell shows: mean, median, max or cvar (worst 10 %)

    @property
    def table_metrics(self) -> tuple:
        return self.metrics or (self.metric,)

    @property
    def swept_keys(self) -> list[str]:
        return list(self.grid) + [k for k in self.sample if k not in self.grid]

    def fingerprint(self) -> str:
        """Hash of everything that determines the results (not the chunk size)."""
        d = dataclasses.asdict(self)
        for k in ("text", "name", "chunk_size", "set_file", "metrics", "aggregate"):
            d.pop(k)
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _num(key, v, what="a number"):
    try:
        ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
    except OverflowError:
        ok = False
    if not ok:
        raise ConfigError(f"{key}: {v!r} is not {what}")
    return float(v)


def _sample_spec(key, spec):
    if not isinstance(spec, dict):
        raise ConfigError(f"sample.{key}: expected a table such as {{dist = \"uniform\", low = 0, high = 1}}")
    dist = spec.get("dist")
    if dist not in DISTRIBUTIONS:
        raise ConfigError(f"sample.{key}.dist: {dist!r} is unknown; allowed: {', '.join(DISTRIBUTIONS)}")
    need, opt = _DIST_FIELDS[dist]
    extra = set(spec) - need - opt - {"dist"}
    if extra:
        raise ConfigError(f"sample.{key}: unknown field {sorted(extra)[0]!r} for {dist}; allowed: "
                          f"{', '.join(sorted(need | opt))}")
    missing = need - set(spec)
    if missing:
        raise ConfigError(f"sample.{key}: {dist} needs {', '.join(sorted(missing))}")
    out = {"dist": dist}
    if dist == "choice":
        vals = spec["values"]
        if not isinstance(vals, list) or not vals:
            raise ConfigError(f"sample.{key}.values: expected a non-empty list")
        out["values"] = [_value(key, v) for v in vals]
        return out
    for f in need | opt:
        if f in spec:
            out[f] = _num(f"sample.{key}.{f}", spec[f])
    if dist in ("uniform", "loguniform") and not out["low"] < out["high"]:
        raise ConfigError(f"sample.{key}: low must be below high (got {out['low']:g}, {out['high']:g})")
    if dist == "loguniform" and out["low"] <= 0:
        raise ConfigError(f"sample.{key}.low: {out['low']:g}; allowed: > 0 for loguniform")
    if dist == "normal":
        if out["std"] <= 0:
            raise ConfigError(f"sample.{key}.std: {out['std']:g}; allowed: > 0")
        if "low" in out and "high" in out and not out["low"] < out["high"]:
            raise ConfigError(f"sample.{key}: low must be below high")
    if key in STRUCTURAL or key in STRUCTURAL_NUMERIC:
        raise ConfigError(f"sample.{key}: a structural key can only be swept by grid or choice")
    # Support bounds must be physical too.
    for f in ("low", "high"):
        if f in out:
            check_range(key, out[f])
    return out


def _value(key, v):
    if isinstance(v, (list, dict)):
        raise ConfigError(f"{key}: a {type(v).__name__}; allowed: one value")
    if key in STRUCTURAL:
        return parse_value(key, v)
    if isinstance(v, str):
        return parse_value(key, v)
    return _num(key, v)


def merged_set(raw: dict, base_dir: str, set_file: str | None) -> tuple[dict, dict]:
    """(``[set]`` over a set file's values, the set file's values): explicit keys win.

    ``set_file`` in the config is relative to the config's folder; ``--set-file`` to
    the working folder. A run's own ``config.toml`` carries the values it used in
    ``[provenance.set_file]``, so that a resume needs no file."""
    explicit = raw.get("set") or {}
    if not isinstance(explicit, dict):
        raise ConfigError("set: expected a table of KEY = VALUE")
    prov = (raw.get("provenance") or {}).get("set_file")
    if isinstance(prov, dict):
        return {**prov, **explicit}, dict(prov)
    paths = []
    if raw.get("set_file") is not None:
        p = raw["set_file"]
        if not isinstance(p, str):
            raise ConfigError(f"set_file: {p!r}; allowed: a path to a TOML file with a [set] table")
        paths.append(p if os.path.isabs(p) else os.path.join(base_dir, p))
    if set_file:
        paths.append(set_file)
    from_file = {}
    for p in paths:
        from_file.update(read_set_file(p))
    return {**from_file, **explicit}, from_file


def load(path: str, set_file: str | None = None) -> SweepConfig:
    raw, text = V.read_toml(path)
    return parse(raw, text, os.path.splitext(os.path.basename(path))[0], os.path.dirname(os.path.abspath(path)),
                 set_file)


def parse(raw: dict, text: str = "", default_name: str = "sweep", base_dir: str = ".",
          set_file: str | None = None) -> SweepConfig:
    setv, from_file = merged_set(raw, base_dir, set_file)
    raw = {k: v for k, v in raw.items() if k not in ("provenance", "set_file")}  # provenance: informational
    unknown = set(raw) - set(TOP_KEYS)
    if unknown:
        raise ConfigError(f"unknown top-level key {sorted(unknown)[0]!r}; allowed: {', '.join(TOP_KEYS)}")
    if "scenario" not in raw:
        raise ConfigError("scenario: missing; name a registered scenario (see 'ehss list')")
    scenario = raw["scenario"]
    if not isinstance(scenario, str):
        raise ConfigError(f"scenario: {scenario!r}; allowed: a scenario name (see 'ehss list')")
    spec = get_spec(scenario)
    for sec in ("set", "grid", "sample"):
        V.table(sec, raw.get(sec))
    controllers = V.laws("controllers", raw.get("controllers", [spec.controller]), tuple(CONTROLLERS))
    n = raw.get("n_samples", 1)
    if isinstance(n, bool) or not isinstance(n, int) or n <= 0:
        raise ConfigError(f"n_samples: {n!r}; allowed: a positive integer")
    V.sizes(n, 1, 0, 0)
    seed = V.seed("seed", raw.get("seed", 0))
    name = V.name("name", raw.get("name", default_name)) if "name" in raw else default_name
    tol = _num("tolerance", raw.get("tolerance", 0.005))
    if tol <= 0:
        raise ConfigError(f"tolerance: {tol:g}; allowed: > 0 (metres, on max_abs_error_ss)")
    qs = raw.get("quantiles", [0.05, 0.5, 0.95])
    if not isinstance(qs, list) or not qs or len(qs) > 20:
        raise ConfigError("quantiles: expected a non-empty list of numbers in [0, 1]")
    qs = tuple(_num("quantiles", q) for q in qs)
    if any(not 0 <= q <= 1 for q in qs):
        raise ConfigError("quantiles: every quantile must lie in [0, 1]")
    metric = raw.get("metric", "rms_error")
    if not isinstance(metric, str):
        raise ConfigError(f"metric: {metric!r}; allowed: a metric name")
    allowed_metrics = [m for m in ALL_METRIC_NAMES if m not in ("diverged", "diverged_time", "diverged_cause", "theta_final")]
    if metric not in allowed_metrics:
        raise ConfigError(f"metric: {metric!r}; allowed: {', '.join(allowed_metrics)}")
    metrics = raw.get("metrics", [])
    if not isinstance(metrics, list) or not all(isinstance(x, str) for x in metrics):
        raise ConfigError("metrics: expected a list of metric names, e.g. [\"max_abs_error_ss\", \"chattering\"]")
    for x in metrics:
        if x not in allowed_metrics:
            raise ConfigError(f"metrics: {x!r}; allowed: {', '.join(allowed_metrics)}")
    aggregate = raw.get("aggregate", "mean")
    if not isinstance(aggregate, str) or aggregate not in AGGREGATES:
        raise ConfigError(f"aggregate: {aggregate!r}; allowed: {', '.join(AGGREGATES)}")
    chunk = raw.get("chunk_size", 256)
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk <= 0:
        raise ConfigError(f"chunk_size: {chunk!r}; allowed: a positive integer")
    V.sizes(0, 1, 0, chunk)

    known = all_keys()

    def check_key(section, key):
        if key not in known:
            raise ConfigError(f"{section}.{key}: unknown key; allowed: any 'ehss simulate --set' key, e.g. "
                              "plant.dkl, disturbance.amplitude, controller.lam_max, reference.frequency, "
                              "plant.u_max, sim.ts")
        if key == "controller.kind":
            raise ConfigError(f"{section}.controller.kind: list the laws under 'controllers' instead")

    fixed = {}
    explicit = raw.get("set") or {}
    for key, v in setv.items():
        if key not in explicit and (key in (raw.get("grid") or {}) or key in (raw.get("sample") or {})):
            continue  # a swept key wins over a set file's value
        check_key("set", key)
        fixed[key] = _value(key, v)
        if key not in STRUCTURAL:
            check_range(key, fixed[key])
    grid = {}
    n_points = 1
    for key, vals in (raw.get("grid") or {}).items():
        check_key("grid", key)
        if key in ("disturbance.seed", "sensor.seed"):
            raise ConfigError(f"grid.{key}: drawn per sample from the seed, so a grid over it would be "
                              "overwritten; allowed: vary the top-level seed instead")
        if not isinstance(vals, list) or not vals:
            raise ConfigError(f"grid.{key}: expected a non-empty list of values")
        n_points *= len(vals)
        V.sizes(0, n_points, 0, 0)
        grid[key] = [_value(key, v) for v in vals]
        if key not in STRUCTURAL:
            check_range(key, grid[key])
    sample = {}
    for key, s in (raw.get("sample") or {}).items():
        check_key("sample", key)
        if key in ("disturbance.seed", "sensor.seed"):
            raise ConfigError(f"sample.{key}: drawn per sample from the seed already; allowed: vary the seed")
        if key in grid:
            raise ConfigError(f"sample.{key}: already swept by grid.{key}; use one of them")
        sample[key] = _sample_spec(key, s)
        if sample[key]["dist"] == "choice" and key not in STRUCTURAL:
            check_range(key, sample[key]["values"])
    overlap = set(fixed) & (set(grid) | set(sample))
    if overlap:
        raise ConfigError(f"set.{sorted(overlap)[0]}: also swept; a key is either fixed or swept")
    V.sizes(n, n_points, n * n_points * len(controllers), chunk)
    cfg = SweepConfig(name, str(scenario), tuple(controllers), n, seed, tol, qs,
                      metric, chunk, fixed, sample, grid, text, dict(from_file), tuple(dict.fromkeys(metrics)),
                      aggregate)
    # Validate every structure the plan will build (ts vs t_final, key sets per law). A key or
    # metric that only some structures have (an observer's, in a grid over observer.kind) is
    # fine; one that no structure has would be silently ignored, so it is refused.
    spec = get_spec(cfg.scenario)
    struct_choices = [{k: v} for k, s in sample.items() if k in STRUCTURAL for v in s["values"]] or [{}]
    have_keys, measured, seen = set(), set(), set()
    for point in grid_points(cfg):
        for c in controllers:
            for choice in struct_choices:
                probe = {**fixed, **point, "controller.kind": c}
                for key, s in sample.items():
                    probe[key] = s["values"][0] if s["dist"] == "choice" else s.get("low", s.get("mean"))
                probe.update(choice)
                validate(cfg.scenario, {k: v for k, v in probe.items() if k in known}, lenient_controller_keys=True)
                st = {k: v for k, v in probe.items() if k in STRUCTURAL}
                # Keys and metrics depend on the structure only; a numeric grid repeats it.
                if tuple(sorted(st.items())) not in seen:
                    seen.add(tuple(sorted(st.items())))
                    have_keys |= known_keys(spec, c, st.get("disturbance.kind"), st.get("observer.kind"))
                    measured |= set(metric_names(structure(cfg.scenario, st)))
    for key in list(fixed) + list(grid) + list(sample):
        if key.split(".")[0] in ("observer", "sensor", "contact") and key not in have_keys:
            raise ConfigError(f"{key}: no rollout of scenario {cfg.scenario} has it (no observer or contact "
                              "model there); allowed: set or grid observer.kind first, or pick a scenario that has it")
    for label, m in [("metric", metric)] + [("metrics", x) for x in metrics]:
        if m not in measured:
            raise ConfigError(f"{label}: {m!r} is not measured by any rollout of scenario {cfg.scenario}; "
                              f"allowed there: {', '.join(x for x in allowed_metrics if x in measured)}")
    return cfg


def grid_points(cfg: SweepConfig) -> list[dict]:
    keys = list(cfg.grid)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(cfg.grid[k] for k in keys))]
