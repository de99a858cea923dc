"""Benchmark configuration: laws, gain sets, conditions.

A bench is a set of sweeps on the same draws: for each ``[[condition]]`` (a
scenario, ``[set]`` and ``[sample."KEY"]``) and each gain set, one sweep of the
laws that have that gain set. ``thesis`` (the registry's values for the
condition's scenario) is every law's; a ``gains.toml`` (an ``ehss tune`` result)
adds a named set for its law. Every sweep of a condition draws from the same seed
and stream, so every law and gain set sees the same samples (paired).
"""

from __future__ import annotations

import dataclasses
import json
import os

from .. import runspec as R
from .._validate import laws as valid_laws
from .._validate import name as valid_name
from .._validate import read_set_file, sizes
from .._validate import seed as valid_seed
from ..checks import SATURATED_SHARE, saturation_share
from .margin import margin_sweep
from .margin import parse as margin_parse
from ..errors import ConfigError
from ..hardware import check as check_hardware
from ..scenarios import CONTROLLERS, get_spec, known_keys, parse_value
from ..sweep import config as sweep_config

# The bench config's fields, (meaning, default): the parser's allowed keys and the reference's rows.
TOP_KEYS = R.fields(
    "name",
    controllers=("the laws benchmarked, each on every condition and the same draws", "required"),
    gains=("per law, its gain sets: `bs_tv = { tuned = \"gains/bs-tv.toml\" }` (a gains.toml, or `{ front = "
           "\"DIR/\" }` for a front folder), relative to the config; `thesis` is every law's", "thesis only"),
    n_samples=("draws per condition, >= 2 (paired statistics need pairs)", "64"),
    seed=R.SHARED,
    tolerance=("success threshold [m] on max_abs_error_ss, > 0", "0.005"),
    chunk_size=("rollouts per compiled call", "256"),
    condition=("`[[condition]]` blocks, one or more (fields below)", "required"),
    tune=("`[tune]` for `ehss bench CONFIG --tune` (fields below); its objective is also rank_by's", "none"),
    limits=("extra limits at which the best-law-per-budget table reads the fronts", "[]"),
    rank_by=("the headline's ranking: error (median max_abs_error_ss) or objective (the [tune] terms)", "error"),
    hardware=("hardware profile of every condition that names none: ideal or typical", "ideal"),
    saturated_share=("flag an entry whose median saturation_fraction exceeds it", "0.05"),
    margin=("`[margin]`: a key's critical value per entry and condition (fields below); `[[margin]]`: several "
            "keys, one table each", "none"),
    provenance=R.SHARED)
# A [[condition]] block's fields.
CONDITION_KEYS = R.fields(
    name=("the condition's name in every table: letters, digits and - _ . +", "required"),
    scenario=R.SHARED,
    set=("`[condition.set]`: fixed overrides; not a key a gain set sets", "{}"),
    sample=('`[condition.sample."KEY"]`: the sweep\'s distributions', "{}"),
    hardware=("the condition's hardware profile", "the bench's"))
THESIS = "thesis"


