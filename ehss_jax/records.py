"""Schemas of the files a resume reads back: field -> predicate. Each reader states its
file's fields once, beside the writer of that file (the tuning checkpoint, ``compare-runs/``,
a front's ``points/``, ``bench --tune``'s ``tuning/``), and refuses the file whole, in one
line, where any predicate fails."""

from __future__ import annotations

import math

from .errors import ConfigError


def _real(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def real(v) -> bool:
    """Any float a run may record, NaN and the infinities included (NaN where nothing was
    measured), or an integer a float holds."""
    return _real(v) and not (isinstance(v, int) and abs(v) > 2**63)


def num(low: float = -math.inf, high: float = math.inf, inf: bool = False, null: bool = False):
    """A finite number in ``[low, high]``; ``inf``: ``+inf`` too (JSON's ``Infinity``, or
    ``null`` where the outputs' writer spells an infinity so, with ``null``)."""
    def ok(v) -> bool:
        if v is None:
            return null
        if not _real(v):
            return False
        try:
            f = float(v)
        except OverflowError:
            return False
        return (inf and f == math.inf) or (math.isfinite(f) and low <= f <= high)
    return ok


def count(low: int = 0, high: int | None = 2**62):
    """An integer (not a bool) in ``[low, high]`` (by default far below any float overflow)."""
    return lambda v: (isinstance(v, int) and not isinstance(v, bool) and v >= low
                      and (high is None or v <= high))


def text(allowed=None):
    return lambda v: isinstance(v, str) and (allowed is None or v in allowed)


def list_of(item, n: int | None = None, low: int = 0):
    """A list of at least ``low`` items (exactly ``n`` where given), each passing ``item``."""
    return lambda v: (isinstance(v, list) and (len(v) == n if n is not None else len(v) >= low)
                      and all(item(x) for x in v))


def record(fields: dict, exact_keys: bool = False, optional: dict | None = None):
    """A dict holding every field of ``fields`` (name -> predicate), each passing, and those
    of ``optional`` that it holds; with ``exact_keys`` no other key."""
    optional = optional or {}

    def ok(v) -> bool:
        return (isinstance(v, dict) and all(k in v and p(v[k]) for k, p in fields.items())
                and all(p(v[k]) for k, p in optional.items() if k in v)
                and (not exact_keys or set(v) <= set(fields) | set(optional)))
    return ok


def mapping(keys, value):
    """A dict whose keys are exactly ``keys``, each value passing ``value``."""
    return lambda v: isinstance(v, dict) and set(v) == set(keys) and all(value(x) for x in v.values())


def inf_if_null(v):
    """A value the outputs' writer spelled ``null`` for an infinity, read back as one."""
    return math.inf if v is None else v


def read_record(path: str, schema, corrupt: str):
    """The JSON file at ``path`` if it passes ``schema`` (a predicate); else ``ConfigError(corrupt)``."""
    import json

    try:
        with open(path) as f:
            v = json.load(f)
        good = schema(v)
    except (OSError, ValueError, RecursionError):
        good = False
    if not good:
        raise ConfigError(corrupt)
    return v
