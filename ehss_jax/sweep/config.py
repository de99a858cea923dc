"""Sweep configuration: TOML schema, validation and the deterministic plan.

Every refusal raises :class:`~ehss_jax.scenarios.ConfigError` with one line
naming the key and what is allowed, before any compute.
"""

from __future__ import annotations

import dataclasses
import itertools

from .. import runspec as R
from .._validate import laws, sizes
from ..checks import SATURATED_SHARE, saturation_share
from ..closed_loop import metric_names
from ..errors import ConfigError
from ..metrics import ALL_METRIC_NAMES
from ..scenarios import (
    CONTROLLERS,
    STRUCTURAL,
    all_keys,
    check_range,
    get_spec,
    known_keys,
    structure,
    validate,
)

AGGREGATES = ("mean", "median", "max", "cvar")
# Metrics a summary table, plot or comparison may name (not the divergence flags).
TABLE_METRICS = tuple(m for m in ALL_METRIC_NAMES
                      if m not in ("diverged", "diverged_time", "diverged_cause", "theta_final"))
# The sweep config's fields, (meaning, default): the parser's allowed keys and the reference's rows.
TOP_KEYS = R.fields(
    "name", "scenario",
    controllers=("laws compared on the same draws (paired): bs_const, bs_tv, smc, smcd, adaptive, adaptive_contact",
                 "the scenario's law"),
    n_samples=("Monte Carlo draws per grid point (the same draws at every point), at most 1e7", "1"),
    seed=R.SHARED,
    tolerance=("success threshold [m] on max_abs_error_ss (and not diverged), > 0", "0.005"),
    quantiles=("quantiles the summary reports, 1 to 20 numbers in [0, 1]", "[0.05, 0.5, 0.95]"),
    metric=("metric of the plots, the worst case and the paired comparison", "max_abs_error_ss"),
    metrics=("metrics that get a summary table each", "[metric]"),
    aggregate=("a heatmap cell: mean, median, max or cvar (worst 10 %); max and cvar count a divergence as the worst",
               "mean"),
    saturated_share=("flag a group whose median saturation_fraction exceeds it, in [0, 1]", "0.05"),
    chunk_size=("rollouts per compiled call, at most 65536", "256"),
    set=R.SHARED, set_file=R.SHARED, sample=R.SHARED,
    grid=("table of KEY = [values]: the cartesian product, any `--set` key (structural ones too) or `hardware` "
          "(profiles compared on the same draws), at most 1e5 points", "{}"),
    hardware=R.SHARED, provenance=R.SHARED)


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
    saturated_share: float = SATURATED_SHARE  # a group above this median saturation is flagged
    hardware: str = "ideal"  # the top-level profile, its keys in ``fixed`` (ehss_jax.hardware)

    @property
    def table_metrics(self) -> tuple:
        return self.metrics or (self.metric,)

    @property
    def swept_keys(self) -> list[str]:
        return list(self.grid) + [k for k in self.sample if k not in self.grid]

    def fingerprint(self) -> str:
        """Hash of everything that determines the results (not the chunk size)."""
        return R.fingerprint(self, ("text", "name", "chunk_size", "set_file", "metrics", "aggregate",
                                     "saturated_share", "hardware"))


def load(path: str, set_file: str | None = None, hardware: str | None = None) -> SweepConfig:
    """A sweep config; ``hardware`` (``--hardware``) names a profile the config's own key must
    agree with (:func:`ehss_jax.runspec.with_hardware`)."""
    raw, text, name, base = R.read_config(path)
    raw, text = R.with_hardware(raw, text, hardware)
    return parse(raw, text, name, base, set_file)


def parse(raw: dict, text: str = "", default_name: str = "sweep", base_dir: str = ".",
          set_file: str | None = None) -> SweepConfig:
    setv, from_file = R.merged_set(raw, base_dir, set_file)
    raw = {k: v for k, v in raw.items() if k not in ("provenance", "set_file")}  # provenance: informational
    R.check_top_keys(raw, TOP_KEYS)
    spec = get_spec(R.scenario_name(raw))
    R.tables(raw, ("set", "grid", "sample"))
    controllers = laws("controllers", raw.get("controllers", [spec.controller]), tuple(CONTROLLERS))
    n = raw.get("n_samples", 1)
    if isinstance(n, bool) or not isinstance(n, int) or n <= 0:
        raise ConfigError(f"n_samples: {n!r}; allowed: a positive integer")
    sizes(n, 1, 0, 0)
    head = R.header(raw, default_name)
    tol, qs, metric, metrics, aggregate = _summary_options(raw)
    chunk = raw.get("chunk_size", 256)
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk <= 0:
        raise ConfigError(f"chunk_size: {chunk!r}; allowed: a positive integer")
    sizes(0, 1, 0, chunk)
    fixed, grid, sample, n_points = _swept_and_fixed(raw, setv)
    sizes(n, n_points, n * n_points * len(controllers), chunk)
    cfg = SweepConfig(head.name, head.scenario, tuple(controllers), n, head.seed, tol, qs,
                      metric, chunk, fixed, sample, grid, text, dict(from_file), tuple(dict.fromkeys(metrics)),
                      aggregate, saturation_share(raw.get("saturated_share", SATURATED_SHARE)),
                      raw.get("hardware", "ideal"))
    _check_structures(cfg)
    return cfg


