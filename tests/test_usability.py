"""What a first-time user tripped on: a tuner that fails loudly or not at all, a verdict
with its interval and its terms."""

import dataclasses
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
import pytest

from ehss_jax.tune.config import TRAIN, parse
from ehss_jax.tune.run import Tuner

WORST = """
scenario = "fig4.10"
controller = "bs_tv"
seed = 4
n_train = 6
n_test = 4
[set]
"sim.ts" = 1e-4
"sim.t_final" = 0.1
[sample."plant.dkl"]
dist = "uniform"
low = -2500.0
high = 2500.0
[tune]
method = "gradient"
steps = 2
phi_train = [1e6, 2e5]
gradient = "forward"
[tune.params."controller.lam_max"]
low = 5.0
high = 200.0
[tune.params."controller.eps1"]
low = 0.1
high = 10.0
[[tune.objective]]
metric = "max_abs_error_ss"
reduce = "{reduce}"
"""


def _cfg(reduce="max"):
    text = WORST.format(reduce=reduce)
    return parse(tomllib.loads(text), text)


def test_a_worst_case_objective_keeps_its_gradient():
    """Only the worst draw carries the gradient of a max; the outlier rule used to judge it against
    the median of all contributions (0) and drop it, leaving a zero gradient at every step."""
    tu = Tuner(_cfg("max"))
    b, real, _ = tu.problem.batch(TRAIN)
    phis = tu.phis(0)
    u = jnp.asarray([0.4, 0.5])
    g = jax.jit(tu.problem.value_and_grad)(u, b, real, phis).g
    assert np.linalg.norm(g) > 0
    h = 1e-5
    E = np.eye(2)
    Jm, _ = tu.evaluate(np.concatenate([u + h * E, u - h * E]), b, real, phis)
    g_fd = (np.asarray(Jm[:2]) - np.asarray(Jm[2:])) / (2 * h)
    assert np.allclose(g, g_fd, rtol=1e-3), (g, g_fd)


@pytest.fixture(scope="module")
def stuck_run(tmp_path_factory):
    """A run that cannot move: a step of 1e-20 of the box leaves u bit for bit where it is."""
    from ehss_jax.tune.run import tune

    cfg = dataclasses.replace(_cfg("mean"), learning_rate=1e-20, phi_train={})
    out = tmp_path_factory.mktemp("stuck")
    return tune(cfg, str(out), progress=False), out


def test_tuned_equal_to_initial_is_reported_as_no_better_gains(stuck_run):
    r, out = stuck_run
    assert r["verdict"]["no_better_gains"]
    assert any("no better gains were found" in w for w in r["warnings"])
    md = (out / "tune.md").read_text()
    assert "No better gains were found" in md and "Tuned beats initial on" not in md


def test_a_pure_sign_law_trained_without_a_boundary_layer_is_warned(stuck_run):
    r, _ = stuck_run
    assert r["verdict"]["trained_on_pure_sign"] == ["controller.phi"]
    assert any("controller.phi = 0 (the pure sign)" in w for w in r["warnings"])


def test_the_verdict_has_an_interval_and_the_terms(stuck_run):
    r, out = stuck_run
    v = r["verdict"]
    pw = v["paired_win"]
    assert 0 <= pw["low"] <= pw["fraction"] <= pw["high"] <= 1
    # Equal gains tie on every draw: one half each under the one paired rule.
    assert pw["fraction"] == 0.5
    (t,) = v["terms"]
    assert t["term"] == "mean(max_abs_error_ss)" and t["initial"] == t["tuned"]
    assert np.isclose(t["initial"], r["objective"]["test_initial"])
    assert "| mean(max_abs_error_ss) |" in (out / "tune.md").read_text()