@dataclasses.dataclass(frozen=True)
class Condition:
    name: str
    scenario: str
    fixed: dict
    sample: dict
    hardware: str = "ideal"  # the condition's hardware profile (ehss_jax.hardware)


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    name: str
    controllers: tuple
    gains: dict  # controller -> {set name: {key: value}}, "thesis" -> {}
    gain_files: dict  # controller -> {set name: path}
    n_samples: int
    seed: int
    tolerance: float
    chunk_size: int
    conditions: tuple
    text: str
    # controller -> {front name: {"metric", "reduce", "level", "label", "points": {gain set: limit}}}
    fronts: dict = dataclasses.field(default_factory=dict)
    tune: dict | None = None  # the [tune] table, read by --tune (ehss_jax.bench.tune)
    limits: tuple = ()  # more limits for the best-law-per-budget table, beside the fronts' own
    rank_by: str = "error"  # the headline's criterion: "error" or "objective" ([[tune.objective]]'s terms)
    rank_terms: tuple = ()  # the objective's terms (ehss_jax.tune.config.Term) when rank_by = "objective"
    saturated_share: float = SATURATED_SHARE  # an entry above this median saturation is flagged
    margins: tuple = ()  # the margin searches (ehss_jax.bench.margin.Margin), one per key
    margin_array: bool = False  # written as [[margin]] (bench.json's margins keyed by key too)

    @property
    def entries(self) -> list[tuple[str, str]]:
        """(controller, gain set) in table order: laws in the given order, thesis first; every
        front point is a gain set too."""
        return [(c, g) for c in self.controllers for g in self.gains[c]]

    @property
    def front_sets(self) -> set:
        """The ``(controller, gain set)`` entries that are points of a front."""
        return {(c, g) for c, fr in self.fronts.items() for f in fr.values() for g in f["points"]}

    @property
    def table_entries(self) -> list[tuple[str, str]]:
        """The entries of the headline, the per-condition tables and the plots: the gain sets
        named one by one (a front's points have their own section)."""
        fs = self.front_sets
        return [e for e in self.entries if e not in fs]

    @property
    def front_meta(self) -> dict | None:
        """The constrained metric every front shares (``None`` without fronts)."""
        for fr in self.fronts.values():
            for f in fr.values():
                return {k: f[k] for k in ("metric", "reduce", "level", "label")}
        return None

    def fingerprint(self) -> str:
        return R.fingerprint(self, ("text", "name", "chunk_size", "gain_files", "saturated_share"))

    def sweeps(self, cond: Condition) -> list[tuple[str, str, object]]:
        """``(gain set, sweep id, SweepConfig)`` of a condition: one sweep of every law
        on its thesis gains, one per law and tuned gain set."""
        out = [(THESIS, THESIS, sweep_for(self, cond, list(self.controllers), THESIS))]
        for law in self.controllers:
            for g in self.gains[law]:
                if g != THESIS:
                    out.append((g, f"{law}-{g}", sweep_for(self, cond, [law], g)))
        return out


def sweep_for(cfg: BenchConfig, cond: Condition, laws: list, gain_set: str):
    raw = {"name": f"{cond.name}-{gain_set}", "scenario": cond.scenario, "controllers": laws,
           "n_samples": cfg.n_samples, "seed": cfg.seed, "tolerance": cfg.tolerance,
           "metric": "max_abs_error_ss", "chunk_size": cfg.chunk_size,
           "set": dict(cond.fixed), "sample": dict(cond.sample), "hardware": cond.hardware}
    if gain_set != THESIS:
        (law,) = laws
        raw["set"] = {**cfg.gains[law][gain_set], **raw["set"]}  # parse refuses a key set by both
    try:
        return sweep_config.parse(raw, json.dumps(raw, indent=1), raw["name"])
    except ConfigError as e:
        raise ConfigError(f"condition {cond.name!r}: {e}") from None


def load(path: str, hardware: str | None = None) -> BenchConfig:
    """A bench config; ``hardware`` (``--hardware``) as in :func:`ehss_jax.sweep.config.load`."""
    raw, text, name, base = R.read_config(path)
    raw, text = R.with_hardware(raw, text, hardware)
    return parse(raw, text, name, base)


