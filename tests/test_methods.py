"""Tuning methods on synthetic oracles (``ehss_jax.tune.methods``): cost accounting, budget
parity, the line search's back-off, guided ES against a biased gradient, the alpha-order
weight. The oracle counts its own evaluations, independently of the methods' states."""

import itertools
import math
import types

import jax
import numpy as np
import pytest

from ehss_jax.tune.methods import METHODS, MAX_TRIES, Alpha, alpha_weight, explore, fpe
from ehss_jax.tune.run import build_optimizer, run_method


def config(P=2, steps=40, **kw):
    cfg = dict(steps=steps, checkpoint_every=5, seed=0, zo_pairs=4, sigma=0.05, learning_rate=0.05, optimizer="adam",
               schedule="constant", clip=1.0, starts=0, params=[None] * P, keys=[f"k{i}" for i in range(P)], n_train=4,
               objective=[None], constraints=[])
    cfg.update(kw)
    ns = types.SimpleNamespace(**cfg)
    ns.phi_at = lambda step, steps=None: {}
    ns.horizon_at = lambda step, steps=None: 1.0
    return ns


class Oracle:
    """``f`` on the box, with a surrogate gradient ``grad`` (NaN where it is not defined) split
    over ``n`` draws; every evaluation counted."""

    def __init__(self, cfg, f, grad, u0, ratio=3.0, spread=0.0, screen_f=None):
        self.cfg, self.f, self.grad, self.n = cfg, f, grad, cfg.n_train
        self.screen_f = screen_f or f  # the objective on the first few draws only
        self.calls = []  # (points, draws) of every deployed evaluation
        self.u0 = np.asarray(u0, float)
        self.fpe_per_grad = ratio
        self.writer = False
        self.spread = spread
        self.count = {"deployed": 0, "grad": 0, "fd": 0}
        self._opt = {}

    def deployed(self, us, n=None):
        us = np.atleast_2d(np.asarray(us, float))
        self.count["deployed"] += len(us) * (self.n if n is None else n)
        self.calls.append((us.copy(), n))
        return np.array([(self.f if n is None else self.screen_f)(u) for u in us])

    def surrogate(self, u, step, steps=None):
        self.count["grad"] += self.n
        g = np.asarray(self.grad(np.asarray(u, float)), float)
        rng = np.random.default_rng(step)
        noise = self.spread * rng.standard_normal((self.n, g.size))
        C = g / self.n + noise - noise.mean(axis=0)  # rows sum to g
        ok = np.all(np.isfinite(g))
        return types.SimpleNamespace(J=self.f(u), vals=np.array([self.f(u)]), n_valid=self.n, g=g,
                                     n_used=self.n if ok else 0, snr=1.0, C=C if ok else np.zeros_like(C),
                                     norms=np.zeros(self.n))

    def fd_check(self, u, g, step, steps=None):
        r = 2 * len(self.u0) * self.n
        self.count["fd"] += r
        return math.nan, r

    def place(self, x):
        return x

    def opt(self, steps):
        return build_optimizer(self.cfg, steps)

    def update(self, steps):
        if steps not in self._opt:
            self._opt[steps] = jax.jit(self.opt(steps).update)
        return self._opt[steps]

    def values(self, u):
        return np.asarray(u, float)


def quad(c):
    c = np.asarray(c, float)
    return (lambda u: float(np.sum((np.asarray(u) - c) ** 2))), (lambda u: 2 * (np.asarray(u) - c))


@pytest.mark.parametrize("starts", [0, 8])
@pytest.mark.parametrize("name", list(METHODS))
def test_fpe_is_the_sum_of_what_the_oracle_evaluated(name, starts):
    f, g = quad([0.6, 0.4])
    o = Oracle(config(starts=starts), f, g, [0.2, 0.8])
    st = run_method(o, METHODS[name](), None, False, budget=3000, seed=1)
    want = o.count["deployed"] + o.fpe_per_grad * o.count["grad"]
    assert fpe(o, st) == pytest.approx(want, rel=1e-12)
    assert st.rollouts == o.count["deployed"] and st.grad_rollouts == o.count["grad"]
    # Finite-difference checks are counted apart, never in the budget.
    assert getattr(st, "fd_rollouts", 0) == o.count["fd"]


