"""The pure-sign Ts warning states what was measured: the shipped table reproduces, the
warning quotes it, and ``--ts-check`` equals two independent runs."""

import json

import pytest

from ehss_jax import checks, convergence as C
from ehss_jax.cli import main
from ehss_jax.closed_loop import simulate
from ehss_jax.scenarios import build


def test_the_shipped_table_covers_every_pair_and_plant():
    t = C.table()
    assert t["ts"] == [1e-4, 1e-5]
    got = {(r["scenario"], r["law"], r["plant"]) for r in t["rows"]}
    assert got == {(s, law, p) for s, law in C.PAIRS for p in C.PLANTS}


@pytest.mark.parametrize("scenario,law", [("fig4.16-smc", "smc"), ("fig4.10", "bs_tv")])
def test_the_shipped_table_reproduces(scenario, law):
    """Each row rerun here, by hand: the scenario at 1e-4 s and at 1e-5 s on its plant."""
    rows = C.lookup(scenario, law, 1e-4)
    assert set(rows) == set(C.PLANTS)
    for plant, r in rows.items():
        for ts, col in ((1e-4, 0), (1e-5, 1)):
            m = simulate(build(scenario, {"controller.kind": law, "sim.ts": ts, **C.PLANTS[plant]}), warn=False)
            for k in C.METRICS:
                assert float(getattr(m, k)) == pytest.approx(r[k][col], rel=1e-9), (plant, ts, k)


def test_the_warning_quotes_the_table_and_claims_nothing_else():
    scn = build("fig4.16-smc", {"sim.ts": 1e-4})
    (w,) = checks.numerical_warnings(scn, "fig4.16-smc")
    r = C.lookup("fig4.16-smc", "smc", 1e-4)
    for plant in C.PLANTS:
        a, b = r[plant]["max_abs_error_ss"]
        assert f"{1e3 * a:.3g} mm against {1e3 * b:.3g} mm ({a / b:.3g}x)" in w
    assert "not affected" not in w and "--ts-check" in w
    # The undisturbed plant's error is hundreds of times its 1e-5 s value: the old line's
    # "the tracking errors are not affected" was false.
    a, b = r["undisturbed"]["max_abs_error_ss"]
    assert a / b > 100
    # Outside the table (another scenario, another Ts, no name): no number, the way to measure.
    for name, ts in (("fig4.14-smc", 1e-4), ("fig4.16-smc", 2e-4), (None, 1e-4)):
        (w,) = checks.numerical_warnings(build(name or "fig4.16-smc", {"sim.ts": ts}), name)
        assert "not measured" in w and " mm " not in w
    # A smooth law, or the fine period: no warning.
    assert checks.numerical_warnings(build("fig4.16-smc", {"sim.ts": 1e-4, "controller.phi": 0.01}), "fig4.16-smc") == []
    assert checks.numerical_warnings(build("fig4.16-smc", {"sim.ts": 1e-5}), "fig4.16-smc") == []


def test_ts_check_equals_two_independent_runs(capsys):
    sets = ["--set", "sim.ts=1e-4", "--set", "sim.t_final=0.5", "--set", "plant.dkl=1000"]
    assert main(["simulate", "fig4.16-tv", *sets, "--ts-check", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)["ts_check"]
    assert got["ts"] == [1e-4, 1e-5]
    for ts, col in ((1e-4, 0), (1e-5, 1)):
        m = simulate(build("fig4.16-tv", {"sim.ts": ts, "sim.t_final": 0.5, "plant.dkl": 1000.0}), warn=False)
        for k in C.METRICS:
            assert got[k][col] == pytest.approx(float(getattr(m, k)), rel=1e-12), (ts, k)
    assert main(["simulate", "fig4.16-tv", *sets, "--ts-check"]) == 0
    text = capsys.readouterr().out
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("max_abs_error_ss") and "ratio" in ln)
    assert f"ratio {got['max_abs_error_ss'][0] / got['max_abs_error_ss'][1]:.3g}" in line


def test_ts_check_refuses_a_fine_period_past_the_step_limit(refused, tmp_path):
    from ehss_jax.scenarios import MAX_STEPS

    tf = 2 * MAX_STEPS * 1e-6  # fine at 1e-5 s, past the limit at 1e-6 s
    argv = ["simulate", "fig4.16-tv", "--set", "sim.ts=1e-5", "--set", f"sim.t_final={tf:g}"]
    refused([*argv, "--ts-check", "--plot", str(tmp_path / "p.png")], tmp_path / "p.png", "--ts-check")


def test_the_horizon_warning_covers_chattering_and_its_claim_holds():
    """A slowly ramping bs_tv (eps1 = 0.3: 95 % of lam_max at 10 s) on a 2 s horizon: the warning
    names the chattering, and a longer horizon does chatter more, in both the whole-horizon and
    the steady-state valve-side chattering."""
    ov = {"controller.eps1": 0.3, "sim.ts": 1e-4}
    (w,) = [x for x in checks.numerical_warnings(build("fig4.16-tv", {**ov, "sim.t_final": 2.0}), "fig4.16-tv")
            if "ramping" in x]
    assert "chattering" in w and "longer horizon chatters more" in w
    m = {tf: simulate(build("fig4.16-tv", {**ov, "sim.t_final": tf}), warn=False) for tf in (2.0, 6.0)}
    for k in ("chattering_valve", "chattering_valve_ss"):
        assert float(getattr(m[6.0], k)) > 3 * float(getattr(m[2.0], k)), k
    # A gain that has ramped before the window opens: no such warning.
    assert not [x for x in checks.numerical_warnings(build("fig4.16-tv", {**ov, "controller.eps1": 10.0,
                                                                            "sim.t_final": 2.0}), "fig4.16-tv")
                if "ramping" in x]
