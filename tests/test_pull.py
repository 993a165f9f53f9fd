"""The pulling driver: adaptivity, convergence, vectorisation, bad input."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tree_allclose
from scipy import integrate, optimize

import sbhl_jax as sb


def halved(solver: sb.SolverParams) -> sb.SolverParams:
    return eqx.tree_at(
        lambda s: (s.event_tol, s.release_tol, s.integration_tol),
        solver,
        (solver.event_tol / 2, solver.release_tol / 2, solver.integration_tol / 2),
    )


@pytest.mark.slow
@pytest.mark.parametrize("n_polymers", [1, 40])
def test_rupture_forces_converge_when_tolerance_halved(n_polymers, params):
    pop = sb.sample_population(jax.random.PRNGKey(11), n_polymers, 4)
    coarse = sb.SolverParams(max_steps=60_000)
    a = sb.pull(pop, params, 1e3, 400.0, solver=coarse).events
    b = sb.pull(pop, params, 1e3, 400.0, solver=halved(coarse)).events
    fa, fb = np.asarray(a.force), np.asarray(b.force)
    np.testing.assert_array_equal(np.isfinite(fa), np.isfinite(fb))
    rel = np.abs(fa - fb)[np.isfinite(fa)] / np.abs(fb[np.isfinite(fb)])
    assert rel.max() < 5e-3


def reference_ruptures(lc, loops, params, speed):
    """Independent reference: scipy quadrature and root finding on A1.7-A1.8 at x = v t."""
    from sbhl_jax.polymer.kinetics import k_break, k_end, k_form

    kT, b = params.kT, params.persistence_length

    def force(x, la):
        z = x / la
        return kT / b * (0.25 / (1 - z) ** 2 - 0.25 + z)

    la = lc - sum(loops)
    n_b, t0, i_e0 = len(loops), 0.0, 0.0
    out = []
    while True:

        def g_s(t, la=la, n_b=n_b):
            f = force(speed * t, la)
            return float(k_break(f, params)) * n_b - float(k_form(f, params)) * (lc / b - 2 * n_b)

        def g_e(t, la=la):
            return float(k_end(force(speed * t, la), params))

        t_hi = float(sb.wlc_extension(1500.0, la, params)) / speed  # far past any rupture
        i_s = (
            (lambda t: integrate.quad(g_s, t0, t, epsabs=1e-12, epsrel=1e-10, limit=400)[0] - 1.0)
            if n_b
            else None
        )

        def i_e(t):
            return i_e0 + integrate.quad(g_e, t0, t, epsabs=1e-12, epsrel=1e-10, limit=400)[0] - 1.0  # noqa: E731

        t_s = (
            optimize.brentq(i_s, t0 + 1e-15, t_hi, xtol=1e-15) if n_b and i_s(t_hi) > 0 else np.inf
        )
        t_e = optimize.brentq(i_e, t0, t_hi, xtol=1e-15) if i_e(t_hi) > 0 else np.inf
        if t_e <= t_s:
            out.append(("end", force(speed * t_e, la)))
            return out
        out.append(("sacrificial", force(speed * t_s, la)))
        i_e0 = i_e(t_s) + 1.0
        t0, la, n_b = t_s, la + loops[len(loops) - n_b], n_b - 1


# the integrand grows like exp(50) at the far end of the root bracket; the roots lie far below
@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
def test_single_polymer_matches_independent_quadrature(params):
    lc, loops = 160.0, [20.0, 12.0, 25.0]
    ref = reference_ruptures(lc, loops, params, 1e3)
    pop = sb.Population(contour_length=[lc], hidden_lengths=[loops])
    ev = sb.pull(
        pop, params, 1e3, 400.0, solver=sb.SolverParams(event_tol=1e-5, integration_tol=1e-5)
    ).events.flat()
    assert list(ev["kind"]) == [k for k, _ in ref]
    np.testing.assert_allclose(ev["force"], [f for _, f in ref], rtol=1e-3)


@pytest.mark.slow
def test_vmap_over_speeds_matches_single_runs(params):
    pop = sb.sample_population(jax.random.PRNGKey(0), 3, 2)
    speeds = jnp.array([1e2, 1e3, 1e4])
    batched = jax.vmap(lambda v: sb.pull(pop, params, v, 350.0))(speeds)
    for i, v in enumerate(speeds):
        single = sb.pull(pop, params, float(v), 350.0)
        k = int(batched.n_steps[i])
        assert k == single.time.shape[0]
        # batched code may round differently (XLA vectorises and reorders), never more
        np.testing.assert_allclose(batched.force[i, :k], single.force, rtol=1e-10)
        np.testing.assert_allclose(batched.events.time[i], single.events.time, rtol=1e-10)


@pytest.mark.slow
def test_vmap_over_populations(params):
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    pops = jax.vmap(lambda k: sb.sample_population(k, 4, 3))(keys)
    batched = jax.vmap(lambda p: sb.pull(p, params, 1e3, 350.0))(pops)
    one = sb.pull(jax.tree.map(lambda a: a[1], pops), params, 1e3, 350.0)
    np.testing.assert_allclose(batched.events.force[1], one.events.force, rtol=1e-10)


@pytest.mark.slow
def test_populations_padded_to_the_same_slots_share_one_program(params):
    """The compiled pull sees the slots (whole blocks of 32), not the population's size:
    5 and 30 polymers (32 slots each) run one program; each log has its own polymers."""
    from sbhl_jax.polymer.pull import _pull_jit

    few = sb.pull(sb.sample_population(jax.random.PRNGKey(4), 5, 3), params, 1e3, 350.0)
    compiled = _pull_jit._cache_size()
    many = sb.pull(sb.sample_population(jax.random.PRNGKey(4), 30, 3), params, 1e3, 350.0)
    assert _pull_jit._cache_size() == compiled
    assert few.events.time.shape == (5, 4) and many.events.force.shape == (30, 4)
    assert np.isfinite(few.events.time[:, -1]).all() and np.isfinite(many.events.time[:, -1]).all()


def with_rates(pop, alpha0_scale, alpha_end_scale):
    """`pop` with the given factors on each polymer's α0 and α_e."""
    return sb.Population(
        pop.contour_length, pop.hidden_lengths, pop.n_bonds, pop.exists,
        alpha0_scale=alpha0_scale, alpha_end_scale=alpha_end_scale,
    )  # fmt: skip