@pytest.mark.parametrize("starts", [0, 16])
def test_every_method_spends_the_same_budget(starts):
    f, g = quad([0.6, 0.4])
    budget = 4000
    spent = {}
    for name, M in METHODS.items():
        o = Oracle(config(steps=10_000, starts=starts), f, g, [0.2, 0.8])
        method = M()
        st = run_method(o, method, None, False, budget=budget, seed=0)
        spent[name] = fpe(o, st)
        # Within the budget, and short of it by less than one iteration's cost (a line search
        # that backtracked spends more per step).
        one = (method.step_cost(o) + MAX_TRIES * o.n if hasattr(method, "step_cost")
               else method.generation_cost(o, st.population))
        assert budget - one < spent[name] <= budget, (name, spent[name])


def test_the_line_search_backs_off_a_wall_where_the_gradient_is_not_finite():
    """Past u0 > 0.6 the surrogate's gradient is NaN (tangents that blew up) while the deployed
    objective is defined; its optimum (0.9, 0.3) lies beyond, and the best point short of the
    wall has f = 0.09. The descent shrinks its step at the wall, then crosses on the
    zeroth-order estimate instead of repeating the point (the old tuner skipped 55 of 60)."""
    fq, gq = quad([0.9, 0.3])
    g = lambda u: gq(u) if u[0] <= 0.6 else np.full(2, np.nan)  # noqa: E731
    o = Oracle(config(steps=60), fq, g, [0.1, 0.9])
    st = run_method(o, METHODS["gradient"](), None, False)
    h = st.history
    assert sum(r["skipped"] for r in h) <= 0.1 * len(h)
    assert any(r["tries"] > 1 for r in h)  # it backed off at the wall
    assert any(r["zeroth_order"] for r in h)
    pts = [tuple(round(r[f"param:k{i}"], 12) for i in range(2)) for r in h]
    assert max(sum(1 for _ in grp) for _, grp in itertools.groupby(pts)) <= 2
    assert st.best_J < 0.02


@pytest.mark.parametrize("name", ["gradient", "alpha"])
def test_a_budgeted_descent_on_a_rough_objective_never_skips_a_step(name):
    """A quadratic under deterministic noise of 0.02 (a rough objective: most trials near
    its minimum are worse): every step of a budgeted descent moves, to the last trial its
    budget can pay for if no trial improved (a non-monotone search), down to the budget's
    last step; the line search's scale, halved to nothing, starts again (before, the steps
    rounded to zero and the point repeated for hundreds of steps, uncounted); no point is
    repeated, and the best point is kept."""
    fq, g = quad([0.6, 0.4])

    def f(u):
        h = np.frombuffer(np.asarray(u, float).tobytes(), np.uint32).sum()
        return fq(u) + 0.02 * np.random.default_rng(int(h)).random()

    # Past the wall u0 > 0.5 (the minimum is there) the surrogate's gradient is not finite, so
    # every point there needs a zeroth-order estimate, which the budget's last steps cannot pay.
    walled = lambda u: g(u) if u[0] < 0.5 else np.full(2, np.nan)  # noqa: E731
    for grad, budget in itertools.product((g, walled), (1500, 2300, 3100, 1700, 2500)):
        o = Oracle(config(steps=10_000, starts=4), f, grad, [0.2, 0.8])
        st = run_method(o, METHODS[name](), None, False, budget=budget, seed=0)
        assert sum(r["skipped"] for r in st.history) == 0, (budget, [r["tries"] for r in st.history])
        assert fpe(o, st) <= budget and st.best_J <= min(r["train_deployed_after"] for r in st.history)
        pts = [tuple(r[f"param:k{i}"] for i in range(2)) for r in st.history]
        assert all(a != b for a, b in zip(pts, pts[1:]))