def parse(raw: dict, text: str = "", default_name: str = "bench", base_dir: str = ".") -> BenchConfig:
    unknown = set(raw) - set(TOP_KEYS)
    if unknown:
        raise ConfigError(f"unknown top-level key {sorted(unknown)[0]!r}; allowed: {', '.join(TOP_KEYS)}")
    laws = valid_laws("controllers", raw.get("controllers"), tuple(CONTROLLERS))
    n = raw.get("n_samples", 64)
    if isinstance(n, bool) or not isinstance(n, int) or n < 2:
        raise ConfigError(f"n_samples: {n!r}; allowed: an integer >= 2 (paired statistics need pairs)")
    seed = valid_seed("seed", raw.get("seed", 0))
    name = valid_name("name", raw["name"]) if "name" in raw else default_name
    tol = R.number("tolerance", raw.get("tolerance", 0.005))
    if tol <= 0:
        raise ConfigError(f"tolerance: {tol:g}; allowed: > 0 (metres, on max_abs_error_ss)")
    chunk = raw.get("chunk_size", 256)
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk <= 0:
        raise ConfigError(f"chunk_size: {chunk!r}; allowed: a positive integer")

    conds = raw.get("condition")
    if not isinstance(conds, list) or not conds:
        raise ConfigError("condition: no [[condition]] blocks; allowed: one or more, each with name, scenario, "
                          "[condition.set] and [condition.sample.\"KEY\"]")
    conditions, names = [], set()
    for i, c in enumerate(conds):
        if not isinstance(c, dict):
            raise ConfigError(f"condition[{i}]: expected a table with name and scenario")
        bad = set(c) - set(CONDITION_KEYS)
        if bad:
            raise ConfigError(f"condition[{i}].{sorted(bad)[0]}: unknown key; allowed: {', '.join(CONDITION_KEYS)}")
        cname = valid_name(f"condition[{i}].name", c.get("name"))
        if cname in names:
            raise ConfigError(f"condition[{i}].name: {cname!r} is used twice")
        names.add(cname)
        if not isinstance(c.get("scenario"), str):
            raise ConfigError(f"condition {cname!r}: scenario missing; name a registered scenario (see 'ehss list')")
        get_spec(c["scenario"])
        for sec in ("set", "sample"):
            if not isinstance(c.get(sec, {}), dict):
                raise ConfigError(f"condition {cname!r}.{sec}: expected a table")
        if "controller.kind" in (c.get("set") or {}):
            raise ConfigError(f"condition {cname!r}: set.controller.kind; list the laws under 'controllers'")
        hw = check_hardware(c.get("hardware", raw.get("hardware", "ideal")))
        conditions.append(Condition(cname, c["scenario"], dict(c.get("set") or {}), dict(c.get("sample") or {}), hw))

    gains_raw = raw.get("gains") or {}
    if not isinstance(gains_raw, dict):
        raise ConfigError("gains: expected a table, e.g. gains.bs_tv = { tuned = \"gains/bs-tv.toml\" }")
    gains = {c: {THESIS: {}} for c in laws}
    files = {c: {} for c in laws}
    fronts = {}
    for law, sets in gains_raw.items():
        if law not in laws:
            raise ConfigError(f"gains.{law}: {law!r} is not among controllers ({', '.join(laws)})")
        if not isinstance(sets, dict):
            raise ConfigError(f"gains.{law}: expected {{ NAME = \"FILE.toml\" }}")
        for gname, p in sets.items():
            valid_name(f"gains.{law}", gname)
            if gname == THESIS:
                raise ConfigError(f"gains.{law}.thesis: 'thesis' is the registry's gains; name a file's set otherwise")
            if not isinstance(p, str):
                raise ConfigError(f"gains.{law}.{gname}: {p!r}; allowed: a path to a gains.toml or to a front "
                                  "folder ('ehss tune' of a [tune.front] config)")
            full = p if os.path.isabs(p) else os.path.join(base_dir, p)
            prov = raw.get("provenance") or {}
            saved_front = ((prov.get("fronts") or {}).get(law) or {}).get(gname)
            if isinstance(saved_front, dict) or os.path.isdir(full) or p.endswith("/"):
                # A front: every point a gain set of its own, named NAME-<point>.
                meta, points = (_saved_front(prov, law, gname, saved_front) if isinstance(saved_front, dict)
                                else read_front_dir(f"gains.{law}.{gname}", full))
                fronts.setdefault(law, {})[gname] = {**meta, "points": {f"{gname}-{pt}": lim
                                                                        for pt, (lim, _) in points.items()}}
                items = [(f"{gname}-{pt}", vals) for pt, (_, vals) in points.items()]
            else:
                # A bench's own config.toml carries the values it ran with, so --resume DIR
                # needs no gains file beside it.
                saved = ((prov.get("gains") or {}).get(law) or {}).get(gname)
                items = [(gname, dict(saved) if isinstance(saved, dict) else read_set_file(full))]
            for sname, values in items:
                _check_gain_set(law, gname, p, values, conditions)
                gains[law][sname] = dict(values)
                files[law][sname] = p
    metas = {json.dumps({k: f[k] for k in ("metric", "reduce", "level")}) for fr in fronts.values() for f in fr.values()}
    if len(metas) > 1:
        raise ConfigError("gains: the fronts constrain different metrics or reductions; allowed: fronts of one "
                          "constrained metric (the best-law-per-budget table compares them at the same limits)")
    if metas:
        metric = json.loads(next(iter(metas)))["metric"]
        measured = measured_by_all(list(fronts), conditions)
        if metric not in measured:
            raise ConfigError(f"gains: the fronts constrain {metric!r}, which not every condition measures for "
                              f"{', '.join(fronts)}; allowed: a front on a metric every condition measures")
    sizes(n, 1, n * len(conditions) * sum(len(gains[c]) for c in laws), chunk)
    extra = raw.get("limits", [])
    if not isinstance(extra, list) or len(extra) > 64:
        raise ConfigError("limits: expected a list of at most 64 numbers > 0 (limits on the fronts' constrained "
                          "metric for the best-law-per-budget table)")
    from ..tune.config import limit_value

    extra = [limit_value(f"limits[{i}]", v) for i, v in enumerate(extra)]
    if extra and not fronts:
        raise ConfigError("limits: no gain set is a front; allowed: limits only with a front folder among the gains")
    if "tune" in raw and not isinstance(raw["tune"], dict):
        raise ConfigError("tune: expected a table (read by 'ehss bench --tune')")
    rank_by = raw.get("rank_by", "error")
    if rank_by not in ("error", "objective"):
        raise ConfigError(f"rank_by: {rank_by!r}; allowed: error (the median max_abs_error_ss), objective (the "
                          "[[tune.objective]] terms, the tuners' criterion)")
    rank_terms = ()
    if rank_by == "objective":
        rank_terms = tuple(objective_terms((raw.get("tune") or {}).get("objective"), measured_by_all(laws, conditions)))
    cfg = BenchConfig(name, tuple(laws), gains, files, n, seed, tol, chunk,
                      tuple(conditions), text, fronts, raw.get("tune"), tuple(float(v) for v in extra), rank_by,
                      rank_terms, saturation_share(raw.get("saturated_share", SATURATED_SHARE)),
                      margin_parse(raw.get("margin"), conditions), isinstance(raw.get("margin"), list))
    for cond in conditions:  # every sweep validates (keys, ranges, structure), before any compute
        cfg.sweeps(cond)
        for m in cfg.margins:
            for g, _, sc in (cfg.sweeps(cond) if cond in m.on(conditions) else ()):
                margin_sweep(cfg, m, cond, list(sc.controllers), g, m.grid())
    return cfg


