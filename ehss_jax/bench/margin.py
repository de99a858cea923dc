"""A bench's ``[margin]``: per entry (law / gain set) and condition, the critical value of one
numeric key at which the entry still holds the bench's tolerance on a ``share`` of the
condition's draws: the smallest (``direction = "min"``, a valve bandwidth) or the largest
(``"max"``, a delay).

The search runs on the sweep machinery, on the condition's own draws: first a grid of
``points`` values over ``[low, high]`` (log-spaced; for an integer key such as ``sim.delay``
the integers, thinned to ``points``), one sweep per gain-set sweep of the condition with the
key as its grid; then ``bisections`` rounds of bisection (geometric, or integer) inside the
bracket where holding starts, one sweep per entry and round. The critical value is the
smallest (largest) value found to hold, scanning from the end that should fail, with the
bracket ``[low, high]`` the search left; null where the entry holds nowhere in the interval,
or already at the end that should fail. A curve that holds and then fails again further on
(the error need not be monotone in the key) is reported as it is, in ``curve``. Every sweep is
a folder of its own under ``DIR/margins/`` (``DIR/margins/<key>/`` for each table of a
``[[margin]]`` array: a bandwidth and a delay in one bench), with chunks, atomic files and
``--resume``.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

from ..errors import ConfigError
from .stats import p95_all

# The [margin] table's fields, (meaning, default): the parser's allowed keys and the reference's rows.
MARGIN_KEYS = {
    "key": ("the numeric plant, sensor or sim key searched (e.g. plant.valve_bandwidth, sim.delay)", "required"),
    "low": ("the interval's lower end, > 0 (an integer >= 0 for an integer key)", "required"),
    "high": ("the interval's upper end, > low", "required"),
    "share": ("share of a condition's draws that must hold the tolerance, in (0, 1]", "0.95"),
    "direction": ("min: the smallest value that holds (a bandwidth); max: the largest (a delay)", "min"),
    "points": ("grid points over [low, high] (log-spaced; integers for an integer key), 3 to 64", "9"),
    "bisections": ("rounds of bisection inside the bracket, 0 to 20", "4"),
    "conditions": ("the conditions searched, by name (a bandwidth means nothing on a static valve)", "every one"),
}
DIR = "margins"


@dataclasses.dataclass(frozen=True)
class Margin:
    key: str
    low: float
    high: float
    share: float = 0.95
    direction: str = "min"  # "min": the smallest value that holds; "max": the largest
    points: int = 9
    bisections: int = 4
    integer: bool = False
    conditions: tuple = ()  # the condition names searched (every one when empty)

    def on(self, conditions) -> list:
        """The conditions of ``conditions`` this margin searches."""
        return [c for c in conditions if not self.conditions or c.name in self.conditions]

    def grid(self) -> list:
        if self.integer:
            vals = list(range(int(self.low), int(self.high) + 1))
            if len(vals) > self.points:
                vals = sorted({int(round(x)) for x in np.linspace(self.low, self.high, self.points)})
            return [float(v) for v in vals]
        return [float(v) for v in np.geomspace(self.low, self.high, self.points)]

    def middle(self, a: float, b: float) -> float | None:
        """The next value between ``a`` and ``b``; None when none is left (integers)."""
        if self.integer:
            m = math.floor((a + b) / 2)
            return None if m in (a, b) or abs(b - a) <= 1 else float(m)
        return math.sqrt(a * b)


def parse(raw, conditions) -> tuple:
    """The ``[margin]`` table, or a ``[[margin]]`` array of them (one per key), checked before
    any compute: a tuple of :class:`Margin` (empty without one)."""
    if raw is None:
        return ()
    if isinstance(raw, list):
        if not raw:
            raise ConfigError("margin: an empty array; allowed: a [margin] table or [[margin]] tables")
        out = tuple(_parse_one(r, conditions, f"margin[{i}]") for i, r in enumerate(raw))
        keys = [m.key for m in out]
        for k in keys:
            if keys.count(k) > 1:
                raise ConfigError(f"margin: {k} is searched twice; allowed: one [[margin]] table per key")
        return out
    return (_parse_one(raw, conditions, "margin"),)


def _parse_one(raw, conditions, where: str) -> Margin:
    """One margin table; ``where`` names it in a refusal."""
    from ..scenarios import INTEGER_KEYS, STRUCTURAL, all_keys

    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a table with key, low, high, share and direction")
    bad = set(raw) - set(MARGIN_KEYS)
    if bad:
        raise ConfigError(f"{where}.{sorted(bad)[0]}: unknown; allowed: {', '.join(MARGIN_KEYS)}")
    key = raw.get("key")
    if not isinstance(key, str) or key not in all_keys() or key in STRUCTURAL or key.startswith("controller."):
        raise ConfigError(f"{where}.key: {key!r}; allowed: a numeric plant, sensor or sim key, e.g. "
                          "\"plant.valve_bandwidth\" or \"sim.delay\" (the gains are the entries')")
    integer = key in INTEGER_KEYS
    vals = {}
    for k in ("low", "high"):
        v = raw.get(k)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 \
                or (v == 0 and not integer) or (integer and v != int(v)):
            raise ConfigError(f"{where}.{k}: {v!r}; allowed: a number > 0 (an integer >= 0 for {key})"
                              if not integer else f"{where}.{k}: {v!r}; allowed: an integer >= 0 for {key}")
        vals[k] = float(v)
    if not vals["low"] < vals["high"]:
        raise ConfigError(f"{where}: low {vals['low']:g} >= high {vals['high']:g}; allowed: low < high")
    share = raw.get("share", 0.95)
    if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 < share <= 1:
        raise ConfigError(f"{where}.share: {share!r}; allowed: a number in (0, 1] (the share of draws that must hold)")
    direction = raw.get("direction", "min")
    if direction not in ("min", "max"):
        raise ConfigError(f"{where}.direction: {direction!r}; allowed: min (the smallest value that holds, as for a "
                          "bandwidth), max (the largest, as for a delay)")
    points, bis = raw.get("points", 9), raw.get("bisections", 4)
    for name, v, lo, hi in (("points", points, 3, 64), ("bisections", bis, 0, 20)):
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ConfigError(f"{where}.{name}: {v!r}; allowed: an integer from {lo} to {hi}")
    names = [c.name for c in conditions]
    on = raw.get("conditions", names)
    if not isinstance(on, list) or not on or any(not isinstance(n, str) or n not in names for n in on) \
            or len(set(on)) < len(on):
        raise ConfigError(f"{where}.conditions: {on!r}; allowed: a list of distinct condition names from "
                          f"{', '.join(names)}")
    for c in conditions:
        if c.name in on and key in c.sample:
            raise ConfigError(f"{where}.key: {key} is drawn by condition {c.name!r}; allowed: a key the conditions "
                              "fix or leave (the margin sweeps it)")
    return Margin(key, vals["low"], vals["high"], float(share), direction, points, bis, integer,
                  tuple(on) if "conditions" in raw else ())


def margin_sweep(cfg, m: Margin, cond, laws: list, gain_set: str, values: list):
    """The sweep of ``laws`` with ``gain_set`` on condition ``cond`` over ``values`` of ``m``'s key."""
    from ..sweep import config as sweep_config

    raw = {"name": f"{cond.name}-{gain_set}-margin", "scenario": cond.scenario, "controllers": laws,
           "n_samples": cfg.n_samples, "seed": cfg.seed, "tolerance": cfg.tolerance, "metric": "max_abs_error_ss",
           "chunk_size": cfg.chunk_size, "set": {k: v for k, v in cond.fixed.items() if k != m.key},
           "sample": dict(cond.sample), "grid": {m.key: [int(v) if m.integer else v for v in values]},
           "hardware": cond.hardware}
    if len(laws) == 1:  # a named set is one law's (the thesis set is {} for every law)
        raw["set"] = {**cfg.gains[laws[0]][gain_set], **raw["set"]}
    import json

    try:
        return sweep_config.parse(raw, json.dumps(raw, indent=1), raw["name"])
    except ConfigError as e:
        raise ConfigError(f"margin on condition {cond.name!r}: {e}") from None