@pytest.mark.slow
def test_rate_factors_are_each_polymers_own_alpha(params):
    """A factor on every polymer's α0 and α_e pulls as α0 and α_e times it do; factors
    per polymer follow their polymers through the pull's longest-first sort (a reversed
    population gives the reversed log, bit for bit); a polymer whose sacrificial bonds
    break faster releases its first loop at a lower force."""
    pop = sb.sample_population(jax.random.PRNGKey(4), 30, 3)
    same = sb.pull(with_rates(pop, 7.0, 0.2), params, 1e3, 350.0)
    scaled = eqx.tree_at(
        lambda p: (p.alpha0, p.alpha_end), params, (params.alpha0 * 7.0, params.alpha_end * 0.2)
    )
    tree_allclose(same, sb.pull(pop, scaled, 1e3, 350.0))

    s0, se = jnp.exp(jnp.linspace(-2.0, 2.0, 30)), jnp.exp(jnp.linspace(1.0, -1.0, 30))
    het = sb.pull(with_rates(pop, s0, se), params, 1e3, 350.0)
    backwards = jax.tree.map(lambda a: a[::-1], pop)
    rev = sb.pull(with_rates(backwards, s0[::-1], se[::-1]), params, 1e3, 350.0)
    tree_allclose(het.events, jax.tree.map(lambda a: a[::-1], rev.events))
    assert not np.allclose(het.events.force, same.events.force, equal_nan=True)

    one = jax.tree.map(lambda a: jnp.repeat(a[:1], 3, axis=0), pop)  # three copies
    first = sb.pull(with_rates(one, [0.1, 1.0, 10.0], 1.0), params, 1e3, 350.0).events.force
    assert first[0, 0] > first[1, 0] > first[2, 0]


@pytest.mark.slow
def test_deterministic_given_seed(params):
    pop = sb.sample_population(jax.random.PRNGKey(4), 30, 3)
    a = sb.pull(pop, params, 1e3, 350.0, thresholds="stochastic", key=jax.random.PRNGKey(9))
    b = sb.pull(pop, params, 1e3, 350.0, thresholds="stochastic", key=jax.random.PRNGKey(9))
    c = sb.pull(pop, params, 1e3, 350.0, thresholds="stochastic", key=jax.random.PRNGKey(10))
    np.testing.assert_array_equal(a.force, b.force)
    assert not np.array_equal(
        np.asarray(a.events.force), np.asarray(c.events.force), equal_nan=True
    )


