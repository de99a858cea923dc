import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
import pytest

from ehss_jax.cli import main
from ehss_jax.tune import objective as O
from ehss_jax.tune.config import parse
from ehss_jax.tune.problem import TRAIN
from ehss_jax.tune.run import Tuner, tune

# A small tuning problem: the time-varying law on the 5 Hz sine, a random disturbance
# (so each draw has its own disturbance seed), 0.2 s at a 10 kHz loop.
SMALL = """
name = "small"
scenario = "fig4.10"
controller = "bs_tv"
seed = 3
n_train = 6
n_test = 5

[set]
"sim.ts" = 1e-4
"sim.t_final" = 0.2
"disturbance.kind" = "random"

[sample."plant.dkl"]
dist = "uniform"
low = -2500.0
high = 2500.0

[sample."disturbance.amplitude"]
dist = "uniform"
low = 0.0
high = 0.2

[tune]
method = "gradient"
steps = 6
learning_rate = 0.05
gradient = "{mode}"
phi_train = [1e6, 2e5]
checkpoint_every = 2
baseline = "{baseline}"

[tune.params."controller.lam_max"]
low = 5.0
high = 200.0

[tune.params."controller.eps1"]
low = 0.1
high = 10.0
scale = "{scale}"

[[tune.objective]]
metric = "rms_error"
reduce = "mean"

[[tune.objective]]
metric = "max_abs_error_ss"
reduce = "cvar"
alpha = 0.5
weight = 0.5
"""


def small(mode="forward", baseline="cmaes", scale="log", **replace):
    text = SMALL.format(mode=mode, baseline=baseline, scale=scale)
    cfg = parse(tomllib.loads(text), text, "small")
    return dataclasses.replace(cfg, **replace) if replace else cfg


# ------------------------------------------------------------------ reductions


def test_reductions_match_numpy_and_ignore_masked_entries():
    rng = np.random.default_rng(0)
    x = rng.normal(size=23)
    valid = rng.random(23) > 0.3
    # What a masked entry holds must not matter, inf and NaN included.
    x_bad = np.where(valid, x, np.where(rng.random(23) > 0.5, np.inf, np.nan))
    xv = x[valid]
    assert np.isclose(O.mean(x_bad, valid), xv.mean())
    assert np.isclose(O.maximum(x_bad, valid), xv.max())
    for q in (0.0, 0.1, 0.5, 0.93, 1.0):
        assert np.isclose(O.quantile(x_bad, valid, q), np.quantile(xv, q))
    for alpha in (0.05, 0.2, 1 / 3, 0.5, 1.0):
        # Rockafellar-Uryasev: min over t of t + mean((x - t)+) / alpha; the minimum sits
        # at an order statistic, so a search over the values is exact.
        ru = min(t + np.mean(np.maximum(xv - t, 0.0)) / alpha for t in xv)
        assert np.isclose(O.cvar(x_bad, valid, alpha), ru), alpha
    k = 4  # alpha n whole: the mean of the k worst
    assert np.isclose(O.cvar(x_bad, valid, k / valid.sum()), np.sort(xv)[-k:].mean())
    none = np.zeros(23, bool)
    for f in (O.mean, O.maximum):
        assert f(x, none) == np.inf
    assert O.cvar(x, none, 0.2) == np.inf and O.quantile(x, none, 0.5) == np.inf


def test_masked_entries_do_not_reach_the_gradient():
    x = jnp.array([1.0, 2.0, jnp.inf, 4.0])
    valid = jnp.array([True, True, False, True])
    for f in (lambda v: O.mean(v, valid), lambda v: O.cvar(v, valid, 0.5), lambda v: O.quantile(v, valid, 0.7)):
        g = jax.grad(f)(x)
        assert np.all(np.isfinite(g)) and g[2] == 0.0


def test_a_diverged_rollout_scores_its_failure_values_not_a_mask():
    """A gain set that diverges on most draws must not be ranked on its survivors: each
    diverged draw scores the failure values (twice the stroke for an error), computed here by
    hand from the terms of the objective."""
    from ehss_jax.tune.config import Term

    terms = (Term("rms_error", "mean", None, 1.0), Term("max_abs_error_ss", "cvar", 0.5, 0.5))
    X = jnp.array([[1e-4, 2e-4, jnp.nan, 3e-4], [5e-4, 6e-4, jnp.nan, 7e-4]])
    diverged = jnp.array([False, False, True, False])
    real = jnp.ones(4, bool)
    fail = jnp.full((2, 4), 2.0)  # 2 x a 1 m stroke
    J, vals, valid = O.from_values(terms, X, diverged, real, X_fail=fail)
    mean = (1e-4 + 2e-4 + 2.0 + 3e-4) / 4
    cvar = (2.0 + 7e-4) / 2  # the worst half of four draws
    assert np.isclose(vals[0], mean) and np.isclose(vals[1], cvar) and np.isclose(J, mean + 0.5 * cvar)
    assert valid.tolist() == [True, True, False, True]  # the gradient's mask is unchanged
    # Without failure values the same set would score as if the draw had not been there:
    J_masked = O.from_values(terms, X, diverged, real)[0]
    assert J_masked < 1e-3 < J
    # The failure values carry no derivative: the diverged entry's NaN reaches no gradient.
    g = jax.grad(lambda x: O.from_values(terms, x, diverged, real, X_fail=fail)[0])(X)
    assert np.all(np.isfinite(g)) and np.all(g[:, 2] == 0.0)