def test_chattering_valve_converges_in_ts_where_raw_chattering_grows():
    """A pure-sign law switches every period: the raw total variation doubles as Ts halves and
    never converges; through the valve spool's lag it does (successive differences shrink)."""
    from ehss_jax.closed_loop import simulate
    from ehss_jax.scenarios import build

    raw, valve = [], []
    for ts in ("1e-4", "5e-5", "2.5e-5", "1.25e-5"):
        m = simulate(build("fig4.16-tv", {"plant.dkl": "2000", "sim.t_final": "0.5", "sim.ts": ts}))
        raw.append(float(m.chattering))
        valve.append(float(m.chattering_valve))
    assert all(b > 1.5 * a for a, b in zip(raw, raw[1:])), raw
    d = np.abs(np.diff(valve))
    assert d[1] < d[0] and d[2] < d[1] and d[2] < 0.5 * d[0], valve  # the differences shrink
    assert valve[-1] < 0.05 * raw[-1]


def test_the_python_api_warns_like_the_cli():
    """simulate and simulate_batch raise the CLI's checks as EhssWarning: a misleading setting
    (a pure-sign law at Ts = 1e-4) and a stuck equilibrium (a reaching gain too small to move)."""
    from ehss_jax.checks import EhssWarning
    from ehss_jax.closed_loop import simulate, simulate_batch
    from ehss_jax.scenarios import build, build_batch

    with pytest.warns(EhssWarning, match="pure-sign law"):
        simulate(build("fig4.16-tv", {"sim.ts": "1e-4", "sim.t_final": "0.05"}))
    with pytest.warns(EhssWarning, match="stuck"):
        m = simulate_batch(build_batch("fig4.16-smc", {"controller.W": np.array([1e3, 1e7]), "sim.ts": 1e-4,
                                                       "sim.t_final": 0.2}, 2))
    assert float(m.rms_error[0]) > 0.15  # the stuck one: 0.3 m to go, the valve idle
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", EhssWarning)
        simulate(build("fig4.16-smc", {"sim.ts": "1e-5", "sim.t_final": "0.05"}), warn=False)


def test_a_sweep_checks_every_grid_value_and_its_results(tmp_path):
    """The ramp-up check reads the grid's smallest eps1 (before, only [set] values), and a stuck
    equilibrium among the results is recorded in the summary."""
    import json

    from ehss_jax.cli import main

    cfg = tmp_path / "s.toml"
    # The scenario's own eps1 (0.9) reaches 95 % of lam_max at 3.3 s, before the window opens at
    # 14 s; the grid's 0.1 does not (30 s). One law per sweep: a key one listed law lacks is
    # refused (tests/test_sweep.py).
    cfg.write_text('scenario = "fig4.16-tv"\ncontrollers = ["bs_tv"]\nn_samples = 1\n'
                   '[set]\n"sim.ts" = 1e-3\n"sim.t_final" = 20.0\n"controller.phi" = 1e5\n'
                   '[grid]\n"controller.eps1" = [0.1, 3.0]\n')
    out = tmp_path / "o"
    assert main(["sweep", str(cfg), "--out", str(out), "--no-progress"]) == 0
    w = json.load(open(out / "summary.json"))["warnings"]
    assert any(x.startswith("bs_tv: the steady-state window opens") for x in w), w
    cfg.write_text('scenario = "fig4.16-tv"\ncontrollers = ["smc"]\nn_samples = 1\n'
                   '[set]\n"sim.ts" = 1e-3\n"sim.t_final" = 20.0\n"controller.phi" = 1e5\n"controller.W" = 1e3\n'
                   '[grid]\n"plant.dkl" = [0.0, 1000.0]\n')
    out = tmp_path / "o2"
    assert main(["sweep", str(cfg), "--out", str(out), "--no-progress"]) == 0
    w = json.load(open(out / "summary.json"))["warnings"]
    assert any(x.startswith("smc: 2 of 2 rollouts stayed") for x in w), w  # one draw per grid point
    md = (out / "summary.md").read_text()
    assert "stuck" in md
    # Each law's gains, the untuned default marked and the swept one named.
    assert "| smc | lam_s=20*, W=1000, phi=1e+05, eps=0.001 |" in md, md
    assert "eps1=swept" in (tmp_path / "o" / "summary.md").read_text()