def _check_gain_set(law, gname, p, values, conditions) -> None:
    for cond in conditions:
        spec = get_spec(cond.scenario)
        st = cond.fixed
        keys = known_keys(spec, law, st.get("disturbance.kind"), st.get("observer.kind"))
        for key, v in values.items():
            if key not in keys or key.split(".")[0] not in ("controller", "observer"):
                raise ConfigError(f"gains.{law}.{gname}: {p} sets {key!r}, which {law} on {cond.scenario} "
                                  f"lacks; allowed: its controller.* (and observer.*) keys")
            parse_value(key, v)
        both = sorted(set(values) & set(cond.fixed))
        if both:
            raise ConfigError(f"condition {cond.name!r}: set.{both[0]} is also set by gains.{law}.{gname} "
                              f"({p}); allowed: a condition that leaves the gain sets' keys to them")


FRONT_KEYS = {"metric": str, "reduce": str, "level": (int, float), "label": str, "point": str,
              "limit": (int, float)}


def read_front_dir(label: str, path: str) -> tuple[dict, dict]:
    """``(front metadata, {point: (limit, gain values)})`` of a front folder: its
    ``gains-*.toml`` files, each with a ``[front]`` table (what ``ehss tune`` writes for a
    ``[tune.front]`` config). One refusal line for a folder without them or with files of
    different fronts."""
    import glob
    import math

    from .._validate import read_toml

    files = sorted(glob.glob(os.path.join(path, "gains-*.toml"))) if os.path.isdir(path) else []
    if not files:
        raise ConfigError(f"{label}: {path} holds no gains-*.toml; allowed: a front folder, as 'ehss tune' writes for "
                          "a [tune.front] config (or a gains.toml file)")
    meta, points = None, {}
    for f in files:
        raw, _ = read_toml(f, f"{label}: ")
        fr = raw.get("front")
        if not isinstance(fr, dict) or any(not isinstance(fr.get(k), t) or isinstance(fr.get(k), bool)
                                           for k, t in FRONT_KEYS.items()):
            raise ConfigError(f"{label}: {f} has no whole [front] table ({', '.join(FRONT_KEYS)}); allowed: the "
                              "gains-<limit>.toml files of an 'ehss tune' front")
        from ..tune.config import limit_value, saved_reduction

        if not (isinstance(fr["limit"], float) and math.isinf(fr["limit"]) and fr["limit"] > 0):
            fr["limit"] = limit_value(f"{label}: {f} [front].limit", fr["limit"])
        saved_reduction(f"{label}: {f} [front]", fr)
        m = {k: fr[k] for k in ("metric", "reduce", "level", "label")}
        if meta is not None and m != meta:
            raise ConfigError(f"{label}: {f} belongs to another front ({fr['label']}, not {meta['label']}); allowed: "
                              "the files of one front")
        meta = m
        valid_name(f"{label}: {f} [front].point", fr["point"])
        if fr["point"] in points:
            raise ConfigError(f"{label}: {f} names point {fr['point']!r}, as another file of the folder does; allowed: "
                              "one file per point, as 'ehss tune' writes them")
        points[fr["point"]] = (float(fr["limit"]), read_set_file(f))
    return meta, dict(sorted(points.items(), key=lambda kv: kv[1][0]))