def test_failure_values_bound_every_rollout_that_holds():
    """No rollout that stays inside the stroke scores more than the failure values (the
    thesis's gains on a step of 0.3 m, an ideal loop)."""
    from ehss_jax.closed_loop import simulate
    from ehss_jax.metrics import failure_values
    from ehss_jax.scenarios import build

    scn = build("fig4.16-smc", {"sim.ts": 1e-4, "sim.t_final": 0.5})
    m = simulate(scn, warn=False).as_dict()
    f = failure_values(scn)
    assert not bool(m["diverged"])
    for k, bound in f.items():
        if k in m:
            assert float(m[k]) <= float(bound), (k, float(m[k]), float(bound))
    assert float(f["rms_error"]) == 2.0 and np.isclose(float(f["iae"]), 2.0 * 0.5)


# ------------------------------------------------------------------ gradients


@pytest.mark.parametrize("mode", ["forward", "reverse"])
def test_gradient_matches_central_differences(mode):
    cfg = small(mode, scale="linear")  # one log and one linear parameter
    tu = Tuner(cfg)
    b, real, _ = tu.problem.batch(TRAIN)
    phis = tu.phis(0)
    u = jnp.asarray([0.4, 0.3])
    ev = jax.jit(tu.problem.value_and_grad)(u, b, real, phis)
    J, g = ev.J, ev.g
    assert int(ev.n_used) == cfg.n_train
    h = 1e-5
    E = np.eye(2)
    Jm, _ = tu.evaluate(np.concatenate([u + h * E, u - h * E]), b, real, phis)
    g_fd = (np.asarray(Jm[:2]) - np.asarray(Jm[2:])) / (2 * h)
    assert np.allclose(g, g_fd, rtol=1e-4, atol=1e-9 * np.abs(g_fd).max()), (g, g_fd)
    J0, _ = tu.evaluate([u], b, real, phis)
    assert np.isclose(J, J0[0], rtol=1e-12)