def test_guided_es_converges_where_a_biased_gradient_stalls():
    c = np.array([0.5, 0.5, 0.5])
    u0 = np.array([0.2, 0.2, 0.2])
    f, gf = quad(c)
    bias = np.linalg.norm(gf(u0)) * np.array([1.0, -1.0, 0.0]) / np.sqrt(2)  # fixed, of the gradient's norm
    res = {}
    for name in ("gradient", "guided_es"):
        o = Oracle(config(P=3, steps=10_000, n_train=1, learning_rate=0.02), f, lambda u: gf(u) + bias, u0)
        st = run_method(o, METHODS[name](), None, False, budget=3000, seed=0)
        res[name] = st.best_J
    # Plain descent on the biased gradient (Adam, no line search on the true objective) stops
    # near c - bias / 2, where f = |bias|^2 / 4 = 0.27.
    opt = build_optimizer(config(P=3, learning_rate=0.02), 1000)
    update = jax.jit(opt.update)
    u, s = jax.numpy.asarray(u0), opt.init(jax.numpy.asarray(u0))
    for _ in range(1000):
        d, s = update(jax.numpy.asarray(gf(np.asarray(u)) + bias), s, u)
        u = jax.numpy.clip(u + d, 0.0, 1.0)
    assert f(np.asarray(u)) > 0.05
    assert res["guided_es"] < 0.01 and res["guided_es"] < f(np.asarray(u)) / 10
    # The line-searched descent replaces the direction that fails on the true objective by the
    # zeroth-order estimate there, so it converges too.
    assert res["gradient"] < 0.01


def test_alpha_weights_a_smooth_problem_near_one_and_a_step_near_zero():
    cfg = config(zo_pairs=64, n_train=32)
    f, g = quad([0.6, 0.4])
    o = Oracle(cfg, f, g, [0.2, 0.8], spread=1e-4)
    _, info, *_ = Alpha().estimate(o, np.array([0.2, 0.8]), 0, 10, 0)
    assert info["alpha"] > 0.95 and not info["bias_guard"]
    step = lambda u: float(u[0] > 0.5)  # noqa: E731
    o = Oracle(cfg, step, lambda u: np.zeros(2), [0.4999, 0.5])
    _, info, *_ = Alpha().estimate(o, np.array([0.4999, 0.5]), 0, 10, 0)
    assert info["alpha"] < 0.05 and info["bias_guard"]


def test_alpha_weight_is_the_inverse_variance_share():
    rng = np.random.default_rng(0)
    C = 0.1 + rng.normal(0, 0.02, (50, 2))
    G0 = C.sum(0) + rng.normal(0, 1.0, (8, 2))
    a, biased = alpha_weight(C.sum(0), C, G0)
    var1 = 50 * np.trace(np.cov(C, rowvar=False))
    var0 = np.trace(np.cov(G0, rowvar=False)) / 8
    assert not biased and a == pytest.approx(var0 / (var0 + var1), rel=1e-12)
    assert alpha_weight(np.array([np.nan, 0.0]), C, G0) == (0.0, True)


def test_a_blown_up_per_draw_gradient_weighs_zero_without_warnings():
    # Contributions whose squares overflow (a chaotic tangent): an infinite first-order variance,
    # so the zeroth-order estimate takes all the weight, silently.
    C = np.array([[1e200, 0.0], [-1e200, 1.0], [3e199, 2.0]])
    G0 = np.array([[0.5, 0.5], [0.7, 0.3], [0.6, 0.4]])
    with np.errstate(over="raise", invalid="raise"):
        assert alpha_weight(C.sum(0), C, G0) == (0.0, False)
        # The zeroth-order spread overflowing instead: the first-order estimate takes it all.
        C1 = np.array([[0.5, 0.5], [0.7, 0.3], [0.6, 0.4]])
        G1 = np.array([[1e200, 0.0], [-1e200, 1.0], [3e199, 2.0]])
        assert alpha_weight(C1.sum(0), C1, G1) == (1.0, False)


def two_basins():
    """A shallow basin at (0.2, 0.2), f = 0.5 there, and the global one at (0.8, 0.7), f = 0:
    from u0 = (0.25, 0.3) the local slope leads to the shallow one."""
    a, b = np.array([0.2, 0.2]), np.array([0.8, 0.7])

    def f(u):
        u = np.asarray(u, float)
        return float(min(0.5 + 4 * np.sum((u - a) ** 2), 6 * np.sum((u - b) ** 2)))

    def g(u):
        u = np.asarray(u, float)
        la, lb = 0.5 + 4 * np.sum((u - a) ** 2), 6 * np.sum((u - b) ** 2)
        return 8 * (u - a) if la < lb else 12 * (u - b)

    return f, g


