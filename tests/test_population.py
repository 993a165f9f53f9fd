"""Polymer populations (paper 2.2-2.3)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import sbhl_jax as sb


@pytest.mark.slow
def test_contour_lengths_and_loops_are_uniform():
    key = jax.random.PRNGKey(1)
    n, n_bonds = 3000, 4
    pop = sb.sample_population(key, n, n_bonds)
    lc = np.asarray(pop.contour_length)
    assert stats.kstest((lc - 75.0) / 150.0, "uniform").pvalue > 0.01
    # each loop ~ U(0, C Lc / N): scaled by its bound it is U(0, 1)
    u = np.asarray(pop.hidden_lengths) / (lc[:, None] / n_bonds)
    for k in range(n_bonds):
        assert stats.kstest(u[:, k], "uniform").pvalue > 0.01


@pytest.mark.slow
def test_initial_length_positive_with_redraws():
    params = sb.PopulationParams(hidden_coeff=1.0, min_initial_length=1.0)
    for n_bonds in (1, 2, 8):
        pop = sb.sample_population(jax.random.PRNGKey(n_bonds), 2000, n_bonds, params)
        assert float(jnp.min(pop.initial_length)) > 1.0
    # C = 2 makes many draws fail: they are redrawn, never kept
    pop = sb.sample_population(
        jax.random.PRNGKey(0), 2000, 1, sb.PopulationParams(hidden_coeff=2.0)
    )
    assert float(jnp.min(pop.initial_length)) > 1.0
    lc = np.asarray(pop.contour_length)
    h = np.asarray(pop.hidden_lengths[:, 0])
    # given acceptance (h < Lc - 1), h/(2 Lc) is uniform on (0, (Lc-1)/(2Lc)): about half the draws
    assert 0.3 < np.mean(h / lc) < 0.7


@pytest.mark.slow
def test_zero_bonds_and_zero_polymers():
    pop = sb.sample_population(jax.random.PRNGKey(0), 5, 0)
    assert pop.hidden_lengths.shape == (5, 0)
    np.testing.assert_array_equal(pop.initial_length, pop.contour_length)
    res = sb.pull(pop, speed=1e3, x_max=300.0)
    assert res.events.time.shape == (5, 1)
    assert np.all(np.isfinite(res.events.time[:, 0]))  # every end bond broke
    empty = sb.sample_population(jax.random.PRNGKey(0), 0, 3, max_polymers=4)
    assert not bool(jnp.any(empty.exists))
    res = sb.pull(empty, speed=1e3, x_max=10.0)
    assert float(jnp.max(jnp.abs(res.force))) == 0.0


@pytest.mark.slow
def test_padded_slots_carry_no_force_and_change_nothing():
    key = jax.random.PRNGKey(3)
    small = sb.sample_population(key, 20, 3)
    padded = sb.sample_population(key, 20, 3, max_polymers=32)
    # the same first polymers whatever the padding
    np.testing.assert_array_equal(padded.contour_length[:20], small.contour_length)
    np.testing.assert_array_equal(padded.hidden_lengths[:20], small.hidden_lengths)
    assert not bool(jnp.any(padded.exists[20:]))
    a = sb.pull(small, speed=1e3, x_max=250.0)
    b = sb.pull(padded, speed=1e3, x_max=250.0)
    np.testing.assert_allclose(b.force, a.force, rtol=1e-12)
    assert np.all(np.isnan(b.events.time[20:]))


def test_density_sweep_is_one_vmapped_batch():
    key = jax.random.PRNGKey(0)
    counts = jnp.array([5, 10, 20])
    pops = jax.vmap(lambda n: sb.sample_population(key, n, 2, max_polymers=20))(counts)
    np.testing.assert_array_equal(jnp.sum(pops.exists, axis=1), counts)
    np.testing.assert_array_equal(pops.contour_length[0], pops.contour_length[2])


def test_explicit_population_checks():
    with pytest.raises(ValueError, match="L0"):
        sb.Population(contour_length=[100.0], hidden_lengths=[[60.0, 50.0]])
    with pytest.raises(ValueError, match="contour_length"):
        sb.Population(contour_length=[-1.0], hidden_lengths=[[0.0]])
    with pytest.raises(ValueError, match="hidden_lengths"):
        sb.Population(contour_length=[100.0, 90.0], hidden_lengths=[[1.0]])
    with pytest.raises(ValueError, match="n_bonds"):
        sb.Population(contour_length=[100.0], hidden_lengths=[[1.0]], n_bonds=3)
    pop = sb.Population(contour_length=[100.0, 120.0], hidden_lengths=[[10.0, 5.0], [1.0, 2.0]])
    np.testing.assert_allclose(pop.initial_length, [85.0, 117.0])
    np.testing.assert_allclose(pop.available_length_table()[0], [85.0, 95.0, 100.0])


def test_sample_population_bad_counts():
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="n_polymers"):
        sb.sample_population(key, -1, 2)
    with pytest.raises(ValueError, match="n_bonds"):
        sb.sample_population(key, 3, 1.5)
    with pytest.raises(ValueError, match="max_polymers"):
        sb.sample_population(key, 10, 2, max_polymers=5)
    # the parameters passed where the bond count goes, or as a number: named, not int()'s error
    with pytest.raises(TypeError, match="sample_population.n_bonds must be a number"):
        sb.sample_population(key, 20, sb.PopulationParams())
    with pytest.raises(TypeError, match="params must be a PopulationParams, got 3"):
        sb.sample_population(key, 20, 4, 3)


def test_rate_spreads_draw_log_normal_factors_and_change_no_polymer():
    """PopulationParams' spreads give each polymer factors exp(σ z) on α0 and α_e, from
    a key stream of their own: the same contour lengths and loops as without them, the
    same first polymers whatever the padding; no spread, no factors."""
    key = jax.random.PRNGKey(3)
    n = 2000
    plain = sb.sample_population(key, n, 3)
    assert plain.alpha0_scale is None and plain.alpha_end_scale is None
    spreads = sb.PopulationParams(alpha0_spread=0.5, alpha_end_spread=0.2)
    pop = sb.sample_population(key, n, 3, spreads)
    np.testing.assert_array_equal(pop.contour_length, plain.contour_length)
    np.testing.assert_array_equal(pop.hidden_lengths, plain.hidden_lengths)
    z0 = np.log(np.asarray(pop.alpha0_scale)) / 0.5
    ze = np.log(np.asarray(pop.alpha_end_scale)) / 0.2
    for z in (z0, ze):  # N(0, 1)
        assert stats.kstest(z, "norm").pvalue > 1e-3
    assert abs(np.corrcoef(z0, ze)[0, 1]) < 4 / np.sqrt(n)  # independent draws
    padded = sb.sample_population(key, n, 3, spreads, max_polymers=n + 48)
    np.testing.assert_array_equal(padded.alpha0_scale[:n], pop.alpha0_scale)


@pytest.mark.parametrize("field", ["alpha0_spread", "alpha_end_spread"])
@pytest.mark.parametrize("value", [-0.1, float("nan"), float("inf")])
def test_a_rate_spread_must_be_finite_and_not_negative(field, value):
    with pytest.raises(ValueError, match=f"PopulationParams.{field} must be finite and >= 0"):
        sb.PopulationParams(**{field: value})


def test_a_rate_spread_is_a_plain_number():
    # static (it decides whether the polymers carry rate factors): an array is refused
    # (equinox warns of the array as it sets the field, before the check refuses it)
    with (
        pytest.warns(UserWarning, match="set as static"),
        pytest.raises(TypeError, match="PopulationParams.alpha0_spread must be a number"),
    ):
        sb.PopulationParams(alpha0_spread=np.array(0.5))


def test_rate_factors_of_a_population_are_checked():
    lc, h = [100.0, 120.0], [[10.0], [10.0]]
    with pytest.raises(ValueError, match="Population.alpha0_scale must be finite and > 0"):
        sb.Population(lc, h, alpha0_scale=[1.0, 0.0])
    with pytest.raises(ValueError, match="alpha_end_scale must be a scalar or of the shape"):
        sb.Population(lc, h, alpha_end_scale=[1.0, 1.0, 1.0])
    pop = sb.Population(lc, h, alpha0_scale=2.0)  # a scalar: the same for every polymer
    np.testing.assert_array_equal(pop.alpha0_scale, [2.0, 2.0])
    assert pop.alpha_end_scale is None


def test_the_compiled_draw_is_the_draw_op_by_op():
    """`sample_population` runs its draw as one program; op by op (`__wrapped__`, each
    operation dispatched alone) it gives the same contour lengths and loops bit for bit."""
    from sbhl_jax.polymer.population import _sample

    key = jax.random.PRNGKey(3)
    for n, n_bonds, width in ((37, 3, 40), (2000, 8, 2000), (5, 0, 5)):
        compiled = _sample(key, n, n_bonds, sb.PopulationParams(), width, n_bonds, 64)
        op_by_op = _sample.__wrapped__(key, n, n_bonds, sb.PopulationParams(), width, n_bonds, 64)
        for a, b in zip(jax.tree.leaves(compiled), jax.tree.leaves(op_by_op), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
