"""Worm-like chain force law, Eq. (1)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sbhl_jax as sb

LA = 150.0


def test_force_is_derivative_of_energy(params):
    x = jnp.linspace(-0.985 * LA, 0.985 * LA, 41)
    dU = jax.vmap(jax.grad(lambda x: sb.wlc_energy(x, LA, params)))(x)
    np.testing.assert_allclose(dU, sb.wlc_force(x, LA, params), rtol=1e-12, atol=1e-12)


def test_tangent_is_derivative_of_force(params):
    x = jnp.linspace(-0.985 * LA, 0.985 * LA, 41)
    dF = jax.vmap(jax.grad(lambda x: sb.wlc_force(x, LA, params)))(x)
    np.testing.assert_allclose(dF, sb.wlc_tangent(x, LA, params), rtol=1e-12)


def test_small_extension_limit(params):
    # F -> 3 kT x / (2 b La): the Gaussian-chain spring
    x = jnp.array([1e-4, 1e-3, 1e-2]) * LA
    linear = 3 * params.kT * x / (2 * params.persistence_length * LA)
    rel = np.abs(np.asarray(sb.wlc_force(x, LA, params)) / linear - 1)
    # F b/kT = 3z/2 + 3z^2/4 + O(z^3): the relative error is z/2 to leading order
    np.testing.assert_allclose(rel, 0.5 * np.asarray(x) / LA, rtol=2e-2)
    assert rel[0] < 1e-4


def test_force_odd_energy_even(params):
    x = jnp.linspace(0.0, 0.999 * LA, 17)
    np.testing.assert_array_equal(sb.wlc_force(-x, LA, params), -sb.wlc_force(x, LA, params))
    np.testing.assert_array_equal(sb.wlc_energy(-x, LA, params), sb.wlc_energy(x, LA, params))


def test_closed_form_values(params):
    z = 0.5
    expected = params.kT / params.persistence_length * (0.25 / (1 - z) ** 2 - 0.25 + z)
    assert float(sb.wlc_force(z * LA, LA, params)) == pytest.approx(expected, rel=1e-14)
    u = params.kT * LA / params.persistence_length * (0.25 * (1 / (1 - z) - 1) - z / 4 + z**2 / 2)
    assert float(sb.wlc_energy(z * LA, LA, params)) == pytest.approx(u, rel=1e-14)


def test_regularisation_is_c1_and_finite(params):
    xr = params.z_reg * LA
    eps = 1e-9
    assert float(sb.wlc_force(xr + eps, LA, params)) == pytest.approx(
        float(sb.wlc_force(xr - eps, LA, params)), rel=1e-6
    )
    assert float(sb.wlc_tangent(xr + eps, LA, params)) == pytest.approx(
        float(sb.wlc_tangent(xr - eps, LA, params)), rel=1e-6
    )
    # past the pole: finite, linear, counted
    x = jnp.array([LA, 1.5 * LA, 3 * LA])
    f = sb.wlc_force(x, LA, params)
    assert np.all(np.isfinite(f))
    np.testing.assert_allclose(
        np.diff(np.asarray(f)) / np.diff(np.asarray(x)), sb.wlc_tangent(xr, LA, params), rtol=1e-10
    )
    assert np.all(sb.wlc_regularised(x, LA, params))
    assert not sb.wlc_regularised(0.5 * LA, LA, params)
    g = jax.grad(lambda x: sb.wlc_energy(x, LA, params))(2 * LA)
    assert np.isfinite(g) and float(g) == pytest.approx(float(sb.wlc_force(2 * LA, LA, params)))


def test_gradients_finite_everywhere(params):
    x = jnp.array([0.0, 0.3 * LA, params.z_reg * LA, LA, 2 * LA])
    for fn in (sb.wlc_force, sb.wlc_energy, sb.wlc_tangent):
        gx = jax.vmap(jax.grad(lambda x: fn(x, LA, params)))(x)
        gla = jax.vmap(jax.grad(lambda la, x: fn(x, la, params)), in_axes=(None, 0))(LA, x)
        assert np.all(np.isfinite(gx)) and np.all(np.isfinite(gla))


def test_extension_inverts_force(params):
    f = jnp.array([-40.0, 0.0, 1.0, 50.0, 300.0, 2e5])
    x = sb.wlc_extension(f, LA, params)
    np.testing.assert_allclose(sb.wlc_force(x, LA, params), f, rtol=1e-12, atol=1e-10)
    dxdf = jax.vmap(jax.grad(lambda f: sb.wlc_extension(f, LA, params)))(f)
    np.testing.assert_allclose(dxdf, 1 / sb.wlc_tangent(x, LA, params), rtol=1e-10)


def test_derivative_at_zero_is_the_gaussian_spring(params):
    k0 = 3 * params.kT / (2 * params.persistence_length * LA)
    assert float(jax.grad(lambda x: sb.wlc_force(x, LA, params))(0.0)) == pytest.approx(
        k0, rel=1e-12
    )
    assert float(sb.wlc_tangent(0.0, LA, params)) == pytest.approx(k0, rel=1e-12)