@pytest.mark.slow
def test_a_screen_evaluates_the_first_training_draws_alone():
    """``deployed(us, m)``: the objective of the first ``m`` training draws, computed here from
    the full batch's per-rollout metrics (mean rms error + 0.5 CVaR(50 %) of the steady-state
    maximum over those draws)."""
    tu = Tuner(small())
    us = np.array([[0.4, 0.3], [0.7, 0.6]])
    b, real, _ = tu.problem.batch(TRAIN)
    _, M = tu.evaluate(us, b, real)
    for m in (2, 4, None):  # None: all 6
        n = tu.n if m is None else m
        rms, mx = np.asarray(M.rms_error)[:, :n], np.asarray(M.max_abs_error_ss)[:, :n]
        ref = rms.mean(axis=1) + 0.5 * np.sort(mx, axis=1)[:, -(n // 2):].mean(axis=1)  # alpha n whole
        assert np.allclose(tu.deployed(us, m), ref, rtol=1e-12), m


def test_forward_and_reverse_agree_and_values_do_not_retrace():
    grads = {}
    for mode in ("forward", "reverse"):
        tu = Tuner(small(mode))
        traces = []
        real_metrics = tu.problem.metrics
        tu.problem.metrics = lambda *a, **k: (traces.append(1), real_metrics(*a, **k))[1]
        b, real, _ = tu.problem.batch(TRAIN)
        ev = tu.grad_fn(tu.place(jnp.asarray(tu.u0)), b, real, tu.phis(0))
        grads[mode] = np.asarray(ev.g)
        n = len(traces)
        # New gains and boundary layer: the same compiled gradient.
        tu.grad_fn(tu.place(jnp.asarray(tu.u0 * 0.9)), b, real, tu.phis(3))
        assert len(traces) == n
    assert np.allclose(grads["forward"], grads["reverse"], rtol=1e-8)


def test_gradient_snr_against_numpy_and_known_cases():
    from ehss_jax.tune.problem import gradient_snr

    rng = np.random.default_rng(0)
    C = rng.normal(0.3, 1.0, (40, 3))
    used = rng.random(40) < 0.7
    Cu = C[used]
    want = np.linalg.norm(Cu.mean(0)) / np.sqrt(Cu.var(0, ddof=1).sum() / len(Cu))
    assert np.isclose(gradient_snr(jnp.asarray(C), jnp.asarray(used)), want, rtol=1e-12)
    # One draw carries the whole gradient (a max term): exactly 1, whatever n and c.
    one = np.zeros((17, 2))
    one[5] = [3.0, -4.0]
    assert np.isclose(gradient_snr(jnp.asarray(one), jnp.ones(17, bool)), 1.0, rtol=1e-12)
    # Draws that cancel: 0; agreeing draws: grows like sqrt(n).
    pm = np.array([[1.0, 2.0], [-1.0, -2.0]] * 5)
    assert gradient_snr(jnp.asarray(pm), jnp.ones(10, bool)) == 0.0
    agree = 1.0 + 0.01 * rng.normal(size=(100, 1))
    assert gradient_snr(jnp.asarray(agree), jnp.ones(100, bool)) > 500
    assert np.isnan(gradient_snr(jnp.asarray(C), jnp.asarray(np.arange(40) == 3)))


# ------------------------------------------------------------------ the whole run


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("tune") / "run")
    cfg = small()
    result = tune(cfg, out, progress=False)
    return cfg, out, result


@pytest.mark.slow
def test_a_trust_region_run_keeps_every_evaluation_in_its_checkpoint(tmp_path):
    """``optimizer = "trust_region"`` end to end: the run writes its outputs, and its checkpoint
    (the model's state as the optimiser state's arrays) holds every deployed evaluation the
    descent counted, each at the objective the history reports for the points it moved to."""
    out = str(tmp_path / "tr")
    cfg = small(baseline="none", method="alpha", optimizer="trust_region", sigma=0.01)
    r = tune(cfg, out, progress=False)
    assert r["objective"]["train_final"] <= r["objective"]["train_initial"]
    with np.load(os.path.join(out, "checkpoint.npz")) as z:
        meta = json.loads(bytes(z["meta"]).decode())
        X, F, count = z["opt_2"], z["opt_3"], int(z["opt_4"])
    assert count == meta["rollouts"] // cfg.n_train and meta["rollouts"] % cfg.n_train == 0
    assert np.isfinite(F).sum() == count
    h = pq.read_table(os.path.join(out, "history.parquet")).to_pylist()
    assert len(h) == cfg.steps and not any(row["skipped"] for row in h)
    box = Tuner(cfg).problem.box
    for row in h:
        u = box.encode([row[f"param:{k}"] for k in cfg.keys])
        i = int(np.argmin(np.linalg.norm(X - np.asarray(u)[None], axis=1)))
        assert F[i] == pytest.approx(row["train_deployed_after"], rel=1e-9)


def test_run_writes_every_output(small_run):
    cfg, out, r = small_run
    for f in ("tune.json", "history.parquet", "heldout.parquet", "tune.md", "gains.toml", "gains-baseline.toml",
              "config.toml",
              "plots/convergence.png", "plots/params.png", "checkpoint.npz"):
        assert os.path.exists(os.path.join(out, f)), f
    assert "Loop: the thesis's ideal one" in open(os.path.join(out, "tune.md")).read()
    j = json.load(open(os.path.join(out, "tune.json")))
    assert set(j["params"]) == set(cfg.keys)
    for k in ("train_initial", "train_final", "test_initial", "test_final"):
        assert np.isfinite(j["objective"][k])
    assert set(j["gradient_check"]) >= {"rel_error_first", "rel_error_last"}
    # The baseline had the tuner's cost in forward-pass equivalents (less one generation at most).
    c = j["cost"]
    assert j["baseline"]["method"] == "cmaes" and j["steps"] == cfg.steps
    assert c["gradient"]["fpe"] - j["baseline"]["population"] * cfg.n_train < c["cmaes"]["fpe"] <= c["gradient"]["fpe"]
    # A step spends at least one deployed and one gradient evaluation of the training draws.
    assert j["rollouts"] >= (cfg.steps + 1) * cfg.n_train and j["grad_rollouts"] >= (cfg.steps + 1) * cfg.n_train
    assert c["gradient"]["fpe"] == j["rollouts"] + c["gradient"]["fpe_per_grad_rollout"] * j["grad_rollouts"]
    assert set(j["test_metrics"]["final"]["rms_error"]) == {"median", "p95"}
    # The gradient at the first step agrees with central differences on this smooth surrogate.
    assert j["gradient_check"]["rel_error_first"] < 1e-3
    h = pq.read_table(os.path.join(out, "history.parquet")).to_pydict()
    assert h["step"] == list(range(cfg.steps))
    snr = np.asarray(h["grad_snr"])
    assert np.all(np.isfinite(snr) & (snr >= 0))
    assert np.isclose(j["gradient_snr"]["median"], np.median(snr))
    assert j["gradient_snr"]["steps_below_1"] == int(np.sum(snr < 1))
    assert all(f"param:{k}" in h for k in cfg.keys) and "phi_train:controller.phi" in h
    # phi_train shrinks geometrically from start to end.
    assert np.isclose(h["phi_train:controller.phi"][0], 1e6) and np.isclose(h["phi_train:controller.phi"][-1], 2e5)
    gains = tomllib.load(open(os.path.join(out, "gains.toml"), "rb"))["set"]
    assert {k: j["params"][k]["final"] for k in cfg.keys} == gains
    # Bounds hold at every step.
    for p in cfg.params:
        v = np.asarray(h[f"param:{p.key}"])
        assert np.all((v >= p.low) & (v <= p.high))
    prov = tomllib.load(open(os.path.join(out, "config.toml"), "rb"))["provenance"]
    assert prov["fingerprint"] == cfg.fingerprint()


def test_held_out_numbers_equal_simulate_with_the_gains_file(small_run, capsys):
    cfg, out, r = small_run
    ho = pq.read_table(os.path.join(out, "heldout.parquet")).to_pydict()
    for i in (0, cfg.n_test - 1):
        sets = [f"{k}={v if isinstance(v, str) else repr(v)}" for k, v in cfg.fixed.items()]
        sets += [f"{k}={ho[k][i]!r}" for k in ("plant.dkl", "disturbance.amplitude", "disturbance.seed")]
        for gains_file, label in (("gains.toml", "tuned"), ("gains-baseline.toml", "baseline")):
            capsys.readouterr()
            assert main(["simulate", cfg.scenario, "--set-file", os.path.join(out, gains_file), "--json",
                         *sum((["--set", s] for s in sets), [])]) == 0
            m = json.loads(capsys.readouterr().out)["metrics"]
            for name in ("rms_error", "max_abs_error_ss", "iae"):
                # `simulate` and the held-out batch are two compiled programs (scalar and vector
                # code), and the deployed pure-sign law amplifies their round-off (one ulp of
                # lam_max moves its objective by 1.2 %, tests/test_golden.py): measured 1.1 % at
                # the tuned gains, and up to 50 % at the baseline's, which sit at the box's high
                # corner. So: the tuned numbers within 3 % and closer to their own draw's than to
                # any other draw's; the baseline's within a factor 2 (the tuned and the baseline
                # gains give numbers 10x apart, so a swapped gains file fails).
                col = np.asarray(ho[f"{label}:{name}"])
                if label == "tuned":
                    assert np.isclose(m[name], col[i], rtol=0.03), (label, name)
                    assert np.argmin(np.abs(col - m[name])) == i, (label, name)
                else:
                    assert 0.5 < m[name] / col[i] < 2.0, (label, name)
    # And the held-out objective is the objective of those per-draw metrics.
    x = np.asarray(ho["tuned:rms_error"])
    y = np.asarray(ho["tuned:max_abs_error_ss"])
    w = np.clip(0.5 * cfg.n_test - np.arange(cfg.n_test), 0, 1)
    cv = np.sum(w * np.sort(y)[::-1]) / (0.5 * cfg.n_test)
    assert np.isclose(r["objective"]["test_final"], x.mean() + 0.5 * cv, rtol=1e-10)


@pytest.mark.slow
def test_one_and_two_devices_give_the_same_gains(small_run, tmp_path):
    assert len(jax.local_devices()) >= 2  # conftest forces two host devices
    cfg, out, r = small_run
    r2 = tune(dataclasses.replace(cfg, baseline="none"), str(tmp_path / "d2"), n_devices=2, progress=False)
    r1 = tune(dataclasses.replace(cfg, baseline="none"), str(tmp_path / "d1"), n_devices=1, progress=False)
    assert r2["devices"] == 2 and r1["devices"] == 1
    for k in cfg.keys:
        assert np.isclose(r1["params"][k]["final"], r2["params"][k]["final"], rtol=1e-9)
        assert np.isclose(r1["params"][k]["final"], r["params"][k]["final"], rtol=1e-9)


@pytest.mark.slow
def test_known_optimum_observer_bandwidth():
    """The best high-gain observer bandwidth against 10 um of sensor noise is interior;
    a brute-force grid, computed independently, locates it, and the tuner must land there."""
    text = """
name = "omega"
scenario = "fig5.4-hg"
controller = "bs_const"
seed = 5
n_train = 6
n_test = 4
[set]
"sim.ts" = 1e-4
"sim.t_final" = 1.0
"sensor.noise_std" = 1e-5
[sample."plant.dkl"]
dist = "uniform"
low = -2500.0
high = 2500.0
[tune]
method = "gradient"
steps = 40
learning_rate = 0.04
checkpoint_every = 2
baseline = "none"
[tune.params."observer.omega"]
low = 100.0
high = 10000.0
init = 200.0
[[tune.objective]]
metric = "est_rms_position"
"""
    cfg = parse(tomllib.loads(text), text)
    tu = Tuner(cfg)
    b, real, _ = tu.problem.batch(TRAIN)
    grid = np.linspace(0.0, 1.0, 81)[:, None]
    J, _ = tu.evaluate(grid, b, real)
    J = np.asarray(J)
    i = int(np.argmin(J))
    assert 0 < i < len(grid) - 1  # interior
    omega_best = float(tu.values(grid[i])[0])
    assert 500 < omega_best < 4000
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        r = tune(cfg, os.path.join(d, "o"), progress=False)
    omega = r["params"]["observer.omega"]["final"]
    assert abs(np.log(omega / omega_best)) < 0.25, (omega, omega_best)
    assert r["objective"]["train_final"] <= 1.02 * J[i]


@pytest.mark.slow
def test_resume_after_kill_gives_the_same_gains(tmp_path):
    text = SMALL.format(mode="forward", baseline="cmaes", scale="log").replace("steps = 6", "steps = 40")
    text = text.replace('"sim.t_final" = 0.2', '"sim.t_final" = 0.5')
    p = tmp_path / "c.toml"
    p.write_text(text)
    out = str(tmp_path / "killed")
    cmd = [sys.executable, "-m", "ehss_jax.cli", "tune", str(p), "--out", out, "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = os.path.join(out, "checkpoint.npz")
    t0 = time.time()
    while not os.path.exists(ckpt) and proc.poll() is None and time.time() - t0 < 300:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    with np.load(ckpt) as z:
        step = json.loads(bytes(z["meta"]).decode())["step"]
    assert 0 < step < 40  # killed inside the gradient loop
    assert not os.path.exists(os.path.join(out, "tune.json"))
    done = subprocess.run([sys.executable, "-m", "ehss_jax.cli", "tune", "--resume", out, "--no-progress"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    ref = str(tmp_path / "ref")
    assert subprocess.run(cmd[:5] + ["--out", ref, "--no-progress"], capture_output=True).returncode == 0
    a = tomllib.load(open(os.path.join(out, "gains.toml"), "rb"))["set"]
    b = tomllib.load(open(os.path.join(ref, "gains.toml"), "rb"))["set"]
    assert a == b
    ha = pq.read_table(os.path.join(out, "history.parquet")).to_pydict()
    hb = pq.read_table(os.path.join(ref, "history.parquet")).to_pydict()
    assert ha["objective"] == hb["objective"]


SWEEPS = os.path.join(os.path.dirname(__file__), "..", "sweeps")


@pytest.mark.parametrize("name", sorted(f for f in os.listdir(SWEEPS) if f.startswith(("tune-", "front-"))))
def test_shipped_tuning_configs_load(name):
    from ehss_jax.tune.config import load

    cfg = load(os.path.join(SWEEPS, name))
    assert cfg.name == name[:-5] and cfg.params and cfg.objective
    for p in cfg.params:
        assert p.low <= p.init <= p.high
    if name.startswith("front-"):
        # The shipped fronts: the p95 of chattering_valve in the steady-state window (issue 37:
        # a limit judges a law on its steady state), and their gains shipped beside them.
        assert cfg.front.metric == "chattering_valve_ss" and cfg.method == "cmaes"
        folder = os.path.join(SWEEPS, "gains", name[:-5])
        assert {f"gains-{x:g}.toml" for x in cfg.front.limits} | {"gains-unconstrained.toml"} <= set(os.listdir(folder))


# ------------------------------------------------------------------ refusals

BAD = [
    ('[tune.params."plant.dkl"]\nlow = 1.0\nhigh = 2.0', "tune.params.plant.dkl"),
    ('[tune.params."controller.nope"]\nlow = 1.0\nhigh = 2.0', "tune.params.controller.nope"),
    ('[tune.params."controller.lam_max"]\nlow = 5.0\nhigh = 5.0', "low must be below high"),
    ('[tune.params."controller.lam_max"]\nlow = 0.0\nhigh = 50.0', "allowed: > 0 on a log scale"),
    ('[tune.params."controller.lam_max"]\nlow = "a"\nhigh = 50.0', "tune.params.controller.lam_max.low"),
]


def _bad_config(extra_params="", **tune):
    t = {"steps": 3, "optimizer": '"adam"', **tune}
    lines = ["[tune]"] + [f"{k} = {v}" for k, v in t.items()]
    params = extra_params or '[tune.params."controller.lam_max"]\nlow = 5.0\nhigh = 50.0'
    obj = '[[tune.objective]]\nmetric = "rms_error"'
    head = 'scenario = "fig4.10"\ncontroller = "bs_tv"\nn_train = 2\n[set]\n"sim.ts" = 1e-4\n"sim.t_final" = 0.1\n'
    return head + "\n".join(lines) + "\n" + params + "\n" + obj + "\n"


@pytest.mark.parametrize("text,needle", [
    *[(_bad_config(p), n) for p, n in BAD],
    (_bad_config(optimizer='"adamz"'), "tune.optimizer"),
    (_bad_config(steps=0), "tune.steps"),
    (_bad_config(gradient='"sideways"'), "tune.gradient"),
    (_bad_config().replace("n_train = 2", "n_train = 0"), "n_train"),
    (_bad_config().replace('metric = "rms_error"', 'metric = "rms_eror"'), "metric"),
    (_bad_config().replace('metric = "rms_error"', 'metric = "settling_time"'), "has no gradient"),
    (_bad_config().replace('metric = "rms_error"', 'metric = "rms_error"\nreduce = "median"'), "reduce"),
    (_bad_config().replace('metric = "rms_error"', 'metric = "rms_error"\nreduce = "cvar"\nalpha = 0.0'), "alpha"),
    (_bad_config().replace('metric = "rms_error"', 'metric = "rms_error"\nreduce = "cvar"\nalpha = 1.5'), "alpha"),
    (_bad_config(phi_train="[0.0, 1.0]"), "tune.phi_train"),
    (_bad_config(curriculum="[0.05, 0.07]"), "tune.curriculum"),
    (_bad_config(method='"newton"'), "tune.method"),
    (_bad_config(method='"cmaes"', baseline='"cmaes"'), "tune.baseline"),
    (_bad_config(budget=0), "tune.budget"),
    (_bad_config(budget=2.5), "tune.budget"),
    (_bad_config(fpe_per_grad_rollout=0.5), "tune.fpe_per_grad_rollout"),
    (_bad_config(zo_pairs=0), "tune.zo_pairs"),
    (_bad_config(sigma=0.9), "tune.sigma"),
    (_bad_config(chaos='"yes"'), "tune.chaos"),
    (_bad_config(starts=-1), "tune.starts"),
    (_bad_config(starts=2.0), "tune.starts"),
    (_bad_config(starts=4, screen=2), "tune.screen"),  # n_train = 2: nothing left to screen out
    (_bad_config(screen=1), "tune.screen"),  # no starts to screen
    (_bad_config(starts=4, screen=-1), "tune.screen"),
    # The trust region's initial radius: within the box, above its floor sigma.
    (_bad_config(optimizer='"trust_region"', learning_rate=0.8), "tune.learning_rate"),
    (_bad_config(optimizer='"trust_region"', sigma=0.05, learning_rate=0.001), "tune.learning_rate"),
])
def test_bad_configs_are_refused(tmp_path, refused, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    out = tmp_path / "out"
    refused(["tune", str(p), "--out", str(out), "--no-progress"], out, needle)


def test_set_file_in_a_sweep_config_and_explicit_keys_win(tmp_path):
    from ehss_jax.sweep.config import load

    (tmp_path / "gains.toml").write_text('[set]\n"controller.lam_max" = 50.0\n"controller.eps1" = 2.0\n')
    (tmp_path / "s.toml").write_text('scenario = "fig4.10"\nset_file = "gains.toml"\n'
                                     '[set]\n"controller.eps1" = 3.0\n')
    cfg = load(str(tmp_path / "s.toml"))
    assert cfg.fixed["controller.lam_max"] == 50.0 and cfg.fixed["controller.eps1"] == 3.0
    other = tmp_path / "other.toml"
    other.write_text('[set]\n"controller.lam_max" = 70.0\n')
    assert load(str(tmp_path / "s.toml"), str(other)).fixed["controller.lam_max"] == 70.0


@pytest.mark.slow
def test_two_processes_tune_to_the_gains_of_one(small_run, tmp_path):
    """``jax.distributed`` on localhost: one optimisation over both processes' devices
    (one each), process 0 writing, the same gains as a single process."""
    import socket

    cfg, out_ref, r_ref = small_run
    p = tmp_path / "c.toml"
    p.write_text(SMALL.format(mode="forward", baseline="cmaes", scale="log"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
    out = tmp_path / "dist"
    procs = [subprocess.Popen([sys.executable, "-m", "ehss_jax.cli", "tune", str(p), "--out", str(out),
                               "--no-progress", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                               "--process-id", str(i)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
    for pr in procs:
        _, err = pr.communicate(timeout=600)
        assert pr.returncode == 0, err[-2000:]
    j = json.load(open(out / "tune.json"))
    assert j["devices"] == 2
    for k in cfg.keys:
        assert np.isclose(j["params"][k]["final"], r_ref["params"][k]["final"], rtol=1e-9)


@pytest.mark.slow
def test_compare_runs_every_method_on_one_budget(tmp_path, capsys):
    """``--compare`` on a tiny problem: every method within the same budget, three seeds for
    the stochastic ones, the outputs written; ``fpe_to_cmaes`` recomputed from the runs' own
    curves; the held-out numbers are those of ``ehss simulate --set-file`` on the same draws."""
    p = tmp_path / "c.toml"
    p.write_text(SMALL.format(mode="forward", baseline="cmaes", scale="log")
                 .replace("steps = 6", "steps = 6\nbudget = 300\nchaos = false\nfpe_per_grad_rollout = 3.0"))
    out = tmp_path / "cmp"
    assert main(["tune", str(p), "--compare", "--out", str(out), "--no-progress"]) == 0
    j = json.load(open(out / "compare.json"))
    assert j["budget_fpe"] == 300 and set(j["methods"]) == {"gradient", "guided_es", "alpha", "cmaes", "random", "auto"}
    for name, m in j["methods"].items():
        assert m["seeds"] == (1 if name == "gradient" else 3)
        assert m["fpe"] <= 300
        assert m["test_final_min"] <= m["test_final_median"] <= m["test_final_max"]
    for f in ("compare.md", "plots/compare.png", "gains-gradient.toml", "gains-cmaes.toml", "gains-auto.toml"):
        assert (out / f).exists(), f
    runs = {f: json.load(open(out / "compare-runs" / f)) for f in os.listdir(out / "compare-runs") if "-" in f}
    target = float(np.median([r["test_final"] for f, r in runs.items() if f.startswith("cmaes-")]))
    assert j["cmaes_target"] == target
    for name, m in j["methods"].items():
        per = [next((c["fpe"] for c in r["curve"] if c["test"] <= target), np.inf)
               for f, r in runs.items() if f.rsplit("-", 1)[0] == name]
        want = float(np.median(per))
        assert m["fpe_to_cmaes"] == (want if np.isfinite(want) else None), name
    # The curve's last point is the run's final gains, judged the same way.
    for r in runs.values():
        assert np.isclose(r["curve"][-1]["test"], r["test_final"], rtol=1e-9)
    # A seed that ended worse than its start is named, every one of them and no other.
    worse = sorted((f.rsplit("-", 1)[0], r["seed"]) for f, r in runs.items() if not r["test_final"] <= j["test_initial"])
    assert sorted((w["method"], w["seed"]) for w in j["worse_than_initial"]) == worse
    md = (out / "compare.md").read_text()
    for m, s in worse:
        assert f"**{m} seed {s} ended worse than the initial gains**" in md
    # The verdict between the best gradient-informed method and CMA-ES carries its paired share,
    # and says "no difference" exactly when the interval holds one half.
    vs = j["versus"]
    gi = {k: v["test_final_median"] for k, v in j["methods"].items() if k in ("gradient", "guided_es", "alpha")}
    assert vs["a"] == min(gi, key=gi.get) and vs["low"] <= vs["p_a_beats_b"] <= vs["high"]
    word = "no difference from" if vs["low"] <= 0.5 <= vs["high"] else "better than" if vs["low"] > 0.5 else "worse than"
    assert f"{vs['a']}, ends {word} CMA-ES" in md and f"P({vs['a']} beats CMA-ES) = {vs['p_a_beats_b']:.2f}" in md


@pytest.mark.slow
def test_tune_states_units_totals_and_its_whole_wall_time(tmp_path):
    """The objective's unit, the total fpe of every method together, and the wall time from
    start to end (compiles included) with a split that adds up, measured around the call."""
    import time

    from ehss_jax.tune import config as C
    from ehss_jax.tune.run import tune

    p = tmp_path / "u.toml"
    p.write_text(SMALL.format(mode="forward", baseline="random", scale="log")
                 .replace("steps = 6", "steps = 2\nchaos = false\nfpe_per_grad_rollout = 3.0"))
    cfg = C.load(str(p))
    t0 = time.perf_counter()
    r = tune(cfg, str(tmp_path / "out"), progress=False)
    elapsed = time.perf_counter() - t0
    assert 0.8 * elapsed <= r["wall_total_s"] <= elapsed
    assert sum(r["wall_split_s"].values()) == pytest.approx(r["wall_total_s"], rel=1e-9)
    assert all(v >= 0 for v in r["wall_split_s"].values())
    md = (tmp_path / "out" / "tune.md").read_text()
    assert C.objective_unit(cfg.objective) == "m" and " [m], every objective below in that unit" in md
    mixed = (C.Term("rms_error", "mean", 0.0, 1.0), C.Term("control_effort", "mean", 0.0, 10.0))
    assert C.objective_unit(mixed) == "m + 10 x A^2 s"
    total = sum(c["fpe"] for c in r["cost"].values() if isinstance(c, dict) and "fpe" in c)
    assert f"spent in total, every method together: {total:.0f} fpe" in md


def test_the_dry_run_counts_every_run_the_command_makes(tmp_path, capsys):
    """A plain run is the method and its baseline; ``--compare`` every method and seed; a
    front one run per limit and the unconstrained point. Each costs its budget, so thirteen
    runs and their held-out evaluations are estimated dearer than two; nothing is written.
    (Not the totals: the compiles are measured, and in this one process a later dry run finds
    the programs an earlier one compiled. The totals once came out 109.4 s against 110.0 s.)"""
    from ehss_jax.tune.compare import planned

    text = SMALL.format(mode="forward", baseline="cmaes", scale="log").replace("steps = 6", "steps = 6\nbudget = 600")
    front = text + '\n[tune.front]\nmetric = "chattering_valve"\nreduce = "mean"\nlimits = [1.0, 10.0, 100.0]\n'
    want = {"plain": ([], text, 2), "compare": (["--compare"], text, len(planned())), "front": ([], front, 4)}
    for name, (flags, body, runs) in want.items():
        p = tmp_path / f"{name}.toml"
        p.write_text(body)
        capsys.readouterr()
        assert main(["tune", str(p), "--out", str(tmp_path / name), "--dry-run", *flags]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["runs"] == runs, name
        assert not (tmp_path / name).exists()
        assert info["estimated_s"] > 0
        want[name] = info["estimated_parts_s"]
    for part in ("runs", "held_out"):
        assert want["compare"][part] > want["plain"][part] > 0, part


@pytest.mark.slow
@pytest.mark.parametrize("extra", ["", "\nstarts = 4\nscreen = 3\n", "\noptimizer = \"trust_region\"\nmethod = \"alpha\"\n"])
def test_the_dry_run_counts_the_programs_the_run_compiles(tmp_path, capsys, extra):
    """The dry run prices one compile per program; the run's compiles, logged by JAX in a
    fresh process, are those: one forward program per batch shape, one gradient program per
    horizon."""
    # The gradient's cost pinned: measured, it moves with the machine's noise, and with it the
    # budget's split into steps, and so which batch shapes a run reaches.
    text = SMALL.format(mode="forward", baseline="cmaes", scale="log").replace(
        "steps = 6", "steps = 6\nbudget = 400\nfpe_per_grad_rollout = 2.0" + extra)
    if "method" in extra:
        text = text.replace('method = "gradient"\n', "", 1)
    p = tmp_path / "c.toml"
    p.write_text(text)
    capsys.readouterr()
    assert main(["tune", str(p), "--dry-run"]) == 0
    planned = json.loads(capsys.readouterr().out)["compiles"]
    # Without the session's persistent cache: a program read from it is not compiled, nor logged.
    env = {**{k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}, "JAX_LOG_COMPILES": "1"}
    r = subprocess.run([sys.executable, "-m", "ehss_jax.cli", "tune", str(p), "--out", str(tmp_path / "out"),
                        "--no-progress"], capture_output=True, text=True, env=env, check=True)
    count = lambda name: r.stderr.count(f"Finished XLA compilation of jit({name})")  # noqa: E731
    assert count("objective_many") == planned["forward_programs"], planned
    assert count("value_and_grad") == planned["gradient_programs"], planned


def test_divergence_and_overfitting_are_warned(small_run):
    """The tuned gains' held-out divergences and a held-out objective over twice the training
    one each get a warning; the run as it came gets neither (nothing diverged, no gap)."""
    import copy

    from ehss_jax.tune.run import OVERFIT, warnings

    cfg, _, r = small_run
    assert not any("diverge on" in w or "training one" in w for w in warnings(cfg, r))
    bad = copy.deepcopy(r)
    bad["test_metrics"]["final"]["diverged"] = 3
    bad["objective"]["test_final"] = 1.01 * OVERFIT * bad["objective"]["train_final"]
    w = warnings(cfg, bad)
    assert any(f"diverge on 3 of {cfg.n_test} held-out draws" in x for x in w), w
    assert any("fit the" in x and "raise n_train" in x for x in w), w


def test_a_tuning_run_frees_a_crowded_process_at_its_end(tmp_path, monkeypatch):
    """A bench's or a notebook's many tuning runs each compile programs of their own
    (``ehss_jax/_memory.py``): crowded, a run frees them once its outputs are written."""
    import jax

    import ehss_jax._memory as memory

    real, calls = jax.clear_caches, []
    monkeypatch.setattr(jax, "clear_caches", lambda: (calls.append(os.path.exists(tmp_path / "r" / "tune.md")),
                                                      real())[1])
    monkeypatch.setattr(memory, "map_limit", lambda: 0)
    tune(small(baseline="none", method="random", budget=40, chaos=False), str(tmp_path / "r"), progress=False)
    assert calls and calls[-1]  # the last free after tune.md was written