def shallow_and_deep():
    """``(f, g, a, b)``: a shallow basin (minimum 0.1 at ``a``) and a deep, narrow one (minimum
    -0.5 at ``b``), with the gradient of whichever is lower."""
    a, b = np.array([0.25, 0.3]), np.array([0.75, 0.7])

    def f(u):
        u = np.asarray(u, float)
        return float(min(0.1 + 4 * np.sum((u - a) ** 2), -0.5 + 30 * np.sum((u - b) ** 2)))

    def g(u):
        u = np.asarray(u, float)
        la, lb = 0.1 + 4 * np.sum((u - a) ** 2), -0.5 + 30 * np.sum((u - b) ** 2)
        return 8 * (u - a) if la < lb else 60 * (u - b)

    return f, g, a, b


@pytest.mark.parametrize("name", ["gradient", "alpha", "guided_es"])
def test_starts_find_the_basin_a_local_method_misses(name):
    f, g = two_basins()
    got = {}
    for starts in (0, 16):
        o = Oracle(config(steps=10_000, starts=starts), f, g, [0.25, 0.3])
        st = run_method(o, METHODS[name](), None, False, budget=3000, seed=3)
        u, J = METHODS[name]().best(st)
        got[starts] = (np.asarray(u), J)
        assert J == pytest.approx(f(u))  # the reported best is the objective at its gains
    assert got[0][1] > 0.45  # without starts: the shallow basin
    assert got[16][1] < 0.01 and np.allclose(got[16][0], [0.8, 0.7], atol=0.05)


def test_explore_keeps_the_initial_gains_when_they_are_best_and_counts_each_point():
    f, g = quad([0.3, 0.6])
    o = Oracle(config(starts=12), f, g, [0.3, 0.6])
    u, J, J0, r = explore(o, 12, seed=0)
    assert np.array_equal(u, [0.3, 0.6]) and J == J0 == 0.0
    assert r == 13 * o.n == o.count["deployed"]
    # A non-finite objective is never chosen, even where it is the only other point.
    o = Oracle(config(starts=4), lambda u: math.nan if u[0] > 0.5 else float(u[1]), g, [0.4, 0.9])
    u, J, _, _ = explore(o, 4, seed=1)
    assert math.isfinite(J) and J <= 0.9 and u[0] <= 0.5 and J == u[1]


def test_a_screen_ranks_the_starts_on_a_few_draws_and_the_best_of_them_on_all():
    """Successive halving: the 12 Sobol points on 4 of the 16 training draws (a screen whose
    objective misranks them), the best ceil(12 * 4 / 16) = 3 of those and the initial gains on
    all 16; the start is the best of these on all draws, the other points follow unevaluated
    in the screen's order; every evaluation counted."""
    from ehss_jax.tune.methods import explore_ranked

    f, g = quad([0.6, 0.4])
    screen_f = lambda u: f(u) + 0.2 * math.cos(25 * u[0])  # noqa: E731
    o = Oracle(config(starts=12, screen=4, n_train=16), f, g, [0.1, 0.9], screen_f=screen_f)
    ranked, J0, r = explore_ranked(o, 12, seed=5)
    (pts, n1), (full, n2) = o.calls
    assert (len(pts), n1, len(full), n2) == (12, 4, 4, None)
    by_screen = sorted(range(12), key=lambda i: screen_f(pts[i]))
    assert np.array_equal(full[0], o.u0) and np.array_equal(full[1:], pts[by_screen[:3]])
    best_full = min(full, key=f)
    # The premise: the screen alone would have picked another start.
    assert not np.array_equal(pts[by_screen[0]], best_full)
    assert np.array_equal(ranked[0][0], best_full) and ranked[0][1] == f(best_full)
    assert [J for _, J in ranked[:4]] == sorted(f(u) for u in full) and J0 == f(o.u0)
    assert all(J is None for _, J in ranked[4:])
    assert np.array_equal(np.array([u for u, _ in ranked[4:]]), pts[by_screen[3:]])
    assert r == 12 * 4 + 4 * 16 == o.count["deployed"]


