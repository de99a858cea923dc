import json
import os
import signal
import subprocess
import sys
import time
import tomllib

import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy import stats as sps

from ehss_jax.bench import stats as S
from ehss_jax.cli import main

SWEEPS = os.path.join(os.path.dirname(__file__), "..", "sweeps")

# ------------------------------------------------------------------ statistics


def test_entry_statistics_against_independent_computations():
    rng = np.random.default_rng(1)
    n = 37
    cols = {"max_abs_error_ss": rng.lognormal(-6, 1, n), "rms_error": rng.lognormal(-7, 1, n),
            "control_effort": rng.random(n), "chattering": rng.random(n) * 50,
            "saturation_fraction": rng.random(n), "diverged": rng.random(n) < 0.15}
    cols["max_abs_error_ss"][cols["diverged"]] = np.inf
    tol = 0.003
    s = S.entry_stats(cols, tol)
    ok = ~cols["diverged"]
    v = np.sort(cols["max_abs_error_ss"][ok])
    cut = int(0.25 * v.size)
    assert np.isclose(s["max_abs_error_ss"]["iqm"], v[cut:v.size - cut].mean())
    assert np.isclose(s["max_abs_error_ss"]["median"], np.median(v))
    assert np.isclose(s["max_abs_error_ss"]["p95"], np.quantile(v, 0.95))
    assert s["diverged"] == int(cols["diverged"].sum())
    k = int(np.sum(ok & (cols["max_abs_error_ss"] <= tol)))
    # Wilson score interval, closed form.
    z = sps.norm.ppf(0.975)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert s["success"]["k"] == k
    assert np.isclose(s["success"]["low"], centre - half) and np.isclose(s["success"]["high"], centre + half)
    assert np.isclose(s["chattering"], np.median(cols["chattering"][ok]))


def test_paired_statistics_against_a_hand_count():
    a = np.array([1.0, 2.0, np.inf, 4.0, 0.5, np.inf, 3.0, 2.5])
    b = np.array([2.0, 1.0, 3.0, np.inf, 0.7, np.inf, 3.5, 2.0])
    r = S.paired(a, b)
    # a wins: 0, 4, 6 (and 3: b diverged); b wins: 1, 2, 7; 5 is a tie of two divergences.
    assert np.isclose(r["p_a_beats_b"], (4 + 0.5) / 8)
    assert r["low"] <= r["p_a_beats_b"] <= r["high"]
    # Signed ranks by hand: a diverged value ranks above every finite one.
    big = 1e6
    d = np.where(np.isfinite(a), a, big) - np.where(np.isfinite(b), b, big)
    d = d[d != 0]
    ranks = sps.rankdata(np.abs(d))
    w_plus, w_minus = ranks[d > 0].sum(), ranks[d < 0].sum()
    res = sps.wilcoxon(d)
    assert np.isclose(res.statistic, min(w_plus, w_minus))
    assert np.isclose(r["wilcoxon_p"], res.pvalue)


def test_bootstrap_interval_covers_the_true_win_probability():
    """a ~ N(0, 1), b ~ N(delta, 1) independent: P(a < b) = Phi(delta / sqrt 2)."""
    rng = np.random.default_rng(7)
    delta, n, reps = 0.5, 64, 200
    truth = sps.norm.cdf(delta / np.sqrt(2))
    hits = 0
    for i in range(reps):
        a, b = rng.normal(0, 1, n), rng.normal(delta, 1, n)
        r = S.paired(a, b, seed=i)
        hits += r["low"] <= truth <= r["high"]
    assert 0.88 <= hits / reps <= 0.99, hits / reps


# ------------------------------------------------------------------ the command

SMALL = """
name = "small-bench"
controllers = ["bs_tv", "smcd"]
n_samples = 3
seed = 7
tolerance = 0.004
chunk_size = 4

[gains]
bs_tv = {{ tuned = "{gains}" }}

[[condition]]
name = "const"
scenario = "fig4.6"
[condition.set]
"sim.ts" = 1e-4
"sim.t_final" = 0.2
[condition.sample."plant.dkl"]
dist = "uniform"
low = -2500.0
high = 2500.0
{more}"""

