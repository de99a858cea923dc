"""Constraints and trade-off fronts (``ehss_jax.tune.objective``'s exact penalty,
``ehss_jax.tune.front``): a known constrained optimum, monotone fronts, shared compiles, and
bad input refused before any compute."""

import math
import os
import tomllib

import jax.numpy as jnp
import numpy as np
import pytest
from test_methods import Oracle, config

from ehss_jax.tune import objective as O
from ehss_jax.tune.config import Constraint, Term, parse
from ehss_jax.tune.methods import METHODS
from ehss_jax.tune.run import run_method

# ------------------------------------------------------------------ the penalty


def test_violation_is_relative_and_ignores_infinite_limits():
    v = O.violation(jnp.array([150.0, 2.0, 7.0]), jnp.array([100.0, 4.0, jnp.inf]))
    assert float(v) == pytest.approx(0.5)  # 150/100 - 1; 2 <= 4 and an infinite limit count nothing
    assert float(O.violation(jnp.zeros(0), jnp.zeros(0))) == 0.0


def test_penalised_objective_against_a_hand_computation():
    terms = (Term("a", "mean", 0.0, 2.0),)
    cons = (Constraint("b", "max", 0.0, 1.0),)
    X = jnp.array([[1.0, 3.0], [0.5, 1.5]])  # term row, constraint row; two draws
    J, vals, valid = O.from_values(terms, X, jnp.zeros(2, bool), jnp.ones(2, bool), cons, jnp.array([1.0]), 10.0)
    # J = 2 * mean(1, 3) * (1 + 10 * (max(0.5, 1.5) / 1 - 1)) = 4 * 6
    assert float(J) == pytest.approx(24.0)
    np.testing.assert_allclose(np.asarray(vals), [2.0, 1.5])


# ------------------------------------------------------------------ a known optimum on the boundary

C = np.array([0.7, 0.5])  # the unconstrained optimum
LIMIT = 0.4  # mean over draws of u_0 (+ zero-mean noise) <= 0.4: the optimum is (0.4, 0.5)
RHO = 100.0


def constrained_oracle(n=8):
    noise = np.random.default_rng(0).standard_normal(n)
    noise -= noise.mean()
    terms = (Term("f", "mean", 0.0, 1.0),)
    cons = (Constraint("g", "mean", 0.0, LIMIT),)

    def J(u):
        u = np.asarray(u, float)
        f = np.full(n, np.sum((u - C) ** 2))
        g = u[0] + 0.01 * noise
        X = jnp.asarray(np.stack([f, g]))
        return float(O.from_values(terms, X, jnp.zeros(n, bool), jnp.ones(n, bool), cons, jnp.array([LIMIT]),
                                   RHO)[0])

    def grad(u):
        u = np.asarray(u, float)
        f = np.sum((u - C) ** 2)
        viol = max(0.0, u[0] / LIMIT - 1.0)
        g = 2 * (u - C) * (1 + RHO * viol)
        g[0] += f * RHO / LIMIT * (viol > 0)
        return g

    return J, grad


@pytest.mark.parametrize("name,budget", [("cmaes", 12000), ("guided_es", 12000)])
def test_constrained_optimum_on_the_boundary_is_found_and_feasible(name, budget):
    """The population methods find it. The line-searched descents (gradient, alpha) stop on the
    boundary short of it (u_1 = 0.39 here): every step along the gradient crosses the penalty's
    kink and is rejected; ``ehss tune`` warns of it (README, constraints)."""
    J, grad = constrained_oracle()
    cfg = config(P=2, steps=300, n_train=8, learning_rate=0.02)
    oracle = Oracle(cfg, J, grad, u0=[0.1, 0.1], ratio=2.0)
    state = run_method(oracle, METHODS[name](), None, False, budget=budget)
    u, Jb = METHODS[name]().best(state)
    u = np.asarray(u, float)
    assert u[0] <= LIMIT * (1 + 1e-3), u  # feasible (the noise has mean zero: the constraint is u_0 <= 0.4)
    np.testing.assert_allclose(u, [LIMIT, 0.5], atol=0.02)
    assert Jb == pytest.approx(np.sum((np.array([LIMIT, 0.5]) - C) ** 2), rel=0.15)


# ------------------------------------------------------------------ a small front, end to end

FRONT = """
name = "front-small"
scenario = "fig4.16-smc"
controller = "smc"
seed = 5
n_train = 4
n_test = 6

[set]
"sim.ts" = 1e-4
"sim.t_final" = 0.3

[sample."plant.dkl"]
dist = "uniform"
low = -2500.0
high = 2500.0

[tune]
method = "cmaes"
budget = 96
chaos = false

[tune.params."controller.phi"]
low = 1.0
high = 1e7
init = 1000.0

[tune.params."controller.W"]
low = 1e5
high = 1e9

[[tune.objective]]
metric = "rms_error"
reduce = "mean"

[tune.front]
metric = "chattering_valve"
reduce = "quantile"
q = 0.95
limits = [0.01, 0.03, 0.1]
"""