def test_a_restart_from_a_screened_start_evaluates_it_on_every_draw():
    """The stalled descent of the restart test below, its starts screened on 2 of 16 draws (2
    promoted): restarts past them take screened points, each evaluated on every draw first,
    its objective the one the line search compares against; the costs add up."""
    f, g, _, _ = shallow_and_deep()
    o = Oracle(config(steps=10_000, starts=16, screen=2, n_train=16, optimizer="bfgs"), f, g, [0.3, 0.35],
               screen_f=lambda u: -f(u))  # a screen that ranks the starts upside down
    st = run_method(o, METHODS["gradient"](), None, False, budget=20_000, seed=24)
    restarts = [row for row in st.history if row["restart"]]
    assert len(restarts) > 2  # the premise: past the promoted starts
    for row in restarts:
        u = np.array([row["param:k0"], row["param:k1"]])
        assert row["train_deployed_after"] == f(u)  # on every draw, not the screen's value
    assert st.best_J == f(np.asarray(st.best_u)) < -0.49
    assert st.rollouts + o.fpe_per_grad * st.grad_rollouts == o.count["deployed"] + o.fpe_per_grad * o.count["grad"]


def ill_conditioned():
    """A non-separable quadratic of condition 1e3 in the box: ``(f, gradient, minimum)``."""
    R = np.linalg.qr(np.random.default_rng(0).standard_normal((3, 3)))[0]
    A = R @ np.diag([1e3, 10.0, 1.0]) @ R.T
    c = np.array([0.55, 0.4, 0.6])
    return (lambda x: float(0.5 * (x - c) @ A @ (x - c))), (lambda x: A @ (x - c)), c


@pytest.mark.slow
def test_bfgs_converges_on_an_ill_conditioned_quadratic_where_adam_does_not():
    """A non-separable quadratic of condition 1e3 in the box: 25 BFGS steps with a halving
    line search reach its minimum to 1e-8; Adam's 25 steps at the same learning rate do not
    get within 1e-3. After an accepted pair the inverse Hessian satisfies the secant
    condition H y = s (Nocedal and Wright eq. 6.17)."""
    f, grad, c = ill_conditioned()
    dist, secant = {}, []
    for opt_name in ("bfgs", "adam"):
        opt = build_optimizer(config(P=3, optimizer=opt_name, learning_rate=0.05), 25)
        x = np.array([0.3, 0.7, 0.3])
        s = opt.init(jax.numpy.asarray(x))
        prev = None
        for _ in range(25):
            g = grad(x)
            d, s = opt.update(jax.numpy.asarray(g), s, jax.numpy.asarray(x))
            if opt_name == "bfgs" and prev is not None and (x - prev[0]) @ (g - prev[1]) > 0:
                H = np.asarray(s.inner_state.H)
                secant.append(np.linalg.norm(H @ (g - prev[1]) - (x - prev[0])) / np.linalg.norm(x - prev[0]))
            t = 1.0
            while f(x + t * np.asarray(d)) > f(x) and t > 1e-6:
                t /= 2
            prev = (x, g)
            x = x + t * np.asarray(d)
        dist[opt_name] = np.linalg.norm(x - c)
    assert len(secant) >= 3 and max(secant[:3]) < 1e-8, secant
    assert dist["bfgs"] < 1e-8, dist
    assert dist["adam"] > 1e-3, dist