def test_metrics_to_table_holds_the_inputs():
    """The batch API's table carries what varied across the rollouts, next to the metrics, and
    the values are the ones given (before, only the metrics)."""
    from ehss_jax import build_batch, simulate_batch

    dkl = np.linspace(-2500, 2500, 4)
    amp = np.array([0.0, 0.1, 0.2, 0.3])
    b = build_batch("fig4.10", {"plant.dkl": dkl, "disturbance.amplitude": amp, "sim.ts": 1e-4,
                                "sim.t_final": 0.02}, 4)
    t = simulate_batch(b, warn=False).to_table(b)
    np.testing.assert_array_equal(t.column("plant.dkl").to_numpy(), dkl)
    np.testing.assert_array_equal(t.column("disturbance.amplitude").to_numpy(), amp)
    # d_max is the design's constant, so not a column; nor is any other constant input.
    assert "controller.d_max" not in t.column_names
    assert "plant.kl" not in t.column_names and t.column_names.index("plant.dkl") < t.column_names.index("rms_error")


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory):
    import os

    from ehss_jax.cli import main

    golden = os.path.join(os.path.dirname(__file__), "golden")
    out = tmp_path_factory.mktemp("bench") / "b"
    assert main(["bench", os.path.join(golden, "bench.toml"), "--out", str(out), "--no-progress"]) == 0
    return out


def test_bench_tex_has_a_labelled_compact_table_per_condition(bench_run):
    tex = (bench_run / "bench.tex").read_text()
    for cond in ("nominal", "stiffness"):
        assert r"\label{tab:golden-bench-" + cond + "}" in tex
    assert r"\label{tab:golden-bench-ranks}" in tex
    assert r"\resizebox{\textwidth}" not in tex  # shrinks a wide table only, never stretches a narrow one
    assert "Effort & Chattering" in tex and "chattering\\_valve" in tex
    assert tex.count(r"\begin{table}") == tex.count(r"\end{table}") == 3


def test_best_set_pairs_against_an_independent_count(bench_run):
    """Law against law with each law's best gain set per condition, recomputed here from
    results.parquet: the best set by median error (diverged infinite), then the paired share."""
    import json

    t = pq.read_table(bench_run / "results.parquet").to_pydict()
    S = json.load(open(bench_run / "bench.json"))
    rows = {}
    for i in range(len(t["sample_id"])):
        v = np.inf if t["diverged"][i] else t["max_abs_error_ss"][i]
        rows.setdefault((t["condition"][i], f"{t['controller'][i]}/{t['gains'][i]}"), {})[t["sample_id"][i]] = v
    assert S["best_pairs"]
    for p in S["best_pairs"]:
        c = p["condition"]
        for side, law in (("a", p["a"].split("/")[0]), ("b", p["b"].split("/")[0])):
            sets = [e for (cc, e) in rows if cc == c and e.split("/")[0] == law]
            assert p[side] == min(sets, key=lambda e: np.median(list(rows[(c, e)].values())))
        a, b = rows[(c, p["a"])], rows[(c, p["b"])]
        w = [1.0 if a[k] < b[k] else 0.0 if a[k] > b[k] else 0.5 for k in a]
        assert p["p_a_beats_b"] == pytest.approx(np.mean(w))
    md = (bench_run / "bench.md").read_text()
    assert "best gain set" in md and "## Gain sets" in md and "| bs_tv/tuned | lam_max=60, eps1=2.5" in md