MORE = """
[[condition]]
name = "sine"
scenario = "fig4.6"
[condition.set]
"sim.ts" = 1e-4
"sim.t_final" = 0.2
"disturbance.kind" = "sine"
[condition.sample."disturbance.amplitude"]
dist = "uniform"
low = 0.0
high = 0.2

[[condition]]
name = "fast"
scenario = "fig4.10"
[condition.set]
"sim.ts" = 1e-4
"sim.t_final" = 0.2
"""

SWEEP = """
scenario = "fig4.6"
controllers = ["bs_tv", "smcd"]
n_samples = 3
seed = 7
tolerance = 0.004
chunk_size = 4
[set]
"sim.ts" = 1e-4
"sim.t_final" = 0.2
[sample."plant.dkl"]
dist = "uniform"
low = -2500.0
high = 2500.0
"""


def _write(tmp_path, more=""):
    (tmp_path / "g.toml").write_text('[set]\n"controller.lam_max" = 60.0\n"controller.eps1" = 2.0\n')
    p = tmp_path / "b.toml"
    p.write_text(SMALL.format(gains="g.toml", more=more))
    return p


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    p = _write(d)
    out = d / "out"
    assert main(["bench", str(p), "--out", str(out), "--no-progress"]) == 0
    return d, out


def test_each_condition_names_its_scenario_and_loop(bench_run):
    """bench.md says which loop each condition's numbers come from: the ideal one, or the
    profile with each value in effect and the hardware keys drawn."""
    from ehss_jax.bench.config import Condition
    from ehss_jax.bench.report import condition_line

    _, out = bench_run
    md = (out / "bench.md").read_text()
    assert md[md.index("### const"):].splitlines()[2] == (
        "Scenario `fig4.6`. Loop: the thesis's ideal one (a static valve, no delay, exact sensors).")
    drawn = {"plant.valve_bandwidth": {"dist": "uniform", "low": 80.0, "high": 300.0}}
    line = condition_line(Condition("t", "fig4.10", {"sim.delay": 2}, drawn, "typical"))
    assert line.startswith("Scenario `fig4.10`. Loop: the `typical` hardware profile: ")
    assert "`sim.delay` = 2 periods" in line and "`plant.valve_model` = second_order" in line
    assert "swept or drawn: `plant.valve_bandwidth`" in line and "`plant.valve_bandwidth` =" not in line


def test_bench_writes_its_outputs(bench_run):
    d, out = bench_run
    for f in ("bench.md", "bench.csv", "bench.tex", "bench.json", "results.parquet", "config.toml",
              "plots/box_const.png", "plots/win_matrix.png", "plots/profile.png"):
        assert (out / f).exists(), f
    j = json.load(open(out / "bench.json"))
    assert j["entries"] == ["bs_tv/thesis", "bs_tv/tuned", "smcd/thesis"]
    assert len(j["pairs"]) == 3
    assert tomllib.loads((out / "config.toml").read_text())["provenance"]["gains"]["bs_tv"]["tuned"]
    tex = (out / "bench.tex").read_text()
    assert r"\toprule" in tex and r"\bottomrule" in tex
    # It compiles as far as a text check can tell: balanced braces and environments.
    assert tex.count("{") == tex.count("}")
    for env in ("table", "tabular"):
        assert tex.count(rf"\begin{{{env}}}") == tex.count(rf"\end{{{env}}}") == 2
    # The at-a-glance row: each cell's median and success, recomputed from the rows with numpy.
    md = (out / "bench.md").read_text()
    head, row = [ln for ln in md[md.index("## At a glance"):].splitlines() if ln.startswith("| ")][:2]
    cols = [c.strip() for c in head.strip("|").split("|")][1:]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[0] == "const" and cols == j["entries"]
    t = pq.read_table(out / "results.parquet").to_pydict()
    for entry, cell in zip(cols, cells[1:]):
        law, gs = entry.split("/")
        rows = [i for i in range(len(t["gains"])) if t["controller"][i] == law and t["gains"][i] == gs]
        e = np.array([t["max_abs_error_ss"][i] for i in rows])
        ok = ~np.array([t["diverged"][i] for i in rows])
        success = np.mean(ok & (e <= 0.004))
        assert cell.split(" (")[0] == f"{1e3 * np.median(e[ok]):.2g} / {100 * success:.0f}", (entry, cell)


