"""Saturation as a first-class result: the flag in sweep and bench tables, recomputed from the
results tables; the tuners' warnings; the ``max_saturation`` shorthand."""

import csv
import io
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from ehss_jax import checks
from ehss_jax.cli import main
from ehss_jax.errors import ConfigError

# smc at u_max = 5 mA on fig4.6 saturates in about three quarters of the periods; bs_tv never
# does, and neither law does at the default 50 mA: the flag must tell them apart.
BENCH = """
name = "sat"
controllers = ["bs_tv", "smc"]
n_samples = 3
seed = 3
chunk_size = 8
{extra}

[[condition]]
name = "tight"
scenario = "fig4.6"
[condition.set]
"sim.t_final" = 0.2
"plant.u_max" = 0.005
[condition.sample."plant.dkl"]
dist = "uniform"
low = -2500.0
high = 2500.0

[[condition]]
name = "wide"
scenario = "fig4.6"
[condition.set]
"sim.t_final" = 0.2
[condition.sample."plant.dkl"]
dist = "uniform"
low = -2500.0
high = 2500.0
"""


def test_saturated_is_the_median_over_the_live_rollouts():
    v = np.array([0.9, 0.01, 0.02, 0.9, 0.9])
    div = np.array([True, False, False, True, False])
    assert checks.saturated(v, div, 0.05) is False  # median of 0.01, 0.02, 0.9
    assert checks.saturated(v, None, 0.05) is True  # median of all five: 0.9
    assert checks.saturated(v, div, 0.01) is True
    assert checks.saturated([0.5, 0.5], [True, True]) is False  # nothing live
    assert checks.saturated([0.05, 0.05, 0.05]) is False  # at the share: not above it
    for bad in (0, -0.1, 1.5, True, "0.1"):
        with pytest.raises(ConfigError, match="saturated_share"):
            checks.saturation_share(bad)


def test_simulate_warns_when_the_valve_sits_on_its_limit(capsys):
    """``ehss simulate`` has no table to flag "sat." in: smc at u_max = 5 mA on fig4.6 (about
    three quarters of the periods saturated) warns with its own share, read here from its
    JSON; at the default 50 mA (no saturation) it does not."""
    args = ["simulate", "fig4.6", "--set", "sim.t_final=0.2", "--set", "controller.kind=smc", "--json"]
    capsys.readouterr()
    assert main(args + ["--set", "plant.u_max=0.005"]) == 0
    out = capsys.readouterr()
    share = json.loads(out.out)["metrics"]["saturation_fraction"]
    lines = [w for w in out.err.splitlines() if "saturated on" in w]
    assert 0.5 < share < 1 and lines == [f"ehss: warning: the valve saturated on {100 * share:.3g} % of the sample "
                                         'periods (sweep and bench tables flag "sat." past 5 %): the law acts '
                                         "bang-bang there, so its error, effort and chattering are set by the "
                                         "valve's limit"]
    assert main(args) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["metrics"]["saturation_fraction"] <= 0.05 and "saturated on" not in out.err


def test_a_batch_names_how_many_rollouts_saturate():
    m = {"saturation_fraction": np.array([0.9, 0.01, 0.7, 0.8]), "diverged": np.array([False, False, False, True])}
    assert checks.saturation_warnings(m) == [
        '2 of 3 rollouts: the valve saturated on 80 % of the sample periods (median) (sweep and bench tables flag '
        '"sat." past 5 %): the law acts bang-bang there, so its error, effort and chattering are set by the '
        "valve's limit"]
    assert checks.saturation_warnings({"saturation_fraction": [0.05], "diverged": [False]}) == []


@pytest.fixture(scope="module")
def sat_bench(tmp_path_factory):
    d = tmp_path_factory.mktemp("satbench")
    p = d / "b.toml"
    p.write_text(BENCH.format(extra=""))
    out = d / "out"
    assert main(["bench", str(p), "--out", str(out), "--no-progress"]) == 0
    return out


def _flags_from_parquet(out, share=checks.SATURATED_SHARE):
    t = pq.read_table(out / "results.parquet").to_pydict()
    flags, medians = {}, {}
    for c in ("tight", "wide"):
        for law in ("bs_tv", "smc"):
            rows = [i for i in range(len(t["condition"])) if t["condition"][i] == c and t["controller"][i] == law]
            s = np.array([t["saturation_fraction"][i] for i in rows], float)
            ok = ~np.array([t["diverged"][i] for i in rows], bool)
            medians[(c, f"{law}/thesis")] = float(np.median(s[ok]))
            flags[(c, f"{law}/thesis")] = bool(np.median(s[ok]) > share)
    return flags, medians


def test_bench_flags_saturated_entries_in_every_table(sat_bench):
    out = sat_bench
    flags, medians = _flags_from_parquet(out)
    assert any(flags.values()) and not all(flags.values()), flags  # the check can fail both ways
    j = json.load(open(out / "bench.json"))
    for (c, e), f in flags.items():
        assert j["per_condition"][c][e]["saturated"] is f, (c, e)
    md = (out / "bench.md").read_text()
    # The per-condition tables: the saturation column in % of periods, flagged.
    for c in ("tight", "wide"):
        sec = md[md.index(f"### {c}"):]
        sec = sec[:sec.index("\n\n", sec.index("|---"))]
        for row in [ln for ln in sec.splitlines() if ln.startswith("| ") and "/" in ln.split("|")[1]]:
            cells = [x.strip() for x in row.strip("|").split("|")]
            e, sat = cells[0], cells[7]
            assert sat.startswith(f"{100 * medians[(c, e)]:.2g} %"), (c, e, sat)
            assert ("**saturated**" in sat) is flags[(c, e)], (c, e, sat)
    # The headline marks a flagged entry's rank on that condition, and only there.
    head = md[md.index("## Headline"):]
    for row in [ln for ln in head.splitlines() if ln.startswith("| ") and "/" in ln.split("|")[1]][:2]:
        cells = [x.strip() for x in row.strip("|").split("|")]
        for c, cell in zip(("tight", "wide"), cells[1:3]):
            assert cell.endswith("sat.") is flags[(c, cells[0])], (c, cells[0], cell)
    rows = list(csv.DictReader(io.StringIO((out / "bench.csv").read_text())))
    for r in rows:
        if r["table"] == "entry":
            assert r["saturated"] == str(int(flags[(r["condition"], r["entry"])])), r
    tex = (out / "bench.tex").read_text()
    marked = sum(line.count(r"$^\dagger$") for line in tex.splitlines() if " & " in line)
    assert marked == 2 * sum(flags.values())  # once in the rank table, once in its condition's table