def test_baseline_overfit_is_named_only_when_train_and_held_out_part():
    from ehss_jax.tune.run import baseline_overfit

    o = {"train_final": 0.10, "test_final": 0.20}
    assert baseline_overfit(o, {"train_final": 0.05, "test_final": 0.30})        # better there, worse here
    assert not baseline_overfit(o, {"train_final": 0.05, "test_final": 0.15})    # better on both: it won
    assert not baseline_overfit(o, {"train_final": 0.15, "test_final": 0.30})    # worse on both: it lost
    assert not baseline_overfit(o, {"train_final": None, "test_final": None})    # no baseline
    # Held out, the gap must lie beyond the paired interval of P(baseline beats tuner).
    assert baseline_overfit(o, {"train_final": 0.05, "test_final": 0.30}, {"low": 0.1, "high": 0.4})
    assert not baseline_overfit(o, {"train_final": 0.05, "test_final": 0.30}, {"low": 0.4, "high": 0.6})


def test_difference_words_follow_the_interval():
    from ehss_jax.tune.run import difference_word

    assert difference_word({"low": 0.55, "high": 0.9}) == "better"
    assert difference_word({"low": 0.1, "high": 0.45}) == "worse"
    for lo, hi in ((0.45, 0.55), (0.5, 0.8), (0.2, 0.5)):
        assert difference_word({"low": lo, "high": hi}) == "no difference"


def test_tune_and_bench_apply_the_checks(stuck_run, bench_run):
    r, _ = stuck_run
    assert any(w.startswith("at the tuned gains: Ts = 0.0001 s with a pure-sign law") for w in r["warnings"])
    md = (bench_run / "bench.md").read_text()
    warn = md[md.index("## Warnings"):]
    assert "bs_tv/thesis: the steady-state window opens" in warn and "(every condition)" in warn


def _captured_figures(monkeypatch):
    import ehss_jax.sweep.plots as plots

    figs = {}

    def keep(fig, path):
        import os

        import matplotlib.pyplot as plt

        name = os.path.basename(path).rsplit(".", 1)[0]
        if name in figs:
            plt.close(figs[name])  # a later sweep's figure of that name replaces it
        figs[name] = fig

    monkeypatch.setattr(plots, "save_figure", keep)
    monkeypatch.setattr(plots._Plot, "save", lambda self, fig, name: (keep(fig, f"{name}.png"),
                                                                      self.written.append(name)))
    return figs


def test_sweep_figures_name_no_run_label_gains_and_keep_fronts_apart(tmp_path, monkeypatch):
    """Titles without the run name; trade-off points labelled with their gains and one front per
    condition; a log colour bar labelled at 1-2-5 in plain numbers."""
    from ehss_jax.cli import main

    figs = _captured_figures(monkeypatch)
    cfg = tmp_path / "runname-xyz.toml"
    cfg.write_text('scenario = "fig4.10"\ncontrollers = ["bs_tv"]\nn_samples = 2\nmetric = "rms_error"\n'
                   '[set]\n"sim.ts" = 1e-3\n"sim.t_final" = 0.3\n'
                   '[grid]\n"controller.lam_max" = [5.0, 80.0]\n"disturbance.kind" = ["constant", "sine"]\n')
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    for name, fig in figs.items():
        for ax in fig.axes:
            assert "runname-xyz" not in ax.get_title(), name
    ax = figs["tradeoff"].axes[0]
    labels = [t.get_text() for t in ax.texts]
    assert any("lam_max=5" in t for t in labels) and any("lam_max=80" in t for t in labels)
    fronts = [t.get_text() for t in ax.get_legend().get_texts() if t.get_text().startswith("Pareto front")]
    assert sorted(fronts) == ["Pareto front (disturbance.kind=constant)", "Pareto front (disturbance.kind=sine)"]
    assert ax.get_xlabel().startswith("median chattering_valve")
    # Each condition its shape, on its points and on its front's legend entry, so that a point
    # off every front still tells its condition; the law's entry is its colour alone.
    legend = dict(zip([t.get_text() for t in ax.get_legend().get_texts()], ax.get_legend().legend_handles))
    shape = {k: legend[f"Pareto front (disturbance.kind={k})"].get_marker() for k in ("constant", "sine")}
    assert shape["constant"] != shape["sine"]
    dots = [line for line in ax.get_lines() if len(line.get_xydata()) == 1 and line.get_mfc() != "none"]
    assert len(dots) == 4 and sorted(d.get_marker() for d in dots) == sorted([shape["constant"], shape["sine"]] * 2)
    assert legend[next(n for n in legend if n.startswith("bs_tv"))].get_marker() in ("None", "", None)


