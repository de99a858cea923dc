"""The schema every run config shares (sweep, tune, bench): numbers, values, the
``[sample."KEY"]`` distributions, ``[set]`` merged with a ``set_file``, the config header
(``name``, ``scenario``, ``seed``) and the fingerprint that binds a run folder to its config.

Every refusal is a :class:`~ehss_jax.errors.ConfigError`: one line naming the key and what is
allowed, before any compute.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os

from .. import scenarios as S
from .._validate import name as valid_name
from .._validate import read_set_file
from .._validate import seed as valid_seed
from .._validate import table
from ..errors import ConfigError

DISTRIBUTIONS = ("uniform", "normal", "loguniform", "choice")
# What each distribution's fields mean (the configuration reference is generated from these).
DIST_DOCS = {
    "uniform": "uniform on [low, high]",
    "normal": "Gaussian of mean and std; with low and/or high, truncated to that window",
    "loguniform": "log-uniform on [low, high], low > 0",
    "choice": "one of values, equally likely (a structural key may be drawn so)",
}
DIST_FIELDS = {
    "uniform": ({"low", "high"}, set()),
    "normal": ({"mean", "std"}, {"low", "high"}),
    "loguniform": ({"low", "high"}, set()),
    "choice": ({"values"}, set()),
}
# Drawn per sample from the config's seed (a random disturbance's key, the sensor noise's),
# so a [sample] or [grid] of them would be overwritten.
SEED_KEYS = ("disturbance.seed", "sensor.seed")
TAIL_LIMIT = 7.0  # std: how far from the mean a truncated normal's window may start


def number(key, v, what="a number"):
    try:
        ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
    except OverflowError:
        ok = False
    if not ok:
        raise ConfigError(f"{key}: {v!r} is not {what}")
    return float(v)


def sample_spec(key, spec):
    if not isinstance(spec, dict):
        raise ConfigError(f"sample.{key}: expected a table such as {{dist = \"uniform\", low = 0, high = 1}}")
    dist = spec.get("dist")
    if dist not in DISTRIBUTIONS:
        raise ConfigError(f"sample.{key}.dist: {dist!r} is unknown; allowed: {', '.join(DISTRIBUTIONS)}")
    need, opt = DIST_FIELDS[dist]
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
        out["values"] = [value(key, v) for v in vals]
        return out
    for f in need | opt:
        if f in spec:
            out[f] = number(f"sample.{key}.{f}", spec[f])
    if dist in ("uniform", "loguniform") and not out["low"] < out["high"]:
        raise ConfigError(f"sample.{key}: low must be below high (got {out['low']:g}, {out['high']:g})")
    if dist == "loguniform" and out["low"] <= 0:
        raise ConfigError(f"sample.{key}.low: {out['low']:g}; allowed: > 0 for loguniform")
    if dist == "normal":
        if out["std"] <= 0:
            raise ConfigError(f"sample.{key}.std: {out['std']:g}; allowed: > 0")
        if "low" in out and "high" in out and not out["low"] < out["high"]:
            raise ConfigError(f"sample.{key}: low must be below high")
        # The truncated-normal sampler is exact (Kolmogorov-Smirnov against scipy) while the window
        # reaches within TAIL_LIMIT std of the mean; beyond, its draws pile up on a bound (clipping).
        a = (out.get("low", -math.inf) - out["mean"]) / out["std"]
        b = (out.get("high", math.inf) - out["mean"]) / out["std"]
        if a > TAIL_LIMIT or b < -TAIL_LIMIT:
            raise ConfigError(f"sample.{key}: the window lies {min(abs(a), abs(b)):.3g} std from the mean, too far "
                              f"in the tail to sample; allowed: a window reaching within {TAIL_LIMIT:g} std of the "
                              "mean (or a uniform distribution over it)")
    if key in S.STRUCTURAL or key in S.STRUCTURAL_NUMERIC:
        raise ConfigError(f"sample.{key}: a structural key can only be swept by grid or choice")
    # Support bounds must be physical too.
    for f in ("low", "high"):
        if f in out:
            S.check_range(key, out[f])
    return out


def value(key, v):
    if isinstance(v, (list, dict)):
        raise ConfigError(f"{key}: a {type(v).__name__}; allowed: one value")
    if key in S.STRUCTURAL:
        return S.parse_value(key, v)
    if isinstance(v, str):
        return S.parse_value(key, v)
    return number(key, v)


def with_hardware(raw: dict, text: str, flag: str | None) -> tuple[dict, str]:
    """``(raw, text)`` with a ``--hardware`` flag written into the config as its top-level
    ``hardware`` key (so that the run folder's ``config.toml`` resumes with it). A flag that
    contradicts the config's own key is refused."""
    if flag is None:
        return raw, text
    from ..hardware import check

    check(flag)
    if "hardware" in raw:
        if raw["hardware"] != flag:
            raise ConfigError(f"--hardware {flag}: the config says hardware = {raw['hardware']!r}; "
                              "allowed: one of them, or the same profile")
        return raw, text
    return {**raw, "hardware": flag}, f'hardware = "{flag}"  # --hardware\n' + text


def hardware_profile(raw: dict) -> dict:
    """The keys a config's ``hardware`` profile sets for its scenario (:mod:`ehss_jax.hardware`),
    less those the config sweeps or draws itself."""
    from ..hardware import beneath, check

    name = check(raw.get("hardware", "ideal"))
    if name == "ideal":
        return {}
    scenario = raw.get("scenario")
    if not isinstance(scenario, str):
        return {}
    explicit = raw.get("set") if isinstance(raw.get("set"), dict) else {}
    drawn = set(raw.get("grid") or {}) | set(raw.get("sample") or {})
    return beneath(name, scenario_name(raw), explicit.get("observer.kind"), drawn)


def merged_set(raw: dict, base_dir: str, set_file: str | None) -> tuple[dict, dict]:
    """(``[set]`` over a set file's values over the ``hardware`` profile's, the set file's
    values): explicit keys win.

    ``set_file`` in the config is relative to the config's folder; ``--set-file`` to
    the working folder. A run's own ``config.toml`` carries the values it used in
    ``[provenance.set_file]``, so that a resume needs no file."""
    explicit = raw.get("set") or {}
    if not isinstance(explicit, dict):
        raise ConfigError("set: expected a table of KEY = VALUE")
    profile = hardware_profile(raw)
    prov = (raw.get("provenance") or {}).get("set_file")
    if isinstance(prov, dict):
        return {**profile, **prov, **explicit}, dict(prov)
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
    return {**profile, **from_file, **explicit}, from_file


@dataclasses.dataclass(frozen=True)
class Header:
    """The top of a run config: its name, scenario and seed."""

    name: str
    scenario: str
    seed: int


# The fields every run config (sweep, tune, bench) may hold, as (meaning, default): the parsers
# take their keys as the allowed ones, and the configuration reference is generated from them.
COMMON_FIELDS = {
    "name": ("the run folder's prefix: letters, digits and - _ . +", "the config's file name"),
    "scenario": ("a registered scenario (`ehss list`): its plant, reference, disturbance, horizon", "required"),
    "seed": ("the draws' seed, an integer 0 to 2^32 - 1", "0"),
    "set": ("table of fixed overrides: any `--set` key, one value each", "{}"),
    "set_file": ("path (relative to the config) of a TOML file whose `[set]` table goes under this one's `[set]`",
                 "none"),
    "sample": ('table of `[sample."KEY"]` distributions, one per drawn key (see the distributions below)', "{}"),
    "hardware": ("hardware profile: `ideal` (the thesis's loop) or `typical`; explicit keys override it", "ideal"),
    "provenance": ("written by ehss into a run folder's config.toml (version, fingerprint, kind); ignored on input",
                   "none"),
}


SHARED = None  # a field table's entry that is the common field of that name


def fields(*names: str, **own) -> dict:
    """A config's field table: the named :data:`COMMON_FIELDS`, then its own ``name=(meaning,
    default)`` (``name=SHARED``: the common one), in the order given (the order of the
    refusals' "allowed:" lists)."""
    return {**{n: COMMON_FIELDS[n] for n in names},
            **{n: COMMON_FIELDS[n] if v is SHARED else v for n, v in own.items()}}


def check_top_keys(raw: dict, allowed) -> None:
    unknown = set(raw) - set(allowed)
    if unknown:
        raise ConfigError(f"unknown top-level key {sorted(unknown)[0]!r}; allowed: {', '.join(allowed)}")


def scenario_name(raw: dict, label: str = "scenario", where: str = "") -> str:
    """A config's registered scenario, refused in one line when missing or unknown."""
    sc = raw.get("scenario")
    if sc is None:
        raise ConfigError(f"{where}{label}: missing; name a registered scenario (see 'ehss list')")
    if not isinstance(sc, str):
        raise ConfigError(f"{where}{label}: {sc!r}; allowed: a scenario name (see 'ehss list')")
    S.get_spec(sc)
    return sc


def header(raw: dict, default_name: str, seed_default: int = 0) -> Header:
    """``name`` (a run folder's prefix: the file name by default), ``scenario`` and ``seed``."""
    scenario = scenario_name(raw)
    seed = valid_seed("seed", raw.get("seed", seed_default))
    name = valid_name("name", raw["name"]) if "name" in raw else default_name
    return Header(name, scenario, seed)


def tables(raw: dict, sections: tuple) -> None:
    """Each named section is a table (or absent)."""
    for sec in sections:
        table(sec, raw.get(sec))


def samples(raw_sample: dict, check_key, structural: bool = True) -> dict:
    """The ``[sample."KEY"]`` distributions, checked. ``check_key(section, key)`` refuses a key
    the config cannot name; a seed key is refused (drawn per sample already); a structural key
    is refused unless ``structural`` (a sweep may draw one by ``choice``)."""
    out = {}
    for key, s in (raw_sample or {}).items():
        check_key("sample", key)
        if key in SEED_KEYS:
            raise ConfigError(f"sample.{key}: drawn per sample from the seed already; allowed: vary the seed")
        if not structural and (key in S.STRUCTURAL or key in S.STRUCTURAL_NUMERIC):
            raise ConfigError(f"sample.{key}: a tuning run has one structure; allowed: fix it under [set]")
        out[key] = sample_spec(key, s)
        if out[key]["dist"] == "choice" and key not in S.STRUCTURAL:
            S.check_range(key, out[key]["values"])
    return out


def fingerprint(cfg, drop: tuple) -> str:
    """Hash of a config dataclass's fields but ``drop`` (what does not change the results)."""
    d = dataclasses.asdict(cfg)
    for k in drop:
        d.pop(k)
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]