def _summary_options(raw: dict) -> tuple:
    """``(tolerance, quantiles, metric, metrics, aggregate)``: what the summary reports."""
    tol = R.number("tolerance", raw.get("tolerance", 0.005))
    if tol <= 0:
        raise ConfigError(f"tolerance: {tol:g}; allowed: > 0 (metres, on max_abs_error_ss)")
    qs = raw.get("quantiles", [0.05, 0.5, 0.95])
    if not isinstance(qs, list) or not qs or len(qs) > 20:
        raise ConfigError("quantiles: expected a non-empty list of numbers in [0, 1]")
    qs = tuple(R.number("quantiles", q) for q in qs)
    if any(not 0 <= q <= 1 for q in qs):
        raise ConfigError("quantiles: every quantile must lie in [0, 1]")
    # The default is the metric that success is judged on, so that an unset metric means one
    # metric everywhere in a summary (the worst case, the paired line, the plots and success).
    metric = raw.get("metric", "max_abs_error_ss")
    if not isinstance(metric, str):
        raise ConfigError(f"metric: {metric!r}; allowed: a metric name")
    if metric not in TABLE_METRICS:
        raise ConfigError(f"metric: {metric!r}; allowed: {', '.join(TABLE_METRICS)}")
    metrics = raw.get("metrics", [])
    if not isinstance(metrics, list) or not all(isinstance(x, str) for x in metrics):
        raise ConfigError("metrics: expected a list of metric names, e.g. [\"max_abs_error_ss\", \"chattering\"]")
    for x in metrics:
        if x not in TABLE_METRICS:
            raise ConfigError(f"metrics: {x!r}; allowed: {', '.join(TABLE_METRICS)}")
    aggregate = raw.get("aggregate", "mean")
    if not isinstance(aggregate, str) or aggregate not in AGGREGATES:
        raise ConfigError(f"aggregate: {aggregate!r}; allowed: {', '.join(AGGREGATES)}")
    return tol, qs, metric, metrics, aggregate


def _check_key(section, key):
    if key == "hardware":
        raise ConfigError(f"{section}.hardware: names a profile, not a --set key; allowed: the top-level hardware key, "
                          "or grid.hardware = [\"ideal\", \"typical\"] to compare profiles on the same draws")
    if key not in all_keys():
        raise ConfigError(f"{section}.{key}: unknown key; allowed: any 'ehss simulate --set' key, e.g. "
                          "plant.dkl, disturbance.amplitude, controller.lam_max, reference.frequency, "
                          "plant.u_max, sim.ts")
    if key == "controller.kind":
        raise ConfigError(f"{section}.controller.kind: list the laws under 'controllers' instead")


def _swept_and_fixed(raw: dict, setv: dict) -> tuple:
    """``(fixed, grid, sample, grid points)``: the ``[set]`` values, the grid and the
    distributions, each key checked; a key is fixed or swept, never both."""
    fixed = {}
    explicit = raw.get("set") or {}
    for key, v in setv.items():
        if key not in explicit and (key in (raw.get("grid") or {}) or key in (raw.get("sample") or {})):
            continue  # a swept key wins over a set file's value
        _check_key("set", key)
        fixed[key] = R.value(key, v)
        if key not in STRUCTURAL:
            check_range(key, fixed[key])
    grid = {}
    n_points = 1
    for key, vals in (raw.get("grid") or {}).items():
        if key == "hardware":
            grid[key] = _hardware_grid(raw, vals)
            n_points *= len(vals)
            continue
        _check_key("grid", key)
        if key in R.SEED_KEYS:
            raise ConfigError(f"grid.{key}: drawn per sample from the seed, so a grid over it would be "
                              "overwritten; allowed: vary the top-level seed instead")
        if not isinstance(vals, list) or not vals:
            raise ConfigError(f"grid.{key}: expected a non-empty list of values")
        n_points *= len(vals)
        sizes(0, n_points, 0, 0)
        grid[key] = [R.value(key, v) for v in vals]
        if key not in STRUCTURAL:
            check_range(key, grid[key])

    def check_sampled(section, key):
        _check_key(section, key)
        if key in grid and key not in R.SEED_KEYS:
            raise ConfigError(f"sample.{key}: already swept by grid.{key}; use one of them")

    sample = R.samples(raw.get("sample"), check_sampled)
    overlap = set(fixed) & (set(grid) | set(sample))
    if overlap:
        raise ConfigError(f"set.{sorted(overlap)[0]}: also swept; a key is either fixed or swept")
    return fixed, grid, sample, n_points


