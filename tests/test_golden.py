"""Results reproduce across refactors: reduced sweep, tune and bench configs
(``tests/golden/*.toml``) give the outputs the code gave before the shared run path
(``tests/golden/expected/``, written by the pre-refactor main, commit bf05f35). Metrics added
since (``ADDED``) are new columns; every column and number that existed is unchanged."""

import json
import os
import tomllib

import numpy as np
import pyarrow.parquet as pq
import pytest

from ehss_jax.cli import main

HERE = os.path.join(os.path.dirname(__file__), "golden")
EXPECTED = os.path.join(HERE, "expected")


ADDED = ("chattering_valve",)


def _tables_equal(a, b):
    assert [c for c in a.column_names if c not in ADDED] == b.column_names
    for name in b.column_names:
        x, y = a.column(name).to_pylist(), b.column(name).to_pylist()
        assert x == y, name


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
    assert got["paired"] == want["paired"]
    for g, w in zip(got["groups"], want["groups"], strict=True):
        assert {k: v for k, v in g["metrics"].items() if k not in ADDED} == w["metrics"]
        assert {k: v for k, v in g.items() if k != "metrics"} == {k: v for k, v in w.items() if k != "metrics"}


def test_tune_gains_and_objectives_reproduce(runs):
    """The tuner changed on purpose after bf05f35 (a line search on the deployed law, budgets in
    forward-pass equivalents), so its expected files were rewritten by the commit that changed
    it; what the old code computed the same way (the initial gains' numbers, and the tuned
    gains' objective, which took the same steps here) still equals the old files."""
    for name, want in (("gains.toml", "tune-gains.toml"), ("gains-baseline.toml", "tune-gains-baseline.toml")):
        got = tomllib.load(open(runs / "tune" / name, "rb"))["set"]
        assert got == tomllib.load(open(os.path.join(EXPECTED, want), "rb"))["set"], name
    got = json.load(open(runs / "tune" / "tune.json"))
    want = json.load(open(os.path.join(EXPECTED, "tune.json")))
    old = json.load(open(os.path.join(EXPECTED, "tune-bf05f35.json")))
    for key in ("params", "objective", "selected_step", "paired_win_fraction"):
        assert got[key] == want[key], key
    assert got["objective"] == old["objective"] and got["params"] == old["params"]
    for which in ("initial", "final"):
        assert got["test_metrics"][which] == want["test_metrics"][which]
        assert {k: v for k, v in got["test_metrics"][which].items() if k not in ADDED} == old["test_metrics"][which]
    assert got["baseline"]["test_final"] == want["baseline"]["test_final"]
    h, hw = pq.read_table(runs / "tune" / "history.parquet"), pq.read_table(os.path.join(EXPECTED, "tune-history.parquet"))
    for col in hw.column_names:
        if col != "wall_s":
            np.testing.assert_array_equal(np.asarray(h.column(col).to_pylist(), dtype=object),
                                          np.asarray(hw.column(col).to_pylist(), dtype=object), err_msg=col)


def test_bench_rows_and_tables_reproduce(runs):
    _tables_equal(pq.read_table(runs / "bench" / "results.parquet"),
                  pq.read_table(os.path.join(EXPECTED, "bench-results.parquet")))
    # Every line the old bench.md had is there, in order; the lines added since (best-set pairs,
    # gain sets, warnings) sit between them.
    got = iter(open(runs / "bench" / "bench.md").read().splitlines())
    for line in open(os.path.join(EXPECTED, "bench.md")).read().splitlines():
        assert any(g == line for g in got), line