def _run(sc, where, n_devices, bar):
    """Run one sweep config into ``where`` (resumed when there); its merged table."""
    from ..sweep import run as sweep_run
    from ..sweep.plan import make_plan

    plan = make_plan(sc)
    resume = os.path.exists(os.path.join(where, "plan.json"))
    sweep_run.prepare_dir(plan, where, resume, [])
    sweep_run.execute(plan, where, sweep_run.Runner(plan, n_devices), 0, 1, progress=False)
    if bar is not None:
        bar.update(plan.rollouts)
    return sweep_run.merge(plan, where).to_pydict()


def _judge(cfg, m: Margin, t: dict, law: str) -> dict:
    """``{value: (holds, p95 error with a diverged draw infinite)}`` of one law's rows."""
    key = m.key
    out = {}
    for v in sorted({x for x, c in zip(t[key], t["controller"]) if c == law}):
        rows = [i for i in range(len(t[key])) if t["controller"][i] == law and t[key][i] == v]
        e = np.array([np.inf if t["diverged"][i] or t["max_abs_error_ss"][i] is None else t["max_abs_error_ss"][i]
                      for i in rows], float)
        out[float(v)] = (bool(np.mean(e <= cfg.tolerance) >= m.share), p95_all(e))
    return out


def rollouts(cfg, m: Margin) -> int:
    """The most rollouts ``m``'s search can cost (the grid, then every bisection round)."""
    per = cfg.n_samples * len(cfg.table_entries) * len(m.on(cfg.conditions))
    return per * (len(m.grid()) + m.bisections)


