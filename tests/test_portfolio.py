"""The race of methods (``method = "auto"``, ``ehss_jax.tune.portfolio``) and the settings derived
from the problem (``ehss_jax.tune.defaults``), on synthetic oracles whose evaluations are counted
by the oracle itself, independently of the race's state."""

import math
import tomllib

import numpy as np
import pytest
from test_methods import Oracle, config, quad

from ehss_jax.tune import defaults as D
from ehss_jax.tune.methods import explore_ranked, fpe
from ehss_jax.tune.portfolio import METHODS, Auto
from ehss_jax.tune.run import run_method

DERIVED = ("starts", "screen", "optimizer", "learning_rate", "sigma", "zo_pairs")


def oracle(f, g, n=4, P=2, u0=None):
    return Oracle(config(P=P, steps=10_000, n_train=n, screen=0, derived=DERIVED), f, g,
                  [0.2, 0.8] if u0 is None else u0)


def tilted():
    """A tilted quadratic with its optimum off centre, and its gradient: the members evaluate
    different points."""
    f = lambda u: float((u[0] - 0.83) ** 2 + 3 * (u[1] - 0.12) ** 2 + 0.5 * u[0] * u[1])  # noqa: E731
    g = lambda u: np.array([2 * (u[0] - 0.83) + 0.5 * u[1], 6 * (u[1] - 0.12) + 0.5 * u[0]])  # noqa: E731
    return f, g


def race(f, g, budget, n=4, P=2, seed=0, u0=None):
    o = oracle(f, g, n, P, u0)
    m = Auto()
    st = run_method(o, m, None, False, budget=budget, seed=seed)
    return o, m, st


@pytest.mark.parametrize("budget", [300, 1000, 4000, 20000])
def test_the_race_spends_what_the_oracle_counted_and_never_more_than_the_budget(budget):
    o, m, st = race(*quad([0.6, 0.4]), budget)
    counted = o.count["deployed"] + o.fpe_per_grad * o.count["grad"] + o.count["fd"]
    assert fpe(o, st) == pytest.approx(counted, rel=1e-12)
    assert counted <= budget
    # Short of the budget by less than the costliest iteration a member could not pay for.
    assert counted > budget - 6 * o.n * (1 + o.fpe_per_grad) - 24 * o.n
    # The split it reports adds up to what it spent.
    rep = m.report(o, st)
    assert sum(r["fpe"] for r in rep["members"]) == pytest.approx(counted, rel=1e-12)


def test_the_final_gains_are_the_best_point_any_member_evaluated():
    f, g = tilted()
    o, m, st = race(f, g, 3000)
    full = [pt for us, n in o.calls if n is None for pt in us]
    best = min(f(np.clip(u, 0, 1)) for u in full)
    u, J = m.best(st)
    assert J == pytest.approx(best, rel=1e-12)
    assert f(u) == pytest.approx(J, rel=1e-12)
    assert m.report(o, st)["final_from"] in ("cmaes", "trust_region")


def test_successive_halving_stops_the_member_that_is_worst_at_equal_spend():
    o, m, st = race(*quad([0.6, 0.4]), 6000)
    rep = m.report(o, st)
    stopped = [r for r in rep["members"] if r["stopped_at_rung"] is not None]
    alive = [r for r in rep["members"] if r["stopped_at_rung"] is None]
    assert len(alive) == 1 and rep["winner"] == alive[0]["member"] and len(stopped) == len(rep["members"]) - 1
    cap = rep["rungs"][0] * 6000
    for r in stopped:
        # It spent no more than its rung's cap, and ended no better than the winner.
        assert r["fpe"] <= rep["rungs"][r["stopped_at_rung"]] * 6000 + 1e-9
        assert r["best_train"] >= alive[0]["best_train"]
    # The winner spent the rest: more than any member could by the last rung's cap.
    assert alive[0]["fpe"] > rep["rungs"][-1] * 6000 >= cap


def test_three_members_race_for_two_rungs_and_the_worst_stops_first(monkeypatch):
    from ehss_jax.tune import portfolio as PF

    monkeypatch.setattr(PF, "MEMBERS", ("trust_region", "cmaes", "random"))
    monkeypatch.setattr(PF, "TIES", ("cmaes", "trust_region", "random"))
    o, m, st = race(*quad([0.6, 0.4]), 6000)
    rep = m.report(o, st)
    assert len(rep["rungs"]) == 2 and rep["rungs"][1] == 2 * rep["rungs"][0]
    assert sorted(r["stopped_at_rung"] for r in rep["members"] if r["stopped_at_rung"] is not None) == [0, 1]
    counted = o.count["deployed"] + o.fpe_per_grad * o.count["grad"] + o.count["fd"]
    assert counted <= 6000 and fpe(o, st) == pytest.approx(counted, rel=1e-12)