def test_a_trade_off_of_many_conditions_colours_its_fronts_instead_of_naming_each(tmp_path, monkeypatch):
    """Nine conditions of one numeric key: one legend entry for the fronts and a colour bar
    labelled with the key (a legend entry each made a figure 5746 px tall for 100 delays), and
    a drawn key's map that pools them; two conditions: one entry each, the values written as
    numbers are (2, not 2.0); 26 gain points: only the fronts' labelled, and a geometric
    grid's map on a log axis."""
    from ehss_jax.cli import main

    figs = _captured_figures(monkeypatch)
    base = ('scenario = "fig4.10"\ncontrollers = ["bs_tv", "smc"]\nn_samples = 1\nmetric = "rms_error"\n'
            '[set]\n"sim.ts" = 1e-3\n"sim.t_final" = 0.1\n[grid]\n')
    cfg = tmp_path / "many.toml"
    cfg.write_text(base + '"disturbance.amplitude" = [0.0, 0.025, 0.05, 0.075, 0.1, 0.125, 0.15, 0.175, 0.2]\n'
                   '[sample."plant.dkl"]\ndist = "uniform"\nlow = -2500.0\nhigh = 2500.0\n')
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "many"), "--no-progress"]) == 0
    # The drawn key's map pools the nine grid points (a marker and a legend entry each, before).
    names = [t.get_text() for t in figs["map_plant.dkl"].axes[0].get_legend().get_texts()]
    assert "9 grid points, pooled" in names and not any("disturbance.amplitude=" in n for n in names)
    assert figs["map_plant.dkl"].axes[0].get_xscale() == "linear"
    fig = figs["tradeoff"]
    ax = fig.axes[0]
    fronts = [t.get_text() for t in ax.get_legend().get_texts() if "Pareto" in t.get_text()]
    assert fronts == ["Pareto fronts, one per condition (9)"]
    bars = [a for a in fig.axes[1:] if "disturbance.amplitude" in a.get_xlabel()]
    assert len(bars) == 1 and bars[0].get_xlim() == pytest.approx((0.0, 0.2))
    cfg = tmp_path / "two.toml"
    cfg.write_text(base + '"disturbance.amplitude" = [0.0, 2.0]\n')
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "two"), "--no-progress"]) == 0
    ax = figs["tradeoff"].axes[0]
    fronts = sorted(t.get_text() for t in ax.get_legend().get_texts() if "Pareto" in t.get_text())
    assert fronts == ["Pareto front (disturbance.amplitude=0)", "Pareto front (disturbance.amplitude=2)"]
    assert len(figs["tradeoff"].axes) == 1
    # 2 x 13 gain points: past 24 labels only the fronts' points keep their gains.
    cfg = tmp_path / "gains.toml"
    phis = [1e3 * 2 ** k for k in range(13)]
    cfg.write_text(base.replace('["bs_tv", "smc"]', '["smc"]') + '"disturbance.amplitude" = [0.0, 0.1]\n'
                   f'"controller.phi" = {phis}\n')
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "gains"), "--no-progress"]) == 0
    ax = figs["tradeoff"].axes[0]
    rings = {tuple(map(float, xy)) for line in ax.get_lines() if line.get_mfc() == "none" for xy in line.get_xydata()}
    tags = [t for t in ax.texts if t.get_text().startswith("phi=")]
    assert 0 < len(tags) <= 24 and len(rings) < 26
    assert all(tuple(map(float, t.xy)) in rings for t in tags)
    assert figs["map_controller.phi"].axes[0].get_xscale() == "log"  # 1e3 to 4.1e6, geometric


