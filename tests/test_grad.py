import jax
import numpy as np

from ehss_jax.closed_loop import rollout
from ehss_jax.scenarios import build
import equinox as eqx


def test_grad_of_metric_wrt_gain_matches_central_differences():
    """MODEL.md 6: with a boundary layer phi = 1000 the gradient through the
    sampled loop is finite and agrees with central differences."""
    scn = build("fig4.10", {"sim.ts": "1e-4", "sim.t_final": "0.5", "controller.phi": "1000"})

    def loss(lam_max):
        s = eqx.tree_at(lambda s: s.controller.lam_max, scn, lam_max)
        return rollout(s, block=100).ise

    f = jax.jit(loss)
    g = float(jax.jit(jax.grad(loss))(35.0))
    h = 1e-3
    fd = (float(f(35.0 + h)) - float(f(35.0 - h))) / (2 * h)
    assert np.isfinite(g) and g != 0.0
    assert abs(g - fd) <= 0.02 * abs(fd), (g, fd)


def test_grad_through_output_feedback_matches_central_differences():
    """Gradients flow through the observer integrated with the plant: d(ise)/d(omega) and
    d(est_rms_position)/d(omega) of the high-gain observer, with sensor noise, against
    central differences."""
    scn = build("fig5.4-hg", {"sim.ts": "1e-4", "sim.t_final": "0.3", "controller.phi": "1000",
                              "sensor.noise_std": "1e-5", "sensor.seed": "3"})

    def loss(omega, which):
        s = eqx.tree_at(lambda s: s.observer.omega, scn, omega)
        m = rollout(s, block=100)
        return m.ise if which == "ise" else m.est_rms_position

    for which in ("ise", "est"):
        f = jax.jit(lambda w: loss(w, which))
        g = float(jax.jit(jax.grad(lambda w: loss(w, which)))(800.0))
        h = 0.5
        fd = (float(f(800.0 + h)) - float(f(800.0 - h))) / (2 * h)
        assert np.isfinite(g) and g != 0.0
        assert abs(g - fd) <= 0.02 * abs(fd), (which, g, fd)


def test_value_and_grad_helper_agrees_with_central_differences_in_both_modes():
    """ehss_jax.gradients.value_and_grad over two gains of a small batch, forward and
    reverse mode (two block sizes), against central differences of the same objective."""
    import jax.numpy as jnp

    from ehss_jax.closed_loop import broadcast
    from ehss_jax.gradients import value_and_grad

    base = broadcast(build("fig4.16-tv", {"sim.ts": "1e-4", "sim.t_final": "0.3", "controller.phi": "1000"}), 3)
    base = eqx.tree_at(lambda s: s.plant.dkl, base, jnp.array([-2000.0, 0.0, 2500.0]))

    def objective(block):
        def f(g):
            b = eqx.tree_at(lambda s: (s.controller.lam_max, s.controller.eps1), base,
                            (jnp.full(3, g[0]), jnp.full(3, g[1])))
            m = jax.vmap(lambda s: rollout(s, block=block))(b)
            return jnp.mean(m.ise + m.control_effort)
        return f

    g0 = jnp.array([35.0, 0.9])
    f = jax.jit(objective(100))
    fd = []
    for i, h in enumerate((1e-3, 1e-5)):
        e = jnp.zeros(2).at[i].set(h)
        fd.append((float(f(g0 + e)) - float(f(g0 - e))) / (2 * h))
    fd = np.array(fd)
    results = {}
    for mode, block in (("forward", 100), ("reverse", 100), ("reverse", 7)):
        v, g = jax.jit(value_and_grad(objective(block), mode))(g0)
        np.testing.assert_allclose(float(v), float(f(g0)), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(g), fd, rtol=0.02)
        results[(mode, block)] = np.asarray(g)
    np.testing.assert_allclose(results[("forward", 100)], results[("reverse", 100)], rtol=1e-8)
    np.testing.assert_allclose(results[("reverse", 7)], results[("reverse", 100)], rtol=1e-8)