def test_a_stated_share_moves_the_flag(sat_bench, tmp_path):
    """``saturated_share`` is the stated share: above every median nothing is flagged."""
    flags, medians = _flags_from_parquet(sat_bench)
    share = min(1.0, 1.5 * max(medians.values()))
    p = tmp_path / "b.toml"
    p.write_text(BENCH.format(extra=f"saturated_share = {share!r}"))
    out = tmp_path / "out"
    assert main(["bench", str(p), "--out", str(out), "--no-progress"]) == 0
    j = json.load(open(out / "bench.json"))
    assert not any(j["per_condition"][c][e]["saturated"] for c in j["per_condition"] for e in j["entries"])
    assert j["saturated_share"] == share


def test_sweep_summary_flags_saturation(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("""
scenario = "fig4.6"
controllers = ["smc"]
n_samples = 2
[set]
"sim.t_final" = 0.2
[grid]
"plant.u_max" = [0.005, 0.05]
""")
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--no-progress"]) == 0
    t = pq.read_table(out / "results.parquet").to_pydict()
    s = json.load(open(out / "summary.json"))
    seen = set()
    for g in s["groups"]:
        rows = [i for i in range(len(t["plant.u_max"])) if t["plant.u_max"][i] == g["point"]["plant.u_max"]]
        med = float(np.median([t["saturation_fraction"][i] for i in rows]))
        assert g["saturated"] is (med > 0.05)
        seen.add(g["saturated"])
    assert seen == {True, False}
    md = (out / "summary.md").read_text()
    worst = md[md.index("## Worst case"):]
    rows = [ln for ln in worst.splitlines() if ln.startswith("| plant.u_max")]
    assert "**saturated**" in rows[0] and "**saturated**" not in rows[1]


def test_max_saturation_is_a_constraint_on_the_mean_share(tmp_path):
    from ehss_jax.tune import config as C

    base = {"scenario": "fig4.6", "controller": "smc", "n_train": 2, "n_test": 2,
            "set": {"sim.t_final": 0.1},
            "tune": {"method": "cmaes", "budget": 8, "baseline": "none",
                     "params": {"controller.W": {"low": 1e5, "high": 1e9}},
                     "objective": [{"metric": "rms_error"}], "max_saturation": 0.1}}
    cfg = C.parse(base, "", "t")
    (c,) = cfg.constraints
    assert (c.metric, c.reduce, c.max) == ("saturation_fraction", "mean", 0.1)
    for bad in (0, 1.5, "x", True):
        base["tune"]["max_saturation"] = bad
        with pytest.raises(ConfigError, match="tune.max_saturation"):
            C.parse(base, "", "t")


def test_tuners_warn_when_the_tuned_gains_saturate_more():
    from ehss_jax.tune.run import saturation_warnings

    tm = lambda i, f: {"initial": {"saturation_fraction": {"median": i}},  # noqa: E731
                       "final": {"saturation_fraction": {"median": f}}}
    assert saturation_warnings(tm(0.01, 0.3))  # above 5 % and above the initial share
    assert not saturation_warnings(tm(0.5, 0.3))  # saturated, but less than at the start
    assert not saturation_warnings(tm(0.0, 0.05))  # at the share, not above
    assert saturation_warnings(tm(0.0, 0.06), share=0.05) and not saturation_warnings(tm(0.0, 0.06), share=0.1)


def test_bench_tune_warns_on_bounds_and_saturation():
    from ehss_jax.bench.tune import BenchTune, tuning_warnings
    from ehss_jax.tune.config import Param

    class Cfg:
        params = (Param("controller.W", 1e5, 1e9, "log", 1e7), Param("controller.phi", 0.0, 1.0, "linear", 0.1))

    bt = BenchTune("cmaes", 10, 2, "mean", 0.25, {}, [], {"smc": [Cfg]})
    S = {"saturated_share": 0.05, "per_condition": {
        "a": {"smc/tuned": {"saturated": True, "saturation_fraction": 0.9},
              "smc/thesis": {"saturated": False, "saturation_fraction": 0.01}},
        "b": {"smc/tuned": {"saturated": True, "saturation_fraction": 0.4},
              "smc/thesis": {"saturated": True, "saturation_fraction": 0.6}}}}
    w = tuning_warnings(bt, {"smc": {"gains": {"controller.W": 1e9, "controller.phi": 0.3}}}, S)
    assert len(w) == 2
    assert "controller.W ended on a bound" in w[0]
    assert "a 90 % against 1 %" in w[1] and "b " not in w[1]
    assert tuning_warnings(bt, {"smc": {"gains": {"controller.W": 1e7, "controller.phi": 0.3}}},
                           {**S, "per_condition": {"b": S["per_condition"]["b"]}}) == []
