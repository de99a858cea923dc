"""Results reproduce across refactors: reduced sweep, tune and bench configs
(``tests/golden/*.toml``) give the outputs the code gave before the shared run path
(``tests/golden/expected/``, written by the pre-refactor main, commit bf05f35). Metrics added
since (``ADDED``) are new columns; every column that existed is there, every non-float value
is unchanged and every float agrees to ``RTOL``.

Why a tolerance: the lean loop of issue 19 (shared leaves as scalars, the valve lag carried per
period) compiles to other float arithmetic (other fusions, FMA contractions, summation order),
so the numbers moved by round-off: at most 9e-14 relative on these configs, measured when the
tolerance was introduced. ``RTOL`` leaves four orders of margin and still fails on any change
of a model, a law or a metric's definition."""

import json
import os
import tomllib

import numpy as np
import pyarrow.parquet as pq
import pytest

from ehss_jax.cli import main

HERE = os.path.join(os.path.dirname(__file__), "golden")
EXPECTED = os.path.join(HERE, "expected")


ADDED = ("chattering_valve", "chattering_ss", "chattering_valve_ss")
RTOL = 1e-9


def _close(x, y, where=""):
    """``x == y``, floats to ``RTOL`` (NaN equal to NaN), in nested dicts and lists."""
    if isinstance(y, dict):
        assert isinstance(x, dict) and x.keys() == y.keys(), where
        for k in y:
            _close(x[k], y[k], f"{where}.{k}")
    elif isinstance(y, (list, tuple)):
        assert isinstance(x, (list, tuple)) and len(x) == len(y), where
        for i, (a, b) in enumerate(zip(x, y)):
            _close(a, b, f"{where}[{i}]")
    elif isinstance(y, float) and not isinstance(x, bool) and isinstance(x, (int, float)):
        if np.isnan(y):
            assert np.isnan(x), where
        else:
            assert x == pytest.approx(y, rel=RTOL, abs=0.0), where
    else:
        assert x == y, where


def _tables_equal(a, b):
    assert [c for c in a.column_names if c not in ADDED] == b.column_names
    for name in b.column_names:
        _close(a.column(name).to_pylist(), b.column(name).to_pylist(), name)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("golden")
    for cmd in ("sweep", "tune", "bench"):
        assert main([cmd, os.path.join(HERE, f"{cmd}.toml"), "--out", str(out / cmd), "--no-progress"]) == 0
    return out


def test_sweep_rows_reproduce(runs):
    _tables_equal(pq.read_table(runs / "sweep" / "results.parquet"),
                  pq.read_table(os.path.join(EXPECTED, "sweep-results.parquet")))
    got = json.load(open(runs / "sweep" / "summary.json"))
    want = json.load(open(os.path.join(EXPECTED, "sweep-summary.json")))
    # The paired rows gained their bootstrap interval (low, high) since.
    _close([{k: v for k, v in g.items() if k not in ("low", "high")} for g in got["paired"]], want["paired"], "paired")
    for g, w in zip(got["groups"], want["groups"], strict=True):
        _close({k: v for k, v in g["metrics"].items() if k not in ADDED}, w["metrics"], "metrics")
        _close({k: v for k, v in g.items() if k not in ("metrics", "saturated", "success_interval")},
               {k: v for k, v in w.items() if k != "metrics"}, "group")


def test_tune_gains_and_objectives_reproduce(runs):
    """The tuner changed on purpose after bf05f35 (a line search on the deployed law, budgets in
    forward-pass equivalents), so its expected files were rewritten by the commit that changed
    it; what the old code computed the same way (the initial gains' numbers, and the tuned
    gains' objective, which took the same steps here) still equals the old files."""
    for name, want in (("gains.toml", "tune-gains.toml"), ("gains-baseline.toml", "tune-gains-baseline.toml")):
        got = tomllib.load(open(runs / "tune" / name, "rb"))["set"]
        _close(got, tomllib.load(open(os.path.join(EXPECTED, want), "rb"))["set"], name)
    got = json.load(open(runs / "tune" / "tune.json"))
    want = json.load(open(os.path.join(EXPECTED, "tune.json")))
    old = json.load(open(os.path.join(EXPECTED, "tune-bf05f35.json")))
    for key in ("params", "objective", "selected_step", "paired_win_fraction"):
        _close(got[key], want[key], key)
    _close(got["objective"], old["objective"], "objective")
    _close(got["params"], old["params"], "params")
    for which in ("initial", "final"):
        _close({k: v for k, v in got["test_metrics"][which].items() if k in want["test_metrics"][which]
                or k not in ADDED}, want["test_metrics"][which], which)
        _close({k: v for k, v in got["test_metrics"][which].items() if k not in ADDED}, old["test_metrics"][which], which)
    # The baseline's gains agree to RTOL, but its held-out objective is the pure-sign law's at
    # lam_max = 200, eps1 = 10, where one ulp of lam_max moves it by 1.2 % (199.99999999999991:
    # 0.00046356, the next float up: 0.00046907, measured on this config): round-off is
    # amplified there, so that number can only agree to a few percent.
    _close(got["baseline"]["params"], want["baseline"]["params"], "baseline params")
    assert got["baseline"]["test_final"] == pytest.approx(want["baseline"]["test_final"], rel=0.05)
    h, hw = pq.read_table(runs / "tune" / "history.parquet"), pq.read_table(os.path.join(EXPECTED, "tune-history.parquet"))
    for col in hw.column_names:
        if col != "wall_s":
            _close(h.column(col).to_pylist(), hw.column(col).to_pylist(), col)


def test_bench_rows_and_tables_reproduce(runs):
    _tables_equal(pq.read_table(runs / "bench" / "results.parquet"),
                  pq.read_table(os.path.join(EXPECTED, "bench-results.parquet")))
    # Every line the old bench.md had is there, in order; the lines added since (best-set pairs,
    # gain sets, warnings) sit between them.
    # The per-condition tables' effort columns were rewritten since (saturation in % of periods
    # with its flag; tests/test_saturation.py checks them against the rows), so those rows
    # compare on their errors, success and effort; the first paragraph on what it had.
    got = iter(_md_key(g) for g in open(runs / "bench" / "bench.md").read().splitlines())
    for line in open(os.path.join(EXPECTED, "bench.md")).read().splitlines():
        key = _md_key(line)
        assert any(g == key or key.startswith("^") and g.startswith(key) for g in got), line


def _md_key(line: str) -> str:
    cells = line.strip("|").split("|")
    if line.startswith("|") and len(cells) in (8, 9):
        return "|".join(cells[:5])
    if " paired draws (seed " in line:
        return "^" + line
    return line
