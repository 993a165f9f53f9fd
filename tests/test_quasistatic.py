"""The quasistatic solver (chain/quasistatic.py, paper A2; SPEC 7) and the stepping it
shares with the Newmark solver (chain/stepping.py): energy account, completeness,
invariance to chunks and column levels, its results, and accept/reject/record."""

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sbhl_jax as sb
from sbhl_jax.chain import quasistatic
from sbhl_jax.chain.layout import chain_tables


def small_config(**solver):
    return sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=8, length=160.0),
        population=sb.PopulationParams(density=1.0, n_bonds=3),
        loading=sb.LoadingParams(duration=0.25),
        solver=sb.SolverParams(dt_max=5e-4, **solver),
    ).resolved()


@pytest.fixture(scope="module")
def small_run():
    return sb.simulate(small_config(), jax.random.PRNGKey(3))


@pytest.mark.slow
def test_energy_balance_small_chain(small_run):
    e = small_run.energy
    k = int(small_run.n_outputs)
    w = np.asarray(e["external_work"])[:k]
    err = np.asarray(e["balance_error"])[:k]
    assert w[-1] > 0
    assert np.max(np.abs(err)) <= 1e-3 * w[-1]
    # everything detached: nothing stays stored in the polymers
    assert int(small_run.n_attached[k - 1]) == 0
    assert float(e["stored_polymers"][k - 1]) == 0.0


def test_run_is_complete_and_monotone(small_run):
    k = int(small_run.n_outputs)
    assert int(small_run.result) == 0
    assert np.all(np.diff(np.asarray(small_run.time[:k])) > 0)
    np.testing.assert_allclose(
        small_run.edge_displacement[:k], 1000.0 * small_run.time[:k], rtol=1e-12
    )
    assert np.all(np.diff(np.asarray(small_run.crack_length[:k])) >= 0)
    assert float(small_run.crack_length[k - 1]) == pytest.approx(160.0)
    np.testing.assert_allclose(small_run.f_avg, small_run.interface_force / 160.0)
    assert int(small_run.ending) == sb.ENDINGS.detached


@pytest.mark.slow
def test_fibril_yield_ends_in_a_reported_quasistatic_instability():
    # a thin fibril (10 nm side: yield force 30 nN) on a strong interface: the
    # first spring yields and softens, equilibrium is lost, the run says when
    cfg = sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=8, length=160.0, side=10.0, mineralization=0.0),
        population=sb.PopulationParams(density=5.0, n_bonds=2),
        loading=sb.LoadingParams(duration=0.25),
        dynamic=sb.DynamicParams(mode="quasistatic"),  # no switch here: see test_dynamic.py
    )
    res = sb.simulate(cfg, jax.random.PRNGKey(0))
    k = int(res.n_outputs)
    assert int(res.result) == sb.RESULTS.qs_instability
    assert int(res.ending) == sb.ENDINGS.instability
    t_inst = float(res.instability_time)
    assert 0.0 < t_inst < 0.25
    assert np.all(np.isfinite(np.asarray(res.block_displacement[:k])))
    yield_force = float(cfg.fibril.yield_force)
    assert float(np.max(res.spring_force[:k])) >= 0.98 * yield_force  # it got there by yielding


def test_nan_in_the_state_stops_with_step_and_block():
    import equinox as eqx

    cfg = small_config()
    # bypass validation to plant a NaN stiffness in the polymer law
    bad = eqx.tree_at(lambda c: c.polymer.kT, cfg, jnp.nan)
    with pytest.raises(FloatingPointError, match=r"trial step \d+.*block \d+"):
        sb.simulate(bad, jax.random.PRNGKey(0))


@pytest.mark.slow
def test_fast_path_matches_float64_with_tolerances_four_times_tighter():
    """At reduced scale: the default step program (mixed-precision
    kinetics, default tolerances, predictive step control) against float64 with every
    step tolerance 4x tighter."""

    cfg = sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=30, length=600.0),
        population=sb.PopulationParams(density=1.0, n_bonds=4),
    )
    s = cfg.solver
    tight = dataclasses.replace(
        s,
        precision="float64",
        event_tol=s.event_tol / 4,
        release_tol=s.release_tol / 4,
        integration_tol=s.integration_tol / 4,
    )
    key = jax.random.PRNGKey(0)
    fast = sb.simulate(cfg, key)
    ref = sb.simulate(dataclasses.replace(cfg, solver=tight), key)
    assert s.precision == "mixed" and s.step_control == "predictive"  # the defaults
    assert int(ref.stats["trial_steps"]) > 2 * int(fast.stats["trial_steps"])
    m_fast, m_ref = sb.crack_metrics(fast), sb.crack_metrics(ref)
    for name in (
        "peak_f_avg",
        "initiation_time",
        "critical_length",
        "stable_speed",
        "energy_dissipated",
    ):
        assert np.isfinite(m_ref[name]) and m_ref[name] > 0, name
        assert m_fast[name] == pytest.approx(m_ref[name], rel=5e-3), name
    for run in (fast, ref):
        k = int(run.n_outputs)
        w = float(run.energy["external_work"][k - 1])
        assert abs(float(run.energy["balance_error"][k - 1])) <= 1e-3 * w