@pytest.mark.parametrize("seed", [0, 3])
def test_the_race_leaves_cmaes_own_run_unchanged(seed):
    # CMA-ES in the race is, generation for generation, CMA-ES alone with the same seed, cut
    # short where the race ends: the race can shorten its run, never send it elsewhere.
    f, g = tilted()
    o, m, st = race(f, g, 3000, seed=seed)
    member = st.member("cmaes").curve
    alone = run_method(oracle(f, g), METHODS["cmaes"](), None, False, budget=3000, seed=seed).curve
    assert 3 <= len(member) <= len(alone)
    for a, b in zip(member, alone):
        assert a["fpe"] == b["fpe"] and a["best_train"] == b["best_train"]
        np.testing.assert_array_equal(a["best_u"], b["best_u"])


def test_on_a_budget_too_small_to_race_cmaes_runs_alone():
    # 150 fpe: a first rung of three CMA-ES generations (72 fpe) for each of two members would
    # spend over half of it; CMA-ES runs whatever the budget, and no gradient is evaluated.
    o, m, st = race(*quad([0.6, 0.4]), 150)
    names = [r["member"] for r in m.report(o, st)["members"]]
    assert "trust_region" not in names and "cmaes" in names
    assert o.count["grad"] == 0


def test_the_race_is_a_method_of_every_command():
    assert METHODS["auto"] is Auto
    from ehss_jax.tune.config import TUNERS

    assert "auto" in TUNERS


# ------------------------------------------------------------------ derived settings

