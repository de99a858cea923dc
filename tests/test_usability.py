"""What a first-time user tripped on: a tuner that fails loudly or not at all, a verdict
with its interval and its terms."""

import dataclasses
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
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
    J, _, valid, g, used, _ = jax.jit(tu.problem.value_and_grad)(u, b, real, phis)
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
