"""A sweep's report material: summary.csv, summary.tex, the Wilson intervals on success and the
bootstrap intervals on the pooled paired shares, each recomputed from results.parquet."""

import csv
import io
import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy import stats as sps

from ehss_jax.cli import main

CFG = """
scenario = "fig4.6"
controllers = ["bs_tv", "smc"]
n_samples = 6
tolerance = 0.04
[set]
"sim.t_final" = 0.2
[grid]
"plant.u_max" = [0.005, 0.05]
[sample."plant.dkl"]
dist = "uniform"
low = -2500.0
high = 2500.0
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweeprep")
    (d / "s.toml").write_text(CFG)
    out = d / "out"
    assert main(["sweep", str(d / "s.toml"), "--out", str(out), "--no-progress"]) == 0
    return out


def _groups(out):
    t = pq.read_table(out / "results.parquet").to_pydict()
    g = {}
    for i in range(len(t["controller"])):
        g.setdefault((t["controller"][i], t["plant.u_max"][i]), []).append(i)
    return t, g


def _wilson(k, n, z=sps.norm.ppf(0.975)):
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return c - h, c + h


def test_summary_csv_recomputed_from_the_rows(run):
    t, groups = _groups(run)
    rows = list(csv.DictReader(io.StringIO((run / "summary.csv").read_text())))
    assert len(rows) == len(groups) == 4
    successes = set()
    for r in rows:
        idx = groups[(r["controller"], float(r["plant.u_max"]))]
        e = np.array([t["max_abs_error_ss"][i] for i in idx])
        div = np.array([t["diverged"][i] for i in idx])
        k = int(np.sum((e <= 0.04) & ~div))
        successes.add(k)
        assert float(r["success"]) == pytest.approx(k / len(idx))
        lo, hi = _wilson(k, len(idx))
        assert float(r["success_low"]) == pytest.approx(max(lo, 0.0), abs=1e-12)
        assert float(r["success_high"]) == pytest.approx(min(hi, 1.0), abs=1e-12)
        assert float(r["max_abs_error_ss_median"]) == pytest.approx(np.median(e[~div]))
        assert float(r["max_abs_error_ss_q0.95"]) == pytest.approx(np.quantile(e[~div], 0.95))
        sat = np.median([t["saturation_fraction"][i] for i in idx])
        assert r["saturated"] == str(int(sat > 0.05))
    assert len(successes) > 1  # the tolerance splits the groups: the interval is not one constant


def test_summary_tex_has_every_group(run):
    tex = (run / "summary.tex").read_text()
    assert tex.count("{") == tex.count("}") and r"\label{tab:s-summary}" in tex
    body = tex[tex.index(r"\midrule"):tex.index(r"\bottomrule")]
    assert body.count(r"\\") == 4 and body.count(r"$^\dagger$") == 1  # smc at 5 mA saturates


def test_pooled_pairs_carry_a_bootstrap_interval(run):
    t, groups = _groups(run)
    s = json.load(open(run / "summary.json"))
    (p,) = s["paired_pooled"]
    a, b = [], []
    for u in (0.005, 0.05):
        for law, acc in ((p["a"], a), (p["b"], b)):
            idx = sorted(groups[(law, u)], key=lambda i: t["sample_id"][i])
            acc += [np.inf if t["diverged"][i] else t["max_abs_error_ss"][i] for i in idx]
    a, b = np.array(a), np.array(b)
    share = np.mean(np.where(a < b, 1.0, np.where(a == b, 0.5, 0.0)))
    assert p["p_a_beats_b"] == pytest.approx(share) and p["low"] <= share <= p["high"]
    md = (run / "summary.md").read_text()
    word = "A better" if p["low"] > 0.5 else "B better" if p["high"] < 0.5 else "no difference"
    assert f"| {p['a']} | {p['b']} | {share:.2f} [{p['low']:.2f}, {p['high']:.2f}] | {word} |" in md
    for c in s["paired"]:
        assert c["low"] <= c["fraction_a_beats_b"] <= c["high"]
