"""The chain's equilibrium and the crack metrics (SPEC 5-8); the quasistatic solver is
tested in tests/test_quasistatic.py, the drivers that run it in tests/test_simulate.py."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import optimize

import sbhl_jax as sb
from sbhl_jax.chain.equilibrium import newton_equilibrium, residual
from sbhl_jax.chain.fibril import init_history
from sbhl_jax.chain.layout import chain_tables
from sbhl_jax.polymer.kinetics import init_bonds
from sbhl_jax.study import metrics


def small_config(**solver):
    return sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=8, length=160.0),
        population=sb.PopulationParams(density=1.0, n_bonds=3),
        loading=sb.LoadingParams(duration=0.25),
        solver=sb.SolverParams(dt_max=5e-4, **solver),
    ).resolved()


@pytest.mark.slow
def test_newton_matches_independent_root_finder():
    cfg = small_config()
    tables = chain_tables(jax.random.PRNGKey(0), cfg)
    bonds = init_bonds(tables, cfg.polymer, 0.0)
    hist = init_history(cfg.fibril.n_blocks - 1)
    u0 = 2.0  # a load step from rest, guess: the unloaded chain
    guess = jnp.zeros((cfg.fibril.n_blocks,)).at[0].set(u0)
    eq = newton_equilibrium(guess, hist, bonds, tables, cfg)
    u, converged = eq.u, eq.converged
    assert bool(converged)

    def r(free):
        full = jnp.concatenate([jnp.array([u0]), jnp.asarray(free)])
        return np.asarray(residual(full, hist, bonds, tables, cfg)[0])

    ref = optimize.root(r, np.full(cfg.fibril.n_blocks - 1, u0), method="hybr", tol=1e-13)
    scale = float(residual(u, hist, bonds, tables, cfg)[1])
    assert np.max(np.abs(r(ref.x))) < 1e-9 * scale  # the reference did converge
    np.testing.assert_allclose(np.asarray(u[1:]), ref.x, rtol=1e-10, atol=1e-9)
    # the polymers hold the fibril back: displacements decrease away from the edge
    assert np.all(np.diff(np.asarray(u)) < 0)


def test_config_errors_name_field_and_value():
    with pytest.raises(ValueError, match="speed"):
        sb.LoadingParams(speed=-1.0)
    with pytest.raises(ValueError, match="thresholds"):
        sb.ChainConfig(thresholds="maybe")
    with pytest.raises(ValueError, match="density"):
        sb.ChainConfig(population=sb.PopulationParams(density=0.0))
    with pytest.raises(ValueError, match="polymers per block"):
        sb.simulate(sb.ChainConfig(population=sb.PopulationParams(density=0.01)))
    with pytest.raises(TypeError, match="ChainConfig"):
        sb.simulate({"density": 25})


def synthetic(times, cracks, f=None, inst=np.nan):
    k = len(times)
    f = np.linspace(0, 1, k) if f is None else f
    return types.SimpleNamespace(
        time=np.asarray(times),
        crack_length=np.asarray(cracks),
        f_avg=np.asarray(f),
        interface_force=100.0 * np.asarray(f),
        edge_displacement=1000 * np.asarray(times),
        n_attached=np.where(np.asarray(cracks) >= 100, 0, 5),
        n_outputs=k,
        energy={"dissipated": np.linspace(0, 10, k)},
        instability_time=inst,
    )


def test_crack_metrics_on_a_known_history():
    # crack jumps every 1 ms (20 nm / ms = 2e4 nm/s) for 5 blocks, then runs away
    t = np.round(np.arange(0, 0.0121, 0.0005), 6)
    c = np.zeros_like(t)
    for j, tj in enumerate([0.002, 0.003, 0.004, 0.005, 0.006]):
        c[t >= tj] = 20.0 * (j + 1)
    c[t >= 0.0065] = 140.0
    c[t >= 0.0070] = 200.0
    m = sb.crack_metrics(synthetic(t, c), method="runaway")
    assert m["initiation_time"] == pytest.approx(0.002)
    assert m["stable_speed"] == pytest.approx(2e4, rel=1e-9)
    assert m["critical_length"] == pytest.approx(100.0)
    assert m["dynamic_onset"] == "runaway"
    # a quasistatic instability before the runaway ends the stable regime there
    m2 = sb.crack_metrics(synthetic(t, c, inst=0.0045), method="runaway")
    assert m2["critical_length"] == pytest.approx(60.0) and m2["dynamic_onset"] == "instability"
    for method in ("breakpoint", "runaway"):
        m3 = sb.crack_metrics(synthetic(t, c, inst=0.0045), method=method)
        assert m3["critical_length"] == pytest.approx(60.0), method
    with pytest.raises(ValueError, match="method must be one of"):
        sb.crack_metrics(synthetic(t, c), method="knee")


def _diverging_history(rng, breakpoint, speed=5e4, jump=10.0, decay=200.0, jitter=0.05):
    """Arrival times of a crack at blocks of 20 nm: linear growth at `speed` (nm/s) up to
    `breakpoint` (nm), then a runaway `jump` times faster that keeps accelerating (e-fold
    every `decay` nm), each block's interval jittered by `jitter` (relative)."""
    c = 20.0 * np.arange(1, 101)
    v = np.where(c <= breakpoint, speed, jump * speed * np.exp((c - breakpoint) / decay))
    dt = 20.0 / v * np.clip(1.0 + jitter * rng.standard_normal(c.size), 0.05, None)
    return c, 0.17 + np.cumsum(dt)