def test_zeroth_order_with_a_full_rotated_block_is_the_exact_gradient_of_a_quadratic():
    """With ``pairs`` a multiple of the gains the antithetic directions are whole rotated
    frames (``E[e e^T] = I`` exactly on each), so the estimate of a quadratic's gradient is
    exact whatever the rotation; P Gaussian pairs are not."""
    from ehss_jax.tune.methods import directions, zeroth_order

    R = np.linalg.qr(np.random.default_rng(1).standard_normal((3, 3)))[0]
    A = R @ np.diag([30.0, 3.0, 1.0]) @ R.T
    c = np.array([0.5, 0.45, 0.6])
    f = lambda u: float((u - c) @ A @ (u - c))  # noqa: E731
    u = np.array([0.4, 0.5, 0.5])
    o = Oracle(config(P=3, n_train=1), f, lambda u: 2 * A @ (u - c), u)
    for pairs in (3, 6):
        for seed in range(3):
            e = directions(pairs, 3, np.random.default_rng(seed))
            np.testing.assert_allclose(e[:3].T @ e[:3] / 3, np.eye(3), atol=1e-12)
            g, G, r = zeroth_order(o, u, pairs, 0.02, np.random.default_rng(seed))
            np.testing.assert_allclose(g, 2 * A @ (u - c), rtol=1e-9)
            assert r == 2 * pairs and G.shape == (pairs, 3)
    # The Gaussian estimator with as many pairs misses by far more.
    rng = np.random.default_rng(0)
    errs = []
    for _ in range(20):
        E = rng.standard_normal((3, 3))
        est = np.mean([(f(u + 0.02 * e) - f(u - 0.02 * e)) / (2 * 0.02) * e for e in E], axis=0)
        errs.append(np.linalg.norm(est - 2 * A @ (u - c)) / np.linalg.norm(2 * A @ (u - c)))
    assert np.median(errs) > 0.2


def test_alpha_skips_the_first_order_gradient_where_it_weighed_nothing_and_counts_it():
    """A surrogate gradient that is wrong (a fixed bias of ten times the gradient's norm,
    with spread between draws): the bias guard rejects it, so the next LAZY estimates skip
    it; the grad rollouts counted are those of the estimates that computed it, the
    descent still converges on the zeroth-order estimates."""
    from ehss_jax.tune.methods import LAZY

    f, gq = quad([0.6, 0.4])
    bias = np.array([3.0, -3.0])
    o = Oracle(config(steps=30, optimizer="bfgs", zo_pairs=2, sigma=0.01), f, lambda u: gq(u) + bias,
               [0.2, 0.8], spread=0.01)
    st = run_method(o, Alpha(), None, False)
    lazy = [r.get("lazy", 0) for r in st.history]
    assert max(lazy) == LAZY and sum(x > 0 for x in lazy) >= len(lazy) // 2
    assert all(r["alpha"] == 0.0 for r in st.history if r.get("lazy", 0) > 0)
    # The oracle's own count: one gradient per estimate that computed it (and the final
    # check's, counted with the check when the last estimate skipped it).
    extra = o.n if "lazy" in st.info and st.info["lazy"] > 0 else 0
    assert o.count["grad"] == st.grad_rollouts + extra
    assert st.fd_rollouts == o.count["fd"] + (math.ceil(o.n * o.fpe_per_grad) if extra else 0)
    assert st.best_J < 1e-4


def test_a_stalled_descent_restarts_from_the_next_explored_start():
    """The best explored start lies in a shallow basin (minimum 0.1 at a); the deep, narrow one
    (minimum -0.5 at b) holds explored starts of higher objective. After STALL steps without a
    better point the descent moves to the next start, best first, until one lies in the deep
    basin; every restart is at an explored point, with the best point so far kept."""
    from ehss_jax.tune.methods import explore_ranked

    f, g, a, b = shallow_and_deep()

    cfg = config(steps=10_000, starts=16, optimizer="bfgs")
    o = Oracle(cfg, f, g, [0.3, 0.35])
    ranked, _, _ = explore_ranked(Oracle(cfg, f, g, [0.3, 0.35]), 16, seed=24)
    # The premise: the best start is in the shallow basin, a later one in the deep basin.
    assert f(ranked[0][0]) == pytest.approx(0.1 + 4 * np.sum((ranked[0][0] - a) ** 2))
    assert any(np.linalg.norm(u - b) < 0.15 for u, _ in ranked[1:])
    st = run_method(o, METHODS["gradient"](), None, False, budget=3000, seed=24)
    restarts = [r for r in st.history if r["restart"]]
    assert st.restarts == len(restarts) >= 1
    starts = {tuple(np.round(u, 12)) for u, _ in ranked}
    for r in restarts:
        assert tuple(round(r[f"param:k{i}"], 12) for i in range(2)) in starts
    assert st.best_J < -0.49 and np.allclose(st.best_u, b, atol=0.01)
    # Without the other starts (starts = 0) it stays in the shallow basin.
    o0 = Oracle(config(steps=10_000, starts=0, optimizer="bfgs"), f, g, ranked[0][0])
    st0 = run_method(o0, METHODS["gradient"](), None, False, budget=3000, seed=24)
    assert st0.best_J > 0.09 and st0.restarts == 0