def _saved_front(prov: dict, law: str, gname: str, saved: dict) -> tuple[dict, dict]:
    """A front as a bench's own config.toml saved it (``--resume`` needs no folder)."""
    meta = {k: saved[k] for k in ("metric", "reduce", "level", "label")}
    sets = (prov.get("gains") or {}).get(law) or {}
    pts = {k[len("limit."):]: float(v) for k, v in saved.items() if k.startswith("limit.")}
    return meta, {pt: (lim, dict(sets[f"{gname}-{pt}"])) for pt, lim in sorted(pts.items(), key=lambda kv: kv[1])}


def objective_terms(raw, measured: set | None = None) -> list:
    """The ``[[tune.objective]]`` terms the headline ranks by (``rank_by = "objective"``), each
    a metric that every rollout of the bench measures (``measured``)."""
    from ..metrics import ALL_METRIC_NAMES
    from ..tune.config import objective_terms as terms

    if raw is None:
        raise ConfigError("rank_by: objective needs the [[tune.objective]] terms under [tune]; allowed: rank_by = "
                          "\"error\", or a [tune] table with [[tune.objective]]")
    return terms(raw, set(ALL_METRIC_NAMES) if measured is None else measured)


def measured_by_all(laws, conditions) -> set:
    """The metrics every law measures on every condition (an observer's and an adaptive law's
    estimates only where each structure has them)."""
    from ..closed_loop import metric_names
    from ..scenarios import STRUCTURAL, structure

    out = None
    for cond in conditions:
        for law in laws:
            st = {k: v for k, v in cond.fixed.items() if k in STRUCTURAL}
            names = set(metric_names(structure(cond.scenario, {**st, "controller.kind": law})))
            out = names if out is None else out & names
    return out or set()
