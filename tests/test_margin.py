"""A bench's ``[margin]``: the critical valve bandwidth of a law on a condition with one fixed
draw equals a bisection computed here with the simulator alone."""

import json
import math

import pytest

from ehss_jax.cli import main
from ehss_jax.closed_loop import simulate
from ehss_jax.scenarios import build

SET = {"sim.ts": 1e-4, "sim.t_final": 1.0, "plant.valve_model": "second_order", "controller.kind": "bs_tv"}
TOL = 0.005
BENCH = f"""
name = "margin"
controllers = ["bs_tv"]
n_samples = 2
seed = 1
tolerance = {TOL}

[margin]
key = "plant.valve_bandwidth"
low = 20.0
high = 640.0
points = 6
bisections = 5
direction = "min"

[[condition]]
name = "fixed"
scenario = "fig4.16-tv"
[condition.set]
"sim.ts" = 1e-4
"sim.t_final" = 1.0
"plant.valve_model" = "second_order"
"""


def _holds(bw):
    m = simulate(build("fig4.16-tv", {**SET, "plant.valve_bandwidth": bw}), warn=False)
    return not bool(m.diverged) and float(m.max_abs_error_ss) <= TOL


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    d = tmp_path_factory.mktemp("margin")
    (d / "b.toml").write_text(BENCH)
    out = d / "out"
    assert main(["bench", str(d / "b.toml"), "--out", str(out), "--no-progress"]) == 0
    return out


def test_the_critical_bandwidth_equals_an_independent_bisection(bench):
    r = json.load(open(bench / "bench.json"))["margins"]["bs_tv/thesis"]["fixed"]
    assert r["key"] == "plant.valve_bandwidth" and r["direction"] == "min"
    assert not r["holds_at_low"]
    # By hand: the error falls with the bandwidth up to about 320 Hz here (it rises again past
    # 5 mm at 640 Hz: the search reports the smallest value that holds, scanning up from the low
    # end); bisect its crossing of the tolerance.
    assert not r["holds_at_high"] and not _holds(640.0)
    assert r["fails_past"] == [640.0]  # named, not hidden behind "at least"
    lo, hi = 20.0, 320.0
    assert not _holds(lo) and _holds(hi)
    for _ in range(30):
        mid = math.sqrt(lo * hi)
        lo, hi = (lo, mid) if _holds(mid) else (mid, hi)
    assert r["low"] <= hi * (1 + 1e-6) and lo * (1 - 1e-6) <= r["high"], (r, lo, hi)
    assert _holds(r["value"]) and not _holds(r["low"])
    # Five bisections of a six-point log grid over a factor of 32: a bracket of 2^(1/32) or less.
    assert r["high"] / r["low"] <= 2.0 ** (1 / 32) * (1 + 1e-9)
    md = (bench / "bench.md").read_text()
    assert "## Margin on `plant.valve_bandwidth`" in md and f"at least {r['value']:.4g} Hz" in md
    assert "fails again at 640 Hz" in md
    assert (bench / "plots" / "margin_fixed.png").exists()


def test_dry_run_counts_the_margin(tmp_path, capsys):
    (tmp_path / "b.toml").write_text(BENCH)
    assert main(["bench", str(tmp_path / "b.toml"), "--dry-run"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["margin_rollouts_at_most"] == 2 * 1 * 1 * (6 + 5)
    assert info["estimated_s"] > info["margin_estimated_s"] > 0


@pytest.mark.parametrize("edit,needle", [
    (lambda s: s.replace('direction = "min"', 'direction = "up"'), "margin.direction"),
    (lambda s: s.replace('key = "plant.valve_bandwidth"', 'key = "controller.lam_max"'), "margin.key"),
    (lambda s: s.replace("low = 20.0", "low = 700.0"), "low"),
    (lambda s: s.replace("points = 6", "points = 1"), "margin.points"),
    (lambda s: s + '[condition.sample."plant.valve_bandwidth"]\ndist = "uniform"\nlow = 80.0\nhigh = 300.0\n',
     "drawn by condition"),
    (lambda s: s.replace('key = "plant.valve_bandwidth"', 'key = "sim.delay"').replace("low = 20.0", "low = 0.5"),
     "an integer"),
])
def test_bad_margins_are_refused(tmp_path, refused, edit, needle):
    (tmp_path / "b.toml").write_text(edit(BENCH))
    refused(["bench", str(tmp_path / "b.toml"), "--out", str(tmp_path / "out")], tmp_path / "out", needle)


TWO = BENCH.replace("[margin]", "[[margin]]").replace("bisections = 5\ndirection = \"min\"\n", """bisections = 5
direction = "min"

[[margin]]
key = "sim.delay"
low = 0
high = 6
points = 7
bisections = 0
direction = "max"
""")


def test_a_margin_array_searches_each_key(tmp_path):
    """``[[margin]]``: a bandwidth and a delay in one bench, each record under its key; the
    delay's critical value is the largest delay that holds, found here by simulating each."""
    (tmp_path / "b.toml").write_text(TWO)
    out = tmp_path / "out"
    assert main(["bench", str(tmp_path / "b.toml"), "--out", str(out), "--no-progress"]) == 0
    r = json.load(open(out / "bench.json"))["margins"]["bs_tv/thesis"]["fixed"]
    assert set(r) == {"plant.valve_bandwidth", "sim.delay"}
    assert r["plant.valve_bandwidth"]["key"] == "plant.valve_bandwidth"
    d = r["sim.delay"]
    assert d["key"] == "sim.delay" and d["direction"] == "max"

    def holds(n):
        m = simulate(build("fig4.16-tv", {**SET, "sim.delay": n}), warn=False)
        return not bool(m.diverged) and float(m.max_abs_error_ss) <= TOL

    ok = [n for n in range(7) if holds(n)]
    assert [p["value"] for p in d["curve"] if p["holds"]] == [float(n) for n in ok]
    if ok and max(ok) < 6:
        assert d["value"] == max(ok) and d["high"] == max(ok) + 1
    md = (out / "bench.md").read_text()
    assert "## Margin on `plant.valve_bandwidth`" in md and "## Margin on `sim.delay`" in md
    assert (out / "plots" / "margin_fixed_sim.delay.png").exists()
    assert (out / "plots" / "margin_fixed_plant.valve_bandwidth.png").exists()


@pytest.mark.parametrize("text,needle", [
    (TWO.replace('key = "sim.delay"', 'key = "plant.valve_bandwidth"').replace("low = 0\n", "low = 1\n"),
     "searched twice"),
    (BENCH.split("[margin]")[0] + "margin = []\n\n[[condition]]" + BENCH.split("[[condition]]")[1], "empty array"),
])
def test_bad_margin_arrays_are_refused(tmp_path, refused, text, needle):
    (tmp_path / "b.toml").write_text(text)
    refused(["bench", str(tmp_path / "b.toml"), "--out", str(tmp_path / "out")], tmp_path / "out", needle)