def test_a_descent_state_resumes_through_its_json_meta_to_the_same_result():
    """A checkpoint's meta (JSON) keeps the explored starts still queued, the stall count and
    the restarts: a run resumed from it at every step ends where the uninterrupted one does."""
    import json

    from ehss_jax.tune.methods import GradientState

    f, g = two_basins()
    cfg = config(steps=10_000, starts=8, optimizer="bfgs")
    ref = run_method(Oracle(cfg, f, g, [0.25, 0.3]), METHODS["gradient"](), None, False, budget=2000, seed=2)
    o, m = Oracle(cfg, f, g, [0.25, 0.3]), METHODS["gradient"]()
    st = m.init(o, 2000, 2)
    while not m.done(o, st):
        st = m.step(o, st, lambda: 0.0)
        st = GradientState.from_meta(json.loads(json.dumps(st.meta())), st.u, st.opt_state)
    assert st.best_u == ref.best_u and st.best_J == ref.best_J and st.queue == ref.queue
    assert (st.restarts, st.stall, st.step) == (ref.restarts, ref.stall, ref.step)


# ------------------------------------------------------------------ the model-based trust region

@pytest.mark.parametrize("starts", [0, 8])
@pytest.mark.parametrize("name", ["gradient", "alpha"])
def test_the_trust_region_counts_every_evaluation_and_keeps_to_its_budget(name, starts):
    """Each trial, geometry point, start and first-order gradient of a trust-region descent is
    counted (by the oracle, independently); it spends its budget to within one evaluation."""
    f, g, _ = ill_conditioned()
    for budget in (300, 1000):
        o = Oracle(config(P=3, steps=10_000, starts=starts, optimizer="trust_region", sigma=0.01), f, g,
                   [0.3, 0.7, 0.3])
        st = run_method(o, METHODS[name](), None, False, budget=budget, seed=1)
        assert fpe(o, st) == pytest.approx(o.count["deployed"] + o.fpe_per_grad * o.count["grad"], rel=1e-12)
        assert st.rollouts == o.count["deployed"] and st.grad_rollouts == o.count["grad"]
        assert st.fd_rollouts == o.count["fd"]
        assert budget - o.n < fpe(o, st) <= budget


def test_the_trust_region_solves_an_ill_conditioned_quadratic_in_few_evaluations():
    """A non-separable quadratic of condition 1e3: the model of a quadratic is the quadratic,
    so once it has its P (P + 3) / 2 points its step is the Newton step. Alpha in the trust
    region reaches the minimum to 1e-12 within 120 fpe (24 deployed evaluations of 4 draws and
    its first-order gradients); in the BFGS line search, each step paying a full rotated frame
    of zeroth-order pairs, it is still above 1e-5 at 400."""
    f, g, c = ill_conditioned()
    best = {}
    for opt, budget in (("trust_region", 120), ("bfgs", 400)):
        o = Oracle(config(P=3, steps=10_000, optimizer=opt, sigma=0.001, zo_pairs=3), f, g, [0.3, 0.7, 0.3])
        st = run_method(o, Alpha(), None, False, budget=budget, seed=1)
        best[opt] = st.best_J
    assert best["trust_region"] < 1e-12 and best["bfgs"] > 1e-5, best


def test_the_trust_region_crosses_a_wall_where_the_gradient_is_not_finite():
    """Past u0 > 0.6 the surrogate's gradient is NaN; the deployed objective's minimum (0.9,
    0.3) lies beyond. The descent follows the model of the deployed evaluations there and
    reaches it; no step repeats its point and none is skipped."""
    fq, gq = quad([0.9, 0.3])
    g = lambda u: gq(u) if u[0] <= 0.6 else np.full(2, np.nan)  # noqa: E731
    o = Oracle(config(steps=10_000, optimizer="trust_region", sigma=0.01), fq, g, [0.1, 0.9])
    st = run_method(o, METHODS["gradient"](), None, False, budget=800, seed=0)
    h = st.history
    assert sum(r["skipped"] for r in h) == 0
    pts = [tuple(r[f"param:k{i}"] for i in range(2)) for r in h]
    assert all(a != b for a, b in zip(pts, pts[1:]))
    assert st.best_J < 1e-8


