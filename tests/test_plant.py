import jax.numpy as jnp
import numpy as np

from ehss_jax.plant import PlantParams, project_pressure, saturate, vector_field


def test_derived_figures():
    p = PlantParams()
    wn = float(p.natural_frequency())
    assert abs(wn - 532.0) < 0.5  # rad/s, MODEL.md section 2
    assert abs(wn / (2 * np.pi) - 84.6) < 0.05  # Hz
    assert abs(float(p.max_force()) - 44.85e3) < 10.0  # N
    assert float(p.beta) == 15000.0


def test_vector_field_against_hand_evaluation():
    p = PlantParams()
    x = jnp.array([5e6, 0.02, 0.1])
    u, d = 0.01, 0.1
    dx = np.asarray(vector_field(0.0, x, u, d, p))
    B, Vt, k, alpha, gamma, S, b, mt = 2.2e9, 1e-3, 5.12e-5, 4.1816e-12, 8571, 1.5e-3, 590, 70
    Pd = 299e5
    dx1 = 4 * B / Vt * (k * u * np.sqrt(Pd - 5e6) - alpha * 5e6 / (1 + gamma * 0.01) - S * 0.02)
    dx2 = (S * 5e6 - b * 0.02 - 15000 * 0.1) / mt
    np.testing.assert_allclose(dx, [dx1, dx2, 0.12], rtol=1e-12)
    # Negative current: the flow factor uses Pd + x1.
    dxn = np.asarray(vector_field(0.0, x, -u, d, p))
    dx1n = 4 * B / Vt * (-k * u * np.sqrt(Pd + 5e6) - alpha * 5e6 / (1 + gamma * 0.01) - S * 0.02)
    np.testing.assert_allclose(dxn[0], dx1n, rtol=1e-12)


def test_guards():
    p = PlantParams()
    assert float(saturate(0.2, p)) == 0.05
    assert float(saturate(-0.2, p)) == -0.05
    assert float(saturate(0.2, PlantParams(u_max=jnp.inf))) == 0.2
    x = project_pressure(jnp.array([4e7, 0.0, 0.0]), p)
    assert float(x[0]) == 299e5
    # At the pressure limit the valve cannot push further, and the sqrt stays finite.
    dx = vector_field(0.0, jnp.array([299e5, 0.0, 0.0]), 0.01, 0.0, p)
    assert np.all(np.isfinite(np.asarray(dx)))