def test_a_heatmap_shows_each_cells_median_and_names_its_rows_once(tmp_path, monkeypatch):
    """A 3 x 2 grid, two laws: each cell's number is the median of its rollouts' metric, read
    here from results.parquet (in mm, at 3 significant digits), on the cell it belongs to; only
    the first panel labels the rows (the second's labels fell onto the first). Eleven columns:
    no numbers, which at 7 pt ran into each other."""
    import numpy as np

    from ehss_jax.cli import main

    figs = _captured_figures(monkeypatch)
    base = ('scenario = "fig4.10"\ncontrollers = ["bs_tv", "smc"]\nn_samples = 2\nseed = 3\naggregate = "median"\n'
            '[set]\n"sim.ts" = 1e-3\n"sim.t_final" = 0.2\n[sample."plant.dkl"]\ndist = "uniform"\n'
            'low = -2500.0\nhigh = 2500.0\n[grid]\n"plant.Ps" = [1e7, 2e7]\n')
    cfg = tmp_path / "h.toml"
    amps = [0.0, 0.1, 0.2]
    cfg.write_text(base + f'"disturbance.amplitude" = {amps}\n')
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "h"), "--no-progress"]) == 0
    t = pq.read_table(tmp_path / "h" / "results.parquet").to_pydict()
    fig = figs["heatmap"]
    panels = [a for a in fig.axes if a.get_title()]
    assert [a.get_title().split(":")[0] for a in panels] == ["bs_tv", "smc"]
    for ax, law in zip(panels, ["bs_tv", "smc"]):
        cells = {(round(x.get_position()[0]), round(x.get_position()[1])): x.get_text() for x in ax.texts}
        assert len(cells) == 6
        for j, ps in enumerate([1e7, 2e7]):
            for i, a in enumerate(amps):
                v = [e for e, c, p_, d in zip(t["max_abs_error_ss"], t["controller"], t["plant.Ps"],
                                               t["disturbance.amplitude"]) if c == law and p_ == ps and d == a]
                assert len(v) == 2 and cells[(j, i)] == f"{np.median(v) * 1e3:.3g}", (law, ps, a)
    assert [x.get_text() for x in panels[0].get_yticklabels()] == ["0", "0.1", "0.2"]
    fig.canvas.draw()
    assert not any(x.get_visible() for x in panels[1].get_yticklabels())
    cfg.write_text(base.replace('"plant.Ps" = [1e7, 2e7]', '"plant.Ps" = ' + str([1e7 + 1e6 * k for k in range(11)]))
                   + '"disturbance.amplitude" = [0.0, 0.1]\n')
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "wide"), "--no-progress"]) == 0
    assert not [x for a in figs["heatmap"].axes for x in a.texts]


def test_a_flat_or_emptylog_panel_reads(monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ehss_jax.tune.report import log_panel

    fig, (a, b) = plt.subplots(1, 2)
    a.plot([1, 2, 3], [0.05, 0.05, 0.05])
    log_panel(a, [[(1, 0.05), (2, 0.05), (3, 0.05)]], "unused")
    lo, hi = a.get_ylim()
    assert lo < 0.05 / 2 and hi > 0.05 * 2  # a decade around a flat series, not one repeated label
    fig.canvas.draw()
    ticks = [t.get_text() for t in a.get_yticklabels() if t.get_text()]
    assert len(ticks) == len(set(ticks)) >= 2
    log_panel(b, [[(1, float("inf"))]], "no finite objective: every training rollout diverged")
    assert [t.get_text() for t in b.texts] == ["no finite objective: every training rollout diverged"]
    plt.close(fig)