def test_the_trust_region_backs_off_where_the_deployed_law_diverges():
    """Where the deployed rollouts diverge (objective NaN past u0 > 0.7, the minimum at 0.69 in
    front of it) a trial there is a failed one: the radius shrinks and the descent converges,
    every objective it keeps finite."""
    fq, gq = quad([0.69, 0.5])
    f = lambda u: fq(u) if u[0] <= 0.7 else math.nan  # noqa: E731
    o = Oracle(config(steps=10_000, optimizer="trust_region", sigma=0.01, learning_rate=0.3), f, gq, [0.2, 0.2])
    st = run_method(o, Alpha(), None, False, budget=600, seed=0)
    assert any(not math.isfinite(f(u)) for us, _ in o.calls for u in us)  # the premise: it tried past the edge
    assert all(math.isfinite(r["train_deployed_after"]) for r in st.history)
    assert math.isfinite(st.best_J) and st.best_J < 1e-8


def test_alpha_in_the_trust_region_mixes_a_good_gradient_and_guards_against_a_biased_one():
    """A quadratic under deterministic noise of 1e-3 (the model's residuals give its gradient a
    variance): an unbiased first-order gradient of small spread weighs most at the first
    points; one with a fixed bias of ten times the gradient's norm is rejected by the bias
    guard (weight 0) and then skipped for LAZY points, fewer gradients computed."""
    fq, gq = quad([0.6, 0.4])

    def f(u):
        h = np.frombuffer(np.asarray(u, float).tobytes(), np.uint32).sum()
        return fq(u) + 1e-3 * np.random.default_rng(int(h)).random()

    grads, first = {}, {}
    for name, bias in (("unbiased", np.zeros(2)), ("biased", np.array([3.0, -3.0]))):
        o = Oracle(config(steps=10_000, optimizer="trust_region", sigma=0.01), f, lambda u: gq(u) + bias, [0.2, 0.8],
                   spread=0.001)
        st = run_method(o, Alpha(), None, False, budget=600, seed=0)
        weighed = [r for r in st.history if "bias_guard" in r]
        first[name] = weighed[0]
        grads[name] = o.count["grad"]
        assert st.grad_rollouts == o.count["grad"] and st.best_J < 1e-3
    assert first["unbiased"]["alpha"] > 0.5 and not first["unbiased"]["bias_guard"]
    assert first["biased"]["alpha"] == 0.0 and first["biased"]["bias_guard"]
    assert grads["biased"] < grads["unbiased"]


def test_a_trust_region_state_resumes_through_its_checkpoint_form_to_the_same_result():
    """The trust region's state (radius, Hessian, the cloud of evaluations) travels as the
    optimiser state's leaves, the rest as JSON meta: a run resumed from them at every step ends
    where the uninterrupted one does, restarts included."""
    import json

    from ehss_jax.tune.methods import GradientState

    f, g = two_basins()
    cfg = config(steps=10_000, starts=8, optimizer="trust_region", sigma=0.01)
    ref = run_method(Oracle(cfg, f, g, [0.25, 0.3]), Alpha(), None, False, budget=1500, seed=2)
    o, m = Oracle(cfg, f, g, [0.25, 0.3]), Alpha()
    st = m.init(o, 1500, 2)
    treedef = jax.tree.structure(build_optimizer(cfg, st.steps).init(jax.numpy.zeros(2)))
    while not m.done(o, st):
        st = m.step(o, st, lambda: 0.0)
        leaves = [jax.numpy.asarray(np.asarray(x)) for x in jax.tree.leaves(st.opt_state)]
        st = GradientState.from_meta(json.loads(json.dumps(st.meta())), st.u, jax.tree.unflatten(treedef, leaves))
    assert ref.restarts >= 1
    assert st.best_u == ref.best_u and st.best_J == ref.best_J and st.queue == ref.queue
    assert (st.restarts, st.stall, st.step, st.rollouts) == (ref.restarts, ref.stall, ref.step, ref.rollouts)