@pytest.mark.slow
def test_bundle_sawtooth_and_energy(params):
    pop = sb.sample_population(jax.random.PRNGKey(8), 100, 4)
    res = sb.pull(pop, params, 1e3, 400.0)
    ev = res.events.flat()
    assert (ev["kind"] == "end").sum() == 100 and (ev["kind"] == "sacrificial").sum() <= 400
    assert int(res.n_attached[-1]) == 0 and float(res.force[-1]) == 0.0
    assert np.all(np.diff(np.asarray(res.time)) > 0)
    # everything stored was dissipated once all polymers detached: the work
    # done on the bundle equals the dissipated energy (to the step error)
    work = np.trapezoid(np.asarray(res.force), np.asarray(res.extension))
    assert float(res.dissipated[-1]) == pytest.approx(work, rel=2e-3)


@pytest.mark.slow
def test_load_unload_bundle_retraces_eq1(params):
    pop = sb.sample_population(jax.random.PRNGKey(1), 50, 4)
    proto = sb.load_unload(1e3, [110.0, 40.0, 300.0])
    res = sb.pull(pop, params, protocol=proto)
    back = (res.time > proto.times[1]) & (res.time <= proto.times[2])
    assert np.all(np.diff(np.asarray(res.extension[back])) < 0)
    # no event while unloading, so the unloading curve is one fixed sum of Eq. (1)
    ev = res.events.flat()
    assert not np.any((ev["time"] > float(proto.times[1])) & (ev["time"] <= float(proto.times[2])))


@pytest.mark.slow
def test_bad_input_is_named(params):
    pop = sb.sample_population(jax.random.PRNGKey(0), 2, 1)
    with pytest.raises(ValueError, match="speed"):
        sb.pull(pop, params, -1.0, 100.0)
    with pytest.raises(ValueError, match="x_max"):
        sb.pull(pop, params, 1e3, 0.0)
    with pytest.raises(ValueError, match="thresholds"):
        sb.pull(pop, params, 1e3, 100.0, thresholds="random")
    with pytest.raises(ValueError, match="key"):
        sb.pull(pop, params, 1e3, 100.0, thresholds="stochastic")
    with pytest.raises(ValueError, match="times"):
        sb.Protocol([0.0, 1.0, 1.0], [0.0, 1.0, 2.0])
    with pytest.raises(RuntimeError, match="max_steps"):
        sb.pull(pop, params, 1e3, 300.0, solver=sb.SolverParams(max_steps=10))


@pytest.mark.slow
@pytest.mark.parametrize("max_steps", [2, 40])
def test_a_full_output_keeps_the_first_steps_of_the_longer_run(max_steps):
    """The step loop records into a window of rows (`window_rows`: 2 rows at max_steps 2,
    16 at 40) copied into the records when full: a run that fills its `max_steps` rows ends
    `output_full` with exactly the first rows of the same pull given room (797 steps)."""
    pop = sb.sample_population(jax.random.PRNGKey(2), 5, 3)
    whole = sb.pull(pop, speed=1e3, x_max=300.0)
    solver = sb.SolverParams(max_steps=max_steps)
    cut = sb.pull(pop, speed=1e3, x_max=300.0, solver=solver, throw=False)
    assert sb.RESULTS(int(cut.result)) == sb.RESULTS.output_full
    assert int(cut.n_steps) == max_steps < int(whole.n_steps)
    for name in ("time", "extension", "force", "n_attached", "dissipated", "work"):
        np.testing.assert_array_equal(getattr(cut, name), getattr(whole, name)[:max_steps])


@pytest.mark.slow
def test_pull_on_shrinking_prefixes_changes_no_number(params):
    """A bundle pull works on the slots (longest first) that hold every attached polymer
    (MODEL.md, "Slot layout"): the same forces and event log, in the population's order,
    as a pull that steps every polymer."""
    from sbhl_jax.polymer.kinetics import make_tables
    from sbhl_jax.polymer.pull import slot_prefixes

    pop = sb.sample_population(jax.random.PRNGKey(5), 2000, 4)
    solver = sb.SolverParams(max_steps=60_000, min_level_slots=1)  # narrow even this bundle
    assert len(slot_prefixes(make_tables(pop), solver)) == 4  # 2016, 1024, 512, 256
    narrow = sb.pull(pop, params, 1e3, 400.0, solver=solver)
    full = sb.pull(pop, params, 1e3, 400.0, solver=dataclasses.replace(solver, column_levels=1))
    assert int(narrow.n_trials) == int(full.n_trials)
    np.testing.assert_allclose(narrow.force, full.force, rtol=1e-12, atol=1e-9)
    for name in ("time", "extension", "force"):
        a, b = getattr(narrow.events, name), getattr(full.events, name)
        np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b))
        np.testing.assert_allclose(a, b, rtol=1e-12)