@pytest.mark.parametrize("n", [4, 8, 16, 64])
@pytest.mark.parametrize("budget", [500, 3000, 12000, 10**6])
def test_derived_starts_cost_at_most_their_share_of_the_budget(n, budget):
    starts, screen = D.starts_and_screen(budget, n)
    assert 0 <= screen < n and (starts == 0 or starts >= D.MIN_STARTS) and starts <= D.MAX_STARTS

    class Count:
        cfg = type("C", (), {"screen": screen})()
        u0 = np.zeros(2)

        def __init__(self):
            self.n, self.spent = n, 0

        def deployed(self, us, m=None):
            self.spent += len(us) * (self.n if m is None else m)
            return np.array([float(np.sum(u)) for u in us])

    c = Count()
    if starts:
        explore_ranked(c, starts, 0)
        assert c.spent == D.explore_cost(starts, screen, n) <= D.EXPLORE_SHARE * budget
    else:
        assert D.explore_cost(D.MIN_STARTS, n // 4 if n >= 8 else 0, n) > D.EXPLORE_SHARE * budget


def test_derived_settings_yield_to_explicit_ones_and_check_as_written():
    from ehss_jax.tune.config import parse

    base = """
name = "d"
scenario = "fig4.16-smc"
n_train = 16
n_test = 4
[set]
"sim.t_final" = 0.05
[tune]
budget = 4000
{extra}
[tune.params."controller.lam_s"]
low = 1.0
high = 3000.0
[tune.params."controller.W"]
low = 1e5
high = 1e9
[[tune.objective]]
metric = "rms_error"
"""
    cfg = parse(tomllib.loads(base.format(extra="")))
    assert cfg.method == "auto" and cfg.baseline == "cmaes"
    assert set(cfg.derived) == set(DERIVED)
    assert (cfg.starts, cfg.screen) == D.starts_and_screen(4000, 16)
    assert D.explore_cost(cfg.starts, 4, 16) <= 800 < D.explore_cost(cfg.starts + 1, 4, 16)
    assert cfg.optimizer == "trust_region" and cfg.sigma == D.TR_FLOOR
    assert cfg.learning_rate == pytest.approx(max(D.MIN_RADIUS, 0.5 * (cfg.starts + 1) ** -0.5))
    cfg = parse(tomllib.loads(base.format(extra='starts = 3\noptimizer = "adam"\nmethod = "gradient"')))
    assert (cfg.starts, cfg.optimizer, cfg.method) == (3, "adam", "gradient")
    assert "starts" not in cfg.derived and "optimizer" not in cfg.derived
    assert cfg.screen == 4 and cfg.learning_rate == 0.05 and cfg.sigma == 0.05
    # Without a budget the steps set the cost: no starts, Adam, as before any derivation.
    cfg = parse(tomllib.loads(base.format(extra="").replace("budget = 4000", "steps = 5")))
    assert (cfg.starts, cfg.screen, cfg.optimizer, cfg.learning_rate) == (0, 0, "adam", 0.05)


@pytest.mark.parametrize("starts,P", [(0, 2), (40, 2), (160, 3), (4096, 1), (3, 8)])
def test_the_trust_radius_is_half_the_spacing_of_the_starts_within_its_clamp(starts, P):
    r = D.trust_radius(starts, P, 0.01)
    spacing = (starts + 1) ** (-1 / P)
    assert D.MIN_RADIUS <= r <= 0.5
    assert r == pytest.approx(min(0.5, max(D.MIN_RADIUS, spacing / 2)))
    assert math.isclose(D.trust_radius(starts, P, 0.3), max(0.3, r))


@pytest.mark.parametrize("budget", [50, 400, 1000, 3200, 12000, 10**6])
@pytest.mark.parametrize("gen", [16, 64, 160])
def test_the_race_plan_keeps_cmaes_doubles_its_caps_and_spends_at_most_its_share(budget, gen):
    from ehss_jax.tune.portfolio import MIN_GENERATIONS, RACE_SHARE, plan

    members, caps = plan(budget, gen)
    assert "cmaes" in members and len(set(members)) == len(members)
    if len(members) == 1:
        assert caps == ()
        return
    assert caps[0] >= MIN_GENERATIONS * gen
    assert all(b == 2 * a for a, b in zip(caps, caps[1:]))
    # What the race costs before its winner runs on: every member to the first cap, the
    # survivors of each rung (half, rounded up) on to the next.
    alive, cost, prev = len(members), 0.0, 0.0
    for cap in caps:
        cost, prev, alive = cost + alive * (cap - prev), cap, math.ceil(alive / 2)
    assert alive == 1 and cost <= RACE_SHARE * budget


def test_ehss_tune_races_by_default_and_says_who_found_the_gains(tmp_path):
    """A run of the real tuner: ``auto`` is what a config without a method runs; tune.json's
    split adds up to the fpe it reports, within the budget, and the final gains are the
    member's that tune.json names (its training objective is that member's best)."""
    from test_tune import SMALL

    from ehss_jax.tune.config import parse
    from ehss_jax.tune.run import tune

    text = (SMALL.format(mode="forward", baseline="none", scale="log")
            .replace('method = "gradient"\n', "").replace("steps = 6\n", "budget = 700\n"))
    cfg = parse(tomllib.loads(text), text, "small")
    assert cfg.method == "auto"
    r = tune(cfg, str(tmp_path / "run"), progress=False)
    a = r["auto"]
    assert sum(m["fpe"] for m in a["members"]) == pytest.approx(a["fpe"]) == pytest.approx(r["cost"]["auto"]["fpe"])
    assert a["fpe"] <= 700
    best = {m["member"]: m["best_train"] for m in a["members"]}
    assert r["objective"]["train_final"] == pytest.approx(min(best.values()), rel=1e-12)
    assert best[a["final_from"]] == pytest.approx(r["objective"]["train_final"], rel=1e-12)
    md = (tmp_path / "run" / "tune.md").read_text()
    assert f"The final gains are {a['final_from']}'s" in md
    # The plan --dry-run prints is the one the race ran.
    from ehss_jax.tune.portfolio import race_plan

    members, caps, _ = race_plan(cfg, 700, cfg.n_train)
    assert [c / 700 for c in caps] == pytest.approx(a["rungs"], rel=1e-12)
    assert [m["member"] for m in a["members"]] == list(members)


def _suite():
    import importlib.util
    import os

    path = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "tune_suite.py")
    spec = importlib.util.spec_from_file_location("tune_suite", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_suite_counts_worse_only_beyond_the_seed_range_and_draws_valid_problems():
    T = _suite()
    run = lambda *t: [{"test_final": x, "curve": [[100.0, x]]} for x in t]  # noqa: E731
    res = {"runs": {"cmaes": run(1.0, 1.1, 1.2), "gradient": run(1.3, 1.25, 1.22), "alpha": run(1.19, 1.5, 1.6),
                    "auto": run(0.9, 0.95, 0.99)}}
    r = T.ratios(res)
    assert r["gradient"]["worse"] and not r["gradient"]["better"]        # every seed above 1.2
    assert not r["alpha"]["worse"] and r["alpha"]["median_worse"]         # one seed inside the range
    assert r["auto"]["better"] and r["auto"]["ratio"] == pytest.approx(0.95 / 1.1)
    assert r["gradient"]["worse_1pc"] and not T.ratios(
        {"runs": {"cmaes": run(1.0, 1.0, 1.0), "x": run(1.005, 1.006, 1.009)}})["x"]["worse_1pc"]
    # The generated problems parse as configs (so a suite never starts on a bad one), and a
    # suite's problem i does not depend on how many it draws.
    for i in range(4):
        p = T.problem(7, i)
        cfg = T.config(p)
        assert cfg.method == "auto" and cfg.budget % cfg.n_train == 0 and len(cfg.params) >= 2
        assert T.problem(7, i)["raw"] == p["raw"]


def test_the_hardware_suite_puts_the_ideal_suites_problems_on_the_typical_loop():
    T = _suite()
    for i in range(4):
        ideal, hw = T.problem(7, i), T.problem(7, i, hardware=True)
        # The same law, box, draws and objective: only the loop differs.
        same = {k for k in ideal["raw"] if k not in ("name", "set", "sample")}
        assert all(hw["raw"][k] == ideal["raw"][k] for k in same)
        assert {k: v for k, v in hw["raw"]["set"].items() if k in ideal["raw"]["set"]} == ideal["raw"]["set"]
        assert {k: v for k, v in hw["raw"]["sample"].items() if k in ideal["raw"]["sample"]} == ideal["raw"]["sample"]
        cfg = T.config(hw)
        assert cfg.hardware == "typical" and cfg.fixed["sim.delay"] in (1, 2)
        assert cfg.fixed["plant.valve_model"] in ("first_order", "second_order")
        # The profile's sensors beneath the problem's own keys; the bandwidth drawn, not fixed.
        assert cfg.fixed["sensor.velocity"] == "differentiated" and cfg.fixed["sensor.position_resolution"] == 2e-6
        assert "plant.valve_bandwidth" not in cfg.fixed
        bw = hw["raw"]["sample"]["plant.valve_bandwidth"]
        assert 60 <= bw["low"] <= 120 and 1.5 * bw["low"] <= bw["high"] + 0.5 <= 3.5 * bw["low"] + 1
        assert hw["classes"]["hardware"].endswith(f"delay {int(cfg.fixed['sim.delay'])}")


def test_the_paired_suite_table_divides_each_loops_objective_by_its_own_cmaes(tmp_path):
    import importlib.util
    import json
    import math
    import os

    path = os.path.join(os.path.dirname(__file__), "..", "docs", "scripts", "results.py")
    spec = importlib.util.spec_from_file_location("results_script", path)
    R = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(R)
    T = _suite()

    def write(folder, hardware, scale):
        os.makedirs(tmp_path / folder / "problems")
        for i in range(2):
            p = T.problem(7, i, hardware)
            runs = {m: [{"test_final": scale[i] * f * x} for x in (0.9, 1.0, 1.1)]
                    for m, f in (("cmaes", 1.0), ("auto", 1.2), ("gradient", 0.5))}
            with open(tmp_path / folder / "problems" / f"p{i:03d}.json", "w") as f:
                json.dump({**p, "runs": runs}, f)
        return str(tmp_path / folder)

    ideal, hw = write("ideal", False, (1.0, 2.0)), write("hw", True, (4.0, 32.0))
    text = R.tune_suite_paired(ideal, hw)["tune-suite-paired.md"]
    # CMA-ES 4x and 16x worse on the hardware: 8x in geometric mean; each method's ratio is to
    # its own loop's CMA-ES, so 1.2 and 0.5 on both.
    assert f"is {math.sqrt(4 * 16):.3g}x the ideal loop's" in text and "from 4x to 16x" in text
    assert "auto 1.2 → 1.2, the trust region 0.5 → 0.5" in text
    rows = [r for r in text.splitlines() if r.startswith("| 00")]
    assert len(rows) == 2 and rows[1].split(" | ")[4:7] == ["2", "32", "16"]
    with pytest.raises(SystemExit, match="same suite"):
        R.tune_suite_paired(ideal, ideal)