def _check_structures(cfg: SweepConfig) -> None:
    """Validate every structure the plan will build (ts against t_final, key sets per law). A
    key or metric that only some structures have (an observer's, in a grid over observer.kind)
    is fine; one that no structure has would be silently ignored, so it is refused."""
    spec = get_spec(cfg.scenario)
    known = all_keys()
    struct_choices = [{k: v} for k, s in cfg.sample.items() if k in STRUCTURAL for v in s["values"]] or [{}]
    have_keys, measured, seen = set(), set(), set()
    law_keys = {c: set() for c in cfg.controllers}
    for point in grid_points(cfg):
        for c in cfg.controllers:
            for choice in struct_choices:
                probe = {**cfg.fixed, **point, "controller.kind": c}
                for key, s in cfg.sample.items():
                    probe[key] = s["values"][0] if s["dist"] == "choice" else s.get("low", s.get("mean"))
                probe.update(choice)
                fixed, probe = group_overrides(cfg, probe)
                probe = {**fixed, **probe}
                validate(cfg.scenario, {k: v for k, v in probe.items() if k in known}, lenient_controller_keys=True)
                st = {k: v for k, v in probe.items() if k in STRUCTURAL}
                # Keys and metrics depend on the structure only; a numeric grid repeats it.
                if tuple(sorted(st.items())) not in seen:
                    seen.add(tuple(sorted(st.items())))
                    mine = known_keys(spec, c, st.get("disturbance.kind"), st.get("observer.kind"))
                    have_keys |= mine
                    law_keys[c] |= mine
                    measured |= set(metric_names(structure(cfg.scenario, st)))
    for key in list(cfg.fixed) + list(cfg.grid) + list(cfg.sample):
        if key.split(".")[0] in ("observer", "sensor", "contact") and key not in have_keys:
            raise ConfigError(f"{key}: no rollout of scenario {cfg.scenario} has it (no observer or contact "
                              "model there); allowed: set or grid observer.kind first, or pick a scenario that has it")
    from ..scenarios import is_oracle

    for sec, keys in (("set", cfg.fixed), ("grid", cfg.grid), ("sample", cfg.sample)):
        for key in keys:
            if key.split(".")[0] != "controller" or key in STRUCTURAL:
                continue
            if sec == "set" and is_oracle(key, keys[key]):
                continue  # the oracle is a mode of the laws that have the bound, not a number
            lack = [c for c in cfg.controllers if key not in law_keys[c]]
            if lack:
                have = [c for c in cfg.controllers if c not in lack]
                raise ConfigError(f"{sec}.{key}: {', '.join(lack)} {'lacks' if len(lack) == 1 else 'lack'} it"
                                  + (f" (a key of {', '.join(have)})" if have else "")
                                  + "; allowed: the keys every listed law has (a law's own gains in a sweep of that "
                                  "law alone, or as a bench gain set)")
    for label, m in [("metric", cfg.metric)] + [("metrics", x) for x in cfg.metrics]:
        if m not in measured:
            raise ConfigError(f"{label}: {m!r} is not measured by any rollout of scenario {cfg.scenario}; "
                              f"allowed there: {', '.join(x for x in TABLE_METRICS if x in measured)}")


def _hardware_grid(raw: dict, vals) -> list[str]:
    """``grid.hardware``: profile names (:mod:`ehss_jax.hardware`), each once, and no
    top-level ``hardware`` beside it."""
    from ..hardware import PROFILES

    if "hardware" in raw:
        raise ConfigError(f"grid.hardware: the config also says hardware = {raw['hardware']!r} (or --hardware); "
                          "allowed: one of them")
    if not isinstance(vals, list) or not vals or not all(isinstance(v, str) and v in PROFILES for v in vals):
        raise ConfigError(f"grid.hardware: {vals!r}; allowed: a list of profiles out of {', '.join(PROFILES)}")
    if len(set(vals)) != len(vals):
        raise ConfigError(f"grid.hardware: {vals!r} names a profile twice; allowed: each profile once")
    return list(vals)


def group_overrides(cfg: SweepConfig, structural: dict) -> tuple[dict, dict]:
    """``(fixed, structural)`` of a structure group: the ``hardware`` profile of its grid point
    under the config's ``[set]`` (as a top-level ``hardware`` is: ``[set]``, the grid's other keys
    and the draws win; under output feedback only the keys that apply there), and the group's
    other structural keys."""
    structural = dict(structural)
    name = structural.pop("hardware", None)
    if name is None or name == "ideal":
        return cfg.fixed, structural
    from ..hardware import beneath

    observer = structural.get("observer.kind", cfg.fixed.get("observer.kind"))
    return {**beneath(name, cfg.scenario, observer, set(cfg.grid) | set(cfg.sample)), **cfg.fixed}, structural


def grid_points(cfg: SweepConfig) -> list[dict]:
    keys = list(cfg.grid)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(cfg.grid[k] for k in keys))]
