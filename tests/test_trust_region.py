"""The model-based trust region's parts (``ehss_jax.tune.trust_region``) against analytic
values and independent computations: the quadratic model of a quadratic, the subproblem's
minimum against a dense search of the ball, the direction the points miss."""

import jax.numpy as jnp
import numpy as np
import pytest

from ehss_jax.tune import trust_region as TR


def quadratic(seed=0, P=3):
    rng = np.random.default_rng(seed)
    R = np.linalg.qr(rng.standard_normal((P, P)))[0]
    A = R @ np.diag(np.linspace(40.0, -5.0, P)) @ R.T  # indefinite
    b = rng.standard_normal(P)
    return (lambda x: float(0.3 + b @ x + 0.5 * x @ A @ x)), (lambda x: b + A @ x), A


def state_with(x0, pts, f, delta=0.05):
    st = TR.trust_region(delta).init(jnp.asarray(x0))
    return TR.add(st, pts, [f(p) for p in pts])


def test_the_model_of_a_quadratic_is_the_quadratic_and_its_gradient_has_no_variance():
    """With at least P (P + 3) / 2 points around the centre the least-squares model of a
    quadratic is that quadratic (gradient and Hessian to round-off), and the residuals give
    its gradient no variance; with fewer points it still interpolates every one of them."""
    f, grad, A = quadratic()
    x0 = np.array([0.4, 0.5, 0.6])
    rng = np.random.default_rng(1)
    pts = x0 + 0.05 * rng.uniform(-1, 1, (14, 3))
    g, H, cov = TR.fit(state_with(x0, pts, f), x0, f(x0))
    np.testing.assert_allclose(g, grad(x0), rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(H, A, rtol=1e-6, atol=1e-6)
    assert cov is not None and np.trace(cov) < 1e-16
    # Five points: underdetermined, so no variance; the model passes through each point.
    st = state_with(x0, pts[:5], f)
    g, H, cov = TR.fit(st, x0, f(x0))
    assert cov is None
    for p in pts[:5]:
        d = p - x0
        assert f(x0) + g @ d + 0.5 * d @ H @ d == pytest.approx(f(p), rel=1e-10, abs=1e-12)


def test_the_model_uses_only_the_points_near_the_centre():
    """A point beyond REACH radii (from another basin) does not enter the fit: the model of a
    quadratic stays exact with a far point of some other function in the cloud."""
    f, grad, A = quadratic(2)
    x0 = np.array([0.3, 0.3, 0.3])
    pts = x0 + 0.05 * np.random.default_rng(3).uniform(-1, 1, (14, 3))
    st = state_with(x0, pts, f)
    st = TR.add(st, [x0 + TR.REACH * 0.05 * 1.01 * np.array([1.0, 0, 0])], [123.0])
    g, H, _ = TR.fit(st, x0, f(x0))
    np.testing.assert_allclose(g, grad(x0), rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("seed", range(4))
def test_the_subproblem_step_is_the_minimum_of_the_model_on_the_ball(seed):
    """Against a dense random search of the ball (200 000 points, an independent computation):
    no point of the ball has a lower model value than the step, which stays in the ball; for
    a positive definite Hessian whose Newton step lies inside, it is the Newton step."""
    rng = np.random.default_rng(seed)
    P, delta = 3, 0.1
    R = np.linalg.qr(rng.standard_normal((P, P)))[0]
    H = R @ np.diag(rng.uniform(-20, 20, P)) @ R.T
    g = rng.standard_normal(P)
    x = np.full(P, 0.5)  # far from the box's faces: the clip does nothing
    s = TR.subproblem(g, H, delta, x)
    m = lambda d: d @ g + 0.5 * np.einsum("ki,ij,kj->k", d, H, d) if d.ndim == 2 else g @ d + 0.5 * d @ H @ d  # noqa: E731
    assert np.linalg.norm(s) <= delta * (1 + 1e-9)
    v = rng.standard_normal((200_000, P))
    v *= (delta * rng.uniform(0, 1, (len(v), 1)) ** (1 / P)) / np.linalg.norm(v, axis=1, keepdims=True)
    assert m(s) <= m(v).min() + 1e-9
    Hp = R @ np.diag([5.0, 8.0, 12.0]) @ R.T
    g_small = 0.1 * g
    np.testing.assert_allclose(TR.subproblem(g_small, Hp, delta, x), -np.linalg.solve(Hp, g_small), rtol=1e-10)


def test_the_subproblem_step_stays_in_the_box():
    """At a face of the box the step is clipped into it: a gain on its bound stays there."""
    s = TR.subproblem(np.array([-1.0, 0.2, 0.0]), np.eye(3), 0.1, np.array([1.0, 0.5, 0.5]))
    assert 1.0 + s[0] == 1.0 and np.linalg.norm(s) > 0


def test_the_direction_the_points_miss():
    """Points along two axes around the centre miss the third: that is the direction to
    restore (up to its sign); with the third present they span the region."""
    x0 = np.array([0.5, 0.5, 0.5])
    pts = [x0 + 0.04 * e for e in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([-1.0, 0, 0]))]
    f = lambda x: float(np.sum(x))  # noqa: E731
    st = state_with(x0, pts, f)
    d = TR.missing_direction(st, x0, np.random.default_rng(0))
    np.testing.assert_allclose(np.abs(d), [0.0, 0.0, 1.0], atol=1e-12)
    st = TR.add(st, [x0 + 0.04 * np.array([0, 0, 1.0])], [0.0])
    assert TR.missing_direction(st, x0, np.random.default_rng(0)) is None


def test_the_radius_grows_after_a_good_full_step_and_shrinks_to_its_floor():
    assert TR.radius(0.1, 0.9, 0.1, True, 1e-3) == 0.2
    assert TR.radius(0.1, 0.9, 0.05, True, 1e-3) == 0.1  # inside the region: no evidence to grow
    assert TR.radius(0.1, 0.05, 0.1, True, 1e-3) == 0.05
    assert TR.radius(0.1, 0.05, 0.1, False, 1e-3) == 0.1  # the geometry, not the radius, is at fault
    assert TR.radius(0.0015, -1.0, 0.0015, True, 1e-3) == 1e-3
    assert TR.radius(0.4, 1.0, 0.4, True, 1e-3) == TR.MAX_RADIUS


def test_the_cloud_keeps_the_last_evaluations_and_leaves_out_non_finite_ones():
    st = TR.trust_region(0.05).init(jnp.zeros(2))
    st = TR.add(st, [[0.1, 0.1], [0.2, 0.2]], [1.0, np.nan])
    assert int(st.count) == 1 and np.isinf(np.asarray(st.F)[1:]).all()
    for i in range(TR.CLOUD + 5):
        st = TR.add(st, [[0.001 * i, 0.0]], [float(i)])
    F = np.asarray(st.F)
    assert int(st.count) == TR.CLOUD + 6 and sorted(F) == list(range(5, TR.CLOUD + 5))