# --------------------------------------------------------------------------
# one step by hand: the shared accept/reject, recording and result rules


@functools.cache
def first_steps(max_trials=200_000):
    """(tables, config, the initial state, a jitted step) of a chain pulled at 0.1 mm/s
    whose outputs are due every 1e-7 s, the first trial step's length."""
    cfg = sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=8, length=160.0),
        population=sb.PopulationParams(density=1.0, n_bonds=3),
        loading=sb.LoadingParams(speed=1e5, duration=1e-3),
        solver=sb.SolverParams(dt_initial=1e-7, output_interval=1e-7, max_trials=max_trials),
    ).resolved()
    tables = chain_tables(jax.random.PRNGKey(0), cfg)
    state = quasistatic.init_state(tables, cfg)
    return tables, cfg, state, jax.jit(lambda s: quasistatic.step(s, tables, cfg))


def leaves(state):
    return {
        jax.tree_util.keystr(k): np.asarray(v)
        for k, v in jax.tree_util.tree_flatten_with_path(state)[0]
    }


#: what a trial changes whether or not it is accepted: its counters and the next step
TRIAL_COUNTERS = (".dt", ".n_trials", ".n_newton", ".rejections")


@pytest.mark.slow
def test_a_rejected_step_keeps_the_state_and_writes_no_row():
    _, _, state, step = first_steps()
    # a first step over the whole loading (100 nm of edge displacement) cannot pass
    coarse = eqx.tree_at(lambda s: s.dt, state, jnp.asarray(1e-3))
    new = step(coarse)
    assert int(new.n_accepted) == 0 and int(new.n_trials) == 1
    assert int(jnp.sum(new.rejections)) >= 1 and float(new.dt) < 1e-3
    before, after = leaves(coarse), leaves(new)
    assert sorted(before) == sorted(after)
    for k in before:
        if not k.startswith(TRIAL_COUNTERS):
            np.testing.assert_array_equal(after[k], before[k], err_msg=k)
    assert int(new.n_out) == 1


def test_an_accepted_step_moves_the_state_and_writes_row_n_out():
    _, _, state, step = first_steps()
    new = step(state)
    assert int(new.n_accepted) == 1 and int(new.n_trials) == 1
    t1 = float(new.t)
    assert t1 == pytest.approx(1e-7, rel=1e-12) and float(new.u[0]) == pytest.approx(1e-2)
    # the output due at 1e-7 s is row 1 (row 0: the unloaded chain); no other row moves
    assert int(new.n_out) == 2
    assert float(new.out.time[1]) == t1
    np.testing.assert_array_equal(new.out.block_displacement[1], new.u)
    for name, a in leaves(new.out).items():
        b = leaves(state.out)[name]
        np.testing.assert_array_equal(np.delete(a, 1, axis=0), np.delete(b, 1, axis=0), name)
    # the next output is not due before 2e-7 s: a step to 1.5e-7 s writes nothing
    short = step(eqx.tree_at(lambda s: s.dt, new, jnp.asarray(0.5e-7)))
    assert int(short.n_accepted) == 2 and int(short.n_out) == 2
    np.testing.assert_array_equal(short.out.time, new.out.time)


@pytest.mark.slow
def test_the_first_failure_sticks_with_its_time():
    # one trial step allowed: the first step reports it, at its own end
    _, cfg, state, step = first_steps(max_trials=1)
    first = step(state)
    assert int(first.result) == sb.RESULTS.max_trials_reached
    assert float(first.fail_time) == float(first.t)
    again = step(first)
    assert int(again.result) == sb.RESULTS.max_trials_reached
    assert float(again.fail_time) == float(first.fail_time) and float(again.t) > float(first.t)
    # a result already set is kept, and its time too (NaN here)
    unstable = eqx.tree_at(
        lambda s: s.result, state, jnp.asarray(int(sb.RESULTS.qs_instability), jnp.int32)
    )
    out = step(unstable)
    assert int(out.result) == sb.RESULTS.qs_instability and np.isnan(float(out.fail_time))
    assert not bool(quasistatic.running(out, cfg))