def test_bench_equals_sweep_row_for_row(bench_run, tmp_path):
    d, out = bench_run
    bench = pq.read_table(out / "results.parquet")
    b = bench.to_pydict()
    for gains, extra in (("thesis", []), ("tuned", ["--set-file", str(d / "g.toml")])):
        # A law's gain file goes with a sweep of that law alone (a key a listed law lacks is refused).
        (tmp_path / "s.toml").write_text(SWEEP if gains == "thesis" else
                                         SWEEP.replace('controllers = ["bs_tv", "smcd"]', 'controllers = ["bs_tv"]'))
        so = tmp_path / f"sweep-{gains}"
        assert main(["sweep", str(tmp_path / "s.toml"), "--out", str(so), "--no-progress", *extra]) == 0
        s = pq.read_table(so / "results.parquet").to_pydict()
        for ctrl in (["bs_tv", "smcd"] if gains == "thesis" else ["bs_tv"]):
            rows_b = [i for i in range(len(b["sample_id"])) if b["gains"][i] == gains and b["controller"][i] == ctrl]
            rows_s = [i for i in range(len(s["sample_id"])) if s["controller"][i] == ctrl]
            assert len(rows_b) == len(rows_s) == 3
            for m in ("sample_id", "plant.dkl", "rms_error", "max_abs_error_ss", "iae", "chattering"):
                assert [b[m][i] for i in rows_b] == [s[m][i] for i in rows_s], (gains, ctrl, m)