@pytest.fixture(scope="module")
def front_run(tmp_path_factory):
    from ehss_jax.tune import problem as P
    from ehss_jax.tune.front import run_front

    traces = {"n": 0}
    orig = P.Problem.objective_many

    def counted(self, *a, **k):
        traces["n"] += 1  # runs when traced only: a compiled call does not reach Python
        return orig(self, *a, **k)

    P.Problem.objective_many = counted
    try:
        cfg = parse(tomllib.loads(FRONT), FRONT, "front-small")
        out = str(tmp_path_factory.mktemp("front") / "run")
        result = run_front(cfg, out, progress=False)
    finally:
        P.Problem.objective_many = orig
    return cfg, out, result, traces["n"]


def test_front_is_monotone_on_its_training_draws(front_run):
    cfg, out, result, _ = front_run
    pts = sorted([r for r in result["points"] if r["point"] != "initial"], key=lambda r: r["limit"])
    assert [r["point"] for r in pts] == ["0.01", "0.03", "0.1", "unconstrained"]
    Jp = [r["train_penalised"] for r in pts]
    assert all(b <= a for a, b in zip(Jp, Jp[1:])), Jp
    feas = [r for r in pts if math.isinf(r["limit"]) or r["train_front_value"] <= r["limit"]]
    Jf = [r["train_objective"] for r in feas]
    assert all(b <= a for a, b in zip(Jf, Jf[1:])), Jf
    # A point's training objective is what the deployed law gives with its gains file.
    for r in pts:
        if r["train_front_value"] <= r["limit"]:
            assert r["train_penalised"] == pytest.approx(r["train_objective"], rel=1e-12)


def test_front_points_share_every_compile(front_run):
    _, _, result, n = front_run
    # One program per input shape, however many limits (four points here): a population on the
    # training draws, one gain set on the training draws, one on the held-out draws. A limit
    # compiled in would give one set per point.
    assert n <= 3, n


def test_front_writes_gain_files_that_name_their_point(front_run):
    from ehss_jax._validate import read_set_file

    cfg, out, result, _ = front_run
    for f in ("front.json", "front.parquet", "front.md", "plots/front.png"):
        assert os.path.exists(os.path.join(out, f)), f
    for r in result["points"]:
        if r["point"] == "initial":
            continue
        path = os.path.join(out, f"gains-{r['point']}.toml")
        raw = tomllib.load(open(path, "rb"))
        assert raw["front"]["metric"] == "chattering_valve" and raw["front"]["sample_period_s"] == 1e-4
        assert raw["front"]["limit"] == r["limit"]
        assert set(read_set_file(path)) == {"controller.phi", "controller.W"}
        assert r["met"] == (r["front_value"] <= r["limit"])


def test_front_resume_reruns_nothing_finished(front_run, tmp_path):
    import shutil

    from ehss_jax.tune.front import run_front

    cfg, out, result, _ = front_run
    copy = str(tmp_path / "copy")
    shutil.copytree(out, copy)
    os.remove(os.path.join(copy, "points", "0.03.json"))
    again = run_front(cfg, copy, resume=True, progress=False, prepared=True)
    assert [r["gains"] for r in again["points"]] == [r["gains"] for r in result["points"]]


# ------------------------------------------------------------------ bad input

def _cfg(extra: str) -> str:
    return FRONT.replace('[tune.front]\nmetric = "chattering_valve"\nreduce = "quantile"\nq = 0.95\n'
                         'limits = [0.01, 0.03, 0.1]\n', extra)


CON = '[[tune.constraint]]\nmetric = "chattering_valve"\nreduce = "quantile"\nq = 0.95\n'
FR = '[tune.front]\nmetric = "chattering_valve"\nreduce = "quantile"\nq = 0.95\n'


@pytest.mark.parametrize("text,needle", [
    (_cfg(CON + 'max = "a lot"\n'), "tune.constraint[0].max"),
    (_cfg(CON + "max = -3.0\n"), "tune.constraint[0].max"),
    (_cfg(CON), "tune.constraint[0].max: missing"),
    (_cfg('[[tune.constraint]]\nmetric = "chatter"\nmax = 1.0\n'), "tune.constraint[0].metric"),
    (_cfg(CON + "max = 1.0\nweight = 2.0\n"), "tune.constraint[0].weight"),
    (_cfg(FR + "limits = [1.0, -2.0]\n"), "tune.front.limits[1]"),
    (_cfg(FR + 'limits = [1.0, "x"]\n'), "tune.front.limits[1]"),
    (_cfg(FR + "limits = [3.0, 1.0]\n"), "increasing"),
    (_cfg(FR + "limits = []\n"), "tune.front.limits"),
    (_cfg('[tune.front]\nmetric = "nope"\nlimits = [1.0]\n'), "tune.front.metric"),
    (FRONT.replace("chaos = false", "chaos = false\npenalty = 0.0"), "tune.penalty"),
])
def test_bad_constraints_and_fronts_are_refused(tmp_path, refused, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    out = tmp_path / "out"
    refused(["tune", str(p), "--out", str(out), "--no-progress"], out, needle)


def test_front_refuses_compare(tmp_path, refused):
    p = tmp_path / "f.toml"
    p.write_text(FRONT)
    refused(["tune", str(p), "--out", str(tmp_path / "o"), "--compare"], tmp_path / "o", "--compare")