def run(cfg, out: str, n_devices=None, progress=True) -> dict:
    """Every margin of ``cfg``: ``{entry: {condition: record}}`` for a ``[margin]`` table,
    ``{entry: {condition: {key: record}}}`` for a ``[[margin]]`` array, each record
    ``{"key", "value", "low", "high", "holds_at_low", "holds_at_high", "share", "direction",
    "search", "curve"}`` (:func:`search`)."""
    if not cfg.margin_array:
        return search(cfg, cfg.margins[0], os.path.join(out, DIR), n_devices, progress)
    res = {}
    for m in cfg.margins:
        for e, conds in search(cfg, m, os.path.join(out, DIR, m.key), n_devices, progress).items():
            for c, r in conds.items():
                res.setdefault(e, {}).setdefault(c, {})[m.key] = r
    return res


def records(cfg, M: dict) -> list:
    """``[(margin, {entry: {condition: record}})]`` from bench.json's ``margins``, either layout."""
    if not cfg.margin_array:
        return [(cfg.margins[0], M)]
    return [(m, {e: {c: r[m.key] for c, r in conds.items() if m.key in r} for e, conds in M.items()})
            for m in cfg.margins]


def search(cfg, m: Margin, root: str, n_devices=None, progress=True) -> dict:
    """``{entry: {condition: record}}`` for one margin, its sweeps under ``root``: the search of
    the module docstring."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=rollouts(cfg, m), unit="rollout", desc=f"margin {m.key}", dynamic_ncols=True)
    res = {}
    grid = m.grid()
    entries = cfg.table_entries
    for cond in m.on(cfg.conditions):
        judged = {}
        for g, sid, sc in cfg.sweeps(cond):
            laws = [law for law in sc.controllers if (law, g) in entries]
            if not laws:
                continue
            where = os.path.join(root, cond.name, sid, "grid")
            t = _run(margin_sweep(cfg, m, cond, laws, g, grid), where, n_devices, bar)
            for law in laws:
                judged[(law, g)] = _judge(cfg, m, t, law)
        for (law, g), curve in judged.items():
            for k in range(m.bisections):
                bracket = _bracket(m, curve)
                if bracket is None:
                    break
                mid = m.middle(*bracket)
                if mid is None or mid in curve:
                    break
                where = os.path.join(root, cond.name, f"{law}-{g}", f"bisection-{k}")
                t = _run(margin_sweep(cfg, m, cond, [law], g, [mid]), where, n_devices, bar)
                curve.update(_judge(cfg, m, t, law))
            res.setdefault(f"{law}/{g}", {})[cond.name] = summary(m, curve)
    if bar is not None:
        bar.close()
    return res


def _first_hold(m: Margin, curve: dict):
    """``(last failing, first holding)`` values, scanned from the end that should fail (the low
    end for ``min``, the high end for ``max``): the smallest (largest) value that holds, and the
    one before it. ``(None, None)`` where nothing holds; ``(None, v)`` where the scan's first
    value holds already."""
    vals = sorted(curve)
    order = vals if m.direction == "min" else vals[::-1]
    prev = None
    for v in order:
        if curve[v][0]:
            return prev, v
        prev = v
    return None, None


def _bracket(m: Margin, curve: dict):
    """The sorted bracket around the critical value; None where there is none to bisect."""
    a, b = _first_hold(m, curve)
    return None if a is None or b is None else tuple(sorted((a, b)))


def summary(m: Margin, curve: dict) -> dict:
    vals = sorted(curve)
    holds = {v: curve[v][0] for v in vals}
    fail, hold = _first_hold(m, curve)
    value, lo, hi = None, None, None
    if fail is not None and hold is not None:
        value = hold
        lo, hi = sorted((fail, hold))
    # Values past the first that holds (scanning from the end that should fail) that fail again:
    # the error need not be monotone in the key, and "at least X" must not hide them.
    past = [] if hold is None else [v for v in vals if not holds[v] and (v > hold if m.direction == "min" else v < hold)]
    return {"key": m.key, "value": value, "low": lo, "high": hi, "holds_at_low": holds[vals[0]],
            "holds_at_high": holds[vals[-1]], "fails_past": past, "share": m.share, "direction": m.direction,
            "search": [m.low, m.high], "curve": [{"value": v, "holds": holds[v], "p95_error": curve[v][1]}
                                               for v in vals]}