@pytest.mark.slow
def test_bench_resume_after_kill(tmp_path):
    p = _write(tmp_path, MORE)
    ref = tmp_path / "ref"
    assert main(["bench", str(p), "--out", str(ref), "--no-progress"]) == 0
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "ehss_jax.cli", "bench", str(p), "--out", str(out),
                             "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while proc.poll() is None and time.time() - t0 < 300:
        if len(list(out.glob("sweeps/*/*/chunks/*.parquet"))) >= 2:
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "results.parquet").exists()  # killed before the end
    done = subprocess.run([sys.executable, "-m", "ehss_jax.cli", "bench", "--resume", str(out), "--no-progress",
                           "--format", "pdf"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert pq.read_table(out / "results.parquet").equals(pq.read_table(ref / "results.parquet"))
    for f in ("win_matrix", "profile"):  # the figures in the format asked for, and only in it
        assert (out / "plots" / f"{f}.pdf").read_bytes()[:5] == b"%PDF-" and not (out / "plots" / f"{f}.png").exists()


BAD = [
    (lambda t: t.replace('name = "const"', 'name = "const"\ncolour = "red"'), "colour"),
    (lambda t: t.replace("bs_tv = { tuned", "smc = { tuned"), "gains.smc"),
    (lambda t: t[: t.index("[[condition]]")], "condition"),
]


@pytest.mark.parametrize("edit,needle", BAD)
def test_bad_bench_configs_are_refused(tmp_path, refused, edit, needle):
    p = _write(tmp_path)
    p.write_text(edit(p.read_text()))
    out = tmp_path / "out"
    refused(["bench", str(p), "--out", str(out), "--no-progress"], out, needle)


def test_a_gains_key_the_law_lacks_is_refused(tmp_path, capsys):
    p = _write(tmp_path)
    (tmp_path / "g.toml").write_text('[set]\n"controller.W1" = 60.0\n')  # an smcd gain, not bs_tv's
    assert main(["bench", str(p), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "controller.W1" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_shipped_bench_config_loads():
    from ehss_jax.bench.config import load
    from ehss_jax.bench.run import plans

    cfg = load(os.path.join(SWEEPS, "bench-smc-vs-backstepping.toml"))
    # 4 laws x (thesis, tuned, cmaes, smooth, smooth-cmaes), and each law's front of 8 points
    assert len(cfg.conditions) == 12 and len(cfg.table_entries) == 20
    assert len(cfg.entries) == 20 + 4 * 8 and set(cfg.fronts) == set(cfg.controllers)
    assert sum(p.rollouts for *_, p in plans(cfg)) == 12 * len(cfg.entries) * cfg.n_samples


def test_shipped_tune_bench_config_plans():
    from ehss_jax.bench.config import load
    from ehss_jax.bench.tune import parse

    cfg = load(os.path.join(SWEEPS, "bench-tune.toml"))
    bt = parse(cfg.tune, cfg)
    assert set(bt.configs) == set(cfg.controllers) and bt.method == "cmaes"
    assert all(len(v) == len(cfg.conditions) for v in bt.configs.values())


def test_dry_run_plans_and_estimates_and_writes_nothing(tmp_path, capsys):
    p = _write(tmp_path, MORE)
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["bench", str(p), "--out", str(out), "--dry-run"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert not out.exists()
    # 3 conditions x (bs_tv thesis, bs_tv tuned, smcd thesis) x 3 draws; 2e3 periods each.
    assert info["sweeps"] == 3 * 2 and info["rollouts"] == 3 * 3 * 3
    assert info["rollout_steps"] == info["rollouts"] * 2000
    # Three compiled structures per law: fig4.6 with a constant and with a sine disturbance,
    # and fig4.10's sine reference; the tuned gains share the thesis gains' programs.
    assert info["structures"] == 3 * 2
    assert 0 < info["estimated_s"] < 600


def test_the_dry_run_calibrates_each_structure_and_counts_each_sweeps_files(tmp_path, capsys, monkeypatch):
    """The estimate calibrates the first chunk of each compiled structure (here from known
    stand-ins: a sine disturbance ten times slower) and adds, per chunk, its steps at its
    structure's rate, per structure its compile time, and per sweep the measured cost of its
    files."""
    import ehss_jax.bench.cli as bench_cli
    import ehss_jax.sweep.run as run

    p = _write(tmp_path, MORE)
    seen = []

    def fake(runner, chunk=None):
        s = run.structure_of(runner.plan, chunk)
        seen.append(s)
        return (1e5, 3.0) if ("disturbance.kind", "sine") in s[1] else (1e6, 1.0)

    monkeypatch.setattr(run, "calibrate", fake)
    monkeypatch.setattr(bench_cli, "_sweep_overhead_s", lambda plan, n: 0.25)
    capsys.readouterr()
    assert main(["bench", str(p), "--dry-run"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert len(seen) == len(set(seen)) == info["structures"] == info["calibrated_structures"] == 6
    from ehss_jax.bench.config import load
    from ehss_jax.bench.run import plans

    ps = plans(load(str(p)))
    width = run.Runner(ps[0][3]).width
    want = 0.0
    for *_, plan in ps:
        for c in plan.chunks:
            slow = ("disturbance.kind", "sine") in run.structure_of(plan, c)[1]
            want += width * plan.n_steps[c.structural] / (1e5 if slow else 1e6)
    want += 2 * 3.0 + 4 * 1.0 + len(ps) * 0.25  # two laws on the sine condition; four other programs
    assert info["estimated_s"] == pytest.approx(want)
    assert info["sweep_overhead_s"] == 0.25 and info["calibration_rollout_steps_per_s"] == 1e5


# ------------------------------------------------------------------ fronts

FRONT_FILE = """[set]
{values}

[front]
metric = "chattering_valve"
reduce = "quantile"
level = 0.5
label = "q0.5(chattering_valve)"
point = "{point}"
limit = {limit}
sample_period_s = 0.0001
held_out_value = 0.0
"""

# Gain sets of two laws, as two hand-written fronts: the limits are labels only; the bench
# judges every set by its value on each condition's own draws.
FRONTS = {
    "bs_tv": {"1": '"controller.lam_max" = 20.0\n"controller.eps1" = 1.0', "10": '"controller.lam_max" = 80.0',
              "inf": '"controller.lam_max" = 200.0\n"controller.eps1" = 5.0'},
    "smcd": {"1": '"controller.W" = 1e6', "10": '"controller.W" = 3e7'},
}


def _write_fronts(d):
    for law, pts in FRONTS.items():
        fd = d / f"front-{law}"
        fd.mkdir()
        for lim, values in pts.items():
            point = "unconstrained" if lim == "inf" else lim
            (fd / f"gains-{point}.toml").write_text(FRONT_FILE.format(values=values, point=point, limit=lim))
    text = SMALL.format(gains="g.toml", more=MORE).replace(
        'bs_tv = {{ tuned = "{gains}" }}'.format(gains="g.toml"),
        'bs_tv = { tuned = "g.toml", front = "front-bs_tv" }\nsmcd = { front = "front-smcd/" }')
    (d / "g.toml").write_text('[set]\n"controller.lam_max" = 60.0\n"controller.eps1" = 2.0\n')
    p = d / "fb.toml"
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def front_bench(tmp_path_factory):
    d = tmp_path_factory.mktemp("fbench")
    p = _write_fronts(d)
    out = d / "out"
    assert main(["bench", str(p), "--out", str(out), "--no-progress"]) == 0
    return d, out


def test_best_law_per_budget_recomputed_from_the_results(front_bench):
    """An independent implementation from results.parquet: per condition and limit, every law's
    sets whose median chattering_valve (non-diverged draws) meets the limit, the lowest p95 of
    the error with a diverged draw infinite (ties: the median), and the win share of the best
    against the runner-up law."""
    d, out = front_bench
    j = json.load(open(out / "bench.json"))
    t = pq.read_table(out / "results.parquet").to_pydict()
    rows = {}
    for i in range(len(t["sample_id"])):
        rows.setdefault((t["condition"][i], t["controller"][i], t["gains"][i]), []).append(
            (t["sample_id"][i], t["diverged"][i], t["max_abs_error_ss"][i], t["chattering_valve"][i]))
    limits = [1.0, 10.0, np.inf]
    assert j["front_limits"] == [1.0, 10.0, None]  # JSON spells inf null
    got = {(r["condition"], r["limit"] if r["limit"] is not None else np.inf): r for r in j["best_per_budget"]}
    assert len(got) == 3 * len(limits)
    stat_all = {}
    for cond in ("const", "sine", "fast"):
        sets = {k[1:]: sorted(v) for k, v in rows.items() if k[0] == cond}
        stat = {}
        for (law, gs), v in sets.items():
            div = np.array([x[1] for x in v], bool)
            err = np.where(div, np.inf, [x[2] for x in v])
            chat = np.array([x[3] for x in v], float)[~div]
            value = np.median(chat) if chat.size else np.inf
            e = np.sort(err)
            pos = 0.95 * (e.size - 1)
            lo, hi = int(np.floor(pos)), int(np.ceil(pos))
            p95 = np.inf if not np.isfinite(e[hi]) else e[lo] + (pos - lo) * (e[hi] - e[lo])
            stat[(law, gs)] = (value, p95, np.median(err), err)
        stat_all[cond] = {k: v[3] for k, v in stat.items()}
        for lim in limits:
            best = {}
            for (law, gs), (value, p95, med, err) in stat.items():
                if value <= lim and (law not in best or (p95, med) < best[law][0]):
                    best[law] = ((p95, med), gs, err)
            ranked = sorted(best.items(), key=lambda kv: kv[1][0])
            r = got[(cond, lim)]
            assert r["n_laws_meeting"] == len(ranked)
            if not ranked:
                assert r["best"] is None
                continue
            assert (r["best"]["law"], r["best"]["gains"]) == (ranked[0][0], ranked[0][1][1])
            if len(ranked) > 1:
                a, b = ranked[0][1][2], ranked[1][1][2]
                share = np.mean(np.where(a < b, 1.0, np.where(a == b, 0.5, 0.0)))
                assert r["p_beats_runner_up"]["p"] == pytest.approx(share)
                assert r["p_beats_runner_up"]["low"] <= share <= r["p_beats_runner_up"]["high"]
    assert any(r["runner_up"] for r in j["best_per_budget"])  # the comparison branch ran
    # Front points stay out of the headline; they are in the fronts' figures.
    assert j["entries"] == ["bs_tv/thesis", "bs_tv/tuned", "smcd/thesis"]
    for cond in ("const", "sine", "fast"):
        assert (out / "plots" / f"fronts_{cond}.png").exists()
    md = (out / "bench.md").read_text()
    assert "Best law per budget" in md
    # A pick that fails the tolerance on most draws is marked failing, never bold.
    table = md[md.index("## Best law per budget"):]
    lines = [ln for ln in table[:table.index("\n\n", table.index("|---"))].splitlines() if ln.startswith("| ")][2:]
    for ln in lines:
        cells = [c.strip() for c in ln.strip("|").split("|")]
        lim = np.inf if cells[0] == "none" else float(cells[0])
        r = got[(cells[1], lim)]
        if r["best"] is None:
            continue
        err = stat_all[cells[1]][(r["best"]["law"], r["best"]["gains"])]
        holds = bool(np.mean(np.isfinite(err) & (err <= j["tolerance"])) > 0.5)
        sat = bool(r["best"].get("saturated"))
        assert cells[2].startswith("**") is (holds and not sat) and ("**failing**" in cells[2]) is (not holds), cells


def test_a_failing_pick_is_never_bold():
    from ehss_jax.bench.report import _best_cell

    p = {"law": "smc", "gains": "tuned", "success": 0.9, "saturated": False}
    assert _best_cell(p) == "**smc** (tuned)" and _best_cell(p, bold=False) == "smc (tuned)"
    assert _best_cell({**p, "saturated": True}) == "smc (tuned) sat."  # saturated: marked, never bold
    for share in (0.5, 0.1):
        cell = _best_cell({**p, "success": share})
        assert not cell.startswith("**") and "**failing**" in cell


def test_front_bench_resumes_without_its_front_folders(front_bench, tmp_path):
    import shutil

    d, out = front_bench
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    os.remove(copy / "bench.json")
    before = json.load(open(out / "bench.json"))["best_per_budget"]
    assert main(["bench", "--resume", str(copy), "--no-progress"]) == 0
    assert json.load(open(copy / "bench.json"))["best_per_budget"] == before


@pytest.mark.parametrize("files,needle", [
    ({}, "holds no gains-*.toml"),
    ({"gains-1.toml": '[set]\n"controller.W" = 1e6\n'}, "no whole [front] table"),
    ({"gains-1.toml": FRONT_FILE.format(values='"controller.W" = 1e6', point="1", limit="-1.0")}, "[front].limit"),
    ({"gains-1.toml": FRONT_FILE.format(values='"controller.W" = 1e6', point="1", limit="1.0"),
      "gains-2.toml": FRONT_FILE.format(values='"controller.W" = 1e7', point="2", limit="2.0").replace(
          "level = 0.5", "level = 0.9")}, "belongs to another front"),
])
def test_bad_front_folders_are_refused(tmp_path, refused, files, needle):
    fd = tmp_path / "fr"
    fd.mkdir()
    for name, text in files.items():
        (fd / name).write_text(text)
    text = SMALL.format(gains="g.toml", more="").replace('bs_tv = {{ tuned = "{gains}" }}'.format(gains="g.toml"),
                                                        'smcd = { front = "fr" }')
    (tmp_path / "b.toml").write_text(text)
    out = tmp_path / "out"
    refused(["bench", str(tmp_path / "b.toml"), "--out", str(out), "--no-progress"], out, needle)


# ------------------------------------------------------------------ --tune

TUNE_BENCH = """
name = "tune-bench"
controllers = ["smc", "bs_tv"]
n_samples = 4
seed = 9
chunk_size = 4

[tune]
method = "cmaes"
budget = 60
n_train = 3

[tune.params.smc."controller.W"]
low = 1e5
high = 1e9

[tune.params.bs_tv."controller.lam_max"]
low = 5.0
high = 500.0

[[tune.objective]]
metric = "rms_error"
reduce = "mean"

[[condition]]
name = "step"
scenario = "fig4.16-tv"
[condition.set]
"sim.ts" = 1e-4
"sim.t_final" = 0.1
[condition.sample."plant.dkl"]
dist = "uniform"
low = -2500.0
high = 2500.0

[[condition]]
name = "sine"
scenario = "fig4.10"
[condition.set]
"sim.ts" = 1e-4
"sim.t_final" = 0.1
[condition.sample."disturbance.amplitude"]
dist = "uniform"
low = 0.0
high = 0.2
"""


@pytest.mark.slow
def test_bench_tune_gives_every_law_the_same_budget_on_other_draws(tmp_path):
    from ehss_jax import runspec as R
    from ehss_jax.tune import run as tune_run

    counted = {}
    orig = tune_run.Tuner.deployed

    def deployed(self, us):
        counted[self.cfg.controller] = counted.get(self.cfg.controller, 0) + len(us) * self.n
        return orig(self, us)

    p = tmp_path / "t.toml"
    p.write_text(TUNE_BENCH)
    out = tmp_path / "out"
    tune_run.Tuner.deployed = deployed
    try:
        assert main(["bench", str(p), "--tune", "--out", str(out), "--no-progress"]) == 0
    finally:
        tune_run.Tuner.deployed = orig
    j = json.load(open(out / "bench.json"))
    laws = j["tuning"]["laws"]
    # Counted here, independently of the methods' own books: the search plus the two gain sets
    # the report evaluates on every condition (initial and tuned).
    for law, r in laws.items():
        assert counted[law] == r["cost"]["rollouts"] + r["cost"]["report_rollouts"], (law, counted, r["cost"])
        assert r["cost"]["fpe"] <= 60
    assert laws["smc"]["cost"]["fpe"] == pytest.approx(laws["bs_tv"]["cost"]["fpe"], rel=0.35)
    assert "smc/tuned" in j["entries"] and "bs_tv/tuned" in j["entries"]
    # The tuned set is what the tuning found, and what the bench ran.
    g = tomllib.load(open(out / "tuning" / "gains-smc.toml", "rb"))["set"]
    assert g == laws["smc"]["gains"]
    # No training draw is an evaluation draw.
    t = pq.read_table(out / "results.parquet").to_pydict()
    sampled = {"step": "plant.dkl", "sine": "disturbance.amplitude"}
    for cond, key in sampled.items():
        train = R.draw({key: {"dist": "uniform", "low": -2500.0 if key == "plant.dkl" else 0.0,
                              "high": 2500.0 if key == "plant.dkl" else 0.2}}, 9, 3, "train/")[key]
        evals = {v for c, v in zip(t["condition"], t[key]) if c == cond}
        assert len(evals) == 4 and not set(np.asarray(train).tolist()) & evals


@pytest.mark.parametrize("edit,flags,needle", [
    (lambda s: s.replace("[tune]\n", '[gains]\nsmc = { mine = "g.toml" }\n\n[tune]\n'), ["--tune"], "names a gain file"),
    (lambda s: s[:s.index("[tune]")] + s[s.index("[[condition]]"):], ["--tune"], "no [tune] table"),
    (lambda s: s, [], "without --tune"),
    (lambda s: s.replace('method = "cmaes"', 'method = "gradient"'), ["--tune"], "tune.method"),
    (lambda s: s.replace("budget = 60", "budget = -1"), ["--tune"], "tune.budget"),
    (lambda s: s.replace('[tune.params.bs_tv."controller.lam_max"]', '[tune.params.bs_tv."controller.W"]'),
     ["--tune"], "controller.W"),
])
def test_bad_tune_benches_are_refused(tmp_path, refused, edit, flags, needle):
    (tmp_path / "g.toml").write_text('[set]\n"controller.W" = 1e7\n')
    p = tmp_path / "t.toml"
    p.write_text(edit(TUNE_BENCH))
    out = tmp_path / "out"
    refused(["bench", str(p), *flags, "--out", str(out), "--no-progress"], out, needle)


def test_rank_by_objective_ranks_by_the_tuners_terms(tmp_path):
    """The headline's ranks recomputed from results.parquet: per condition, fewer diverged draws
    first, then mean(rms_error) + 2 x q0.9(max_abs_error_ss) over the non-diverged ones."""
    text = _write(tmp_path, MORE).read_text().replace('chunk_size = 4\n', 'chunk_size = 4\nrank_by = "objective"\n', 1)
    text += ('\n[tune]\n[[tune.objective]]\nmetric = "rms_error"\n\n[[tune.objective]]\nmetric = "max_abs_error_ss"\n'
             'reduce = "quantile"\nq = 0.9\nweight = 2.0\n')
    p = tmp_path / "r.toml"
    p.write_text(text)
    out = tmp_path / "out"
    assert main(["bench", str(p), "--out", str(out), "--no-progress"]) == 0
    j = json.load(open(out / "bench.json"))
    assert j["rank_by"] == "objective"
    t = pq.read_table(out / "results.parquet").to_pydict()
    for cond in j["conditions"]:
        key = {}
        for e in j["entries"]:
            law, gs = e.split("/")
            idx = [i for i in range(len(t["sample_id"])) if t["condition"][i] == cond and t["controller"][i] == law
                   and t["gains"][i] == gs]
            ok = [i for i in idx if not t["diverged"][i]]
            J = np.mean([t["rms_error"][i] for i in ok]) + 2 * np.quantile([t["max_abs_error_ss"][i] for i in ok], 0.9)
            key[e] = (len(idx) - len(ok), J)
        for e in j["entries"]:
            assert j["headline"][e]["ranks"][cond] == 1 + sum(key[o] < key[e] for o in key)
    assert "tuners' objective" in (out / "bench.md").read_text()