@pytest.mark.parametrize("breakpoint", [300.0, 500.0, 700.0])
def test_breakpoint_metric_recovers_a_known_critical_size_and_speed(breakpoint):
    # within one block and 5 %, for every documented min_points
    rng = np.random.default_rng(int(breakpoint))
    for _ in range(10):
        c, t = _diverging_history(rng, breakpoint)
        res = synthetic(t, c)
        res.block_detach_time, res.block_length = t, 20.0
        for min_points in (3, 5, 10):
            m = sb.crack_metrics(res, min_points=min_points)
            assert abs(m["critical_length"] - breakpoint) <= 20.0, (min_points, m)
            assert m["stable_speed"] == pytest.approx(5e4, rel=0.05), (min_points, m)
            assert m["dynamic_onset"] == "runaway" and m["runaway_speed"] > 3 * m["stable_speed"]
            # the fitted breakpoint itself lies between the last slow and the first fast block
            c_b = metrics.two_segment_fit(c, t, min_points)[0]
            assert breakpoint - 20.0 <= c_b <= breakpoint + 40.0


def test_breakpoint_metric_without_acceleration_keeps_the_whole_history():
    # a crack that never speeds up has no breakpoint: the regime is the whole history
    c = 20.0 * np.arange(1, 41)
    t = 0.1 + c / 4e4
    c_b, _, speed, after = metrics.two_segment_fit(c, t)
    assert speed == pytest.approx(4e4, rel=1e-9) and after == pytest.approx(4e4, rel=1e-6)
    res = synthetic(t, c)
    res.block_detach_time, res.block_length = t, 20.0
    m = sb.crack_metrics(res)
    assert m["critical_length"] == 800.0 and m["dynamic_onset"] == "none"
    assert m["stable_speed"] == pytest.approx(4e4, rel=1e-9)


def test_exact_crack_jumps_from_detachment_times():
    from sbhl_jax.study.metrics import exact_crack_jumps

    t, c = exact_crack_jumps(np.array([0.3, 0.1, 0.35, 0.35, np.nan, 0.2]), 20.0)
    # block 1 went first but the tip needs block 0: it arrives at 0.3 over 40 nm
    np.testing.assert_allclose(t, [0.3, 0.35])
    np.testing.assert_allclose(c, [40.0, 80.0])
    assert exact_crack_jumps(np.array([np.nan, 0.1]), 20.0)[0].size == 0


@pytest.mark.slow
def test_chain_tables_keep_each_polymers_rate_factors():
    """With spreads of α0 and α_e, the column layout moves each polymer's factors with
    it: the tables hold the population's (Lc, factor on α0, factor on α_e) triples."""
    from sbhl_jax.chain.config import sample_chain_population
    from sbhl_jax.chain.layout import chain_tables

    cfg = sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=4, length=80.0),
        population=sb.PopulationParams(
            density=2.0, n_bonds=2, alpha0_spread=0.5, alpha_end_spread=0.3
        ),
    ).resolved()
    key = jax.random.PRNGKey(2)
    pop = sample_chain_population(jax.random.split(key)[0], cfg)  # chain_tables' own draw
    tables = chain_tables(key, cfg)

    def triples(lc, s0, se, exists):
        keep = np.asarray(exists).ravel()
        cols = (np.asarray(a).ravel()[keep] for a in (lc, s0, se))
        return sorted(zip(*cols, strict=True))

    want = triples(pop.contour_length, pop.alpha0_scale, pop.alpha_end_scale, pop.exists)
    got = triples(tables.contour_length, tables.alpha0_scale, tables.alpha_end_scale, tables.exists)
    assert len(want) == 4 * 40 and got == want
