"""Held segments of the Newmark solver: each block's polymer force as a polynomial while
the bonds are held, the bound on how long they can be held, and held steps against the
full steps that evaluate every polymer (`chain/held.py`, `DynamicParams.held_rtol`); the
guide fits that start Newton, kept up to date as bonds break (`DynamicParams.guide`)."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tree_allclose

import sbhl_jax as sb
from sbhl_jax.chain.equilibrium import block_polymer_force, polymer_force_tangent
from sbhl_jax.chain.held import DEGREE, block_hold, fit_blocks, fit_force, refit, update
from sbhl_jax.chain.layout import columns, per_slot
from sbhl_jax.chain.stepping import ENERGY_FIELDS, kinetics_trial, settled_block_force
from sbhl_jax.polymer.kinetics import commit, hold_time, k_break, k_end, slot_params
from sbhl_jax.polymer.wlc import wlc_force
from sbhl_jax.runs import programs
from sbhl_jax.runs.driver import Phase, drive, quasistatic_done

#: the thin mineralized fibril that yields and slips (tests/test_dynamic.py)
YIELDING = dict(
    fibril=sb.FibrilParams(n_blocks=10, length=200.0, side=20.0, mineralization=1.0),
    population=sb.PopulationParams(density=15.0, n_bonds=2),
)


def _layer(n_blocks=4):
    """(tables, bonds, config) of a small chain at its start, and each block's shortest
    polymer's available length (nm)."""
    fibril = dataclasses.replace(YIELDING["fibril"], n_blocks=n_blocks, length=20.0 * n_blocks)
    cfg = sb.ChainConfig(fibril=fibril, population=YIELDING["population"]).resolved()
    tables, state = programs.setup(jax.random.PRNGKey(3), cfg)
    la = columns(state.bonds.available_length, tables)
    att = columns(state.bonds.attached, tables)
    return tables, state.bonds, cfg, jnp.min(jnp.where(att, la, jnp.inf), axis=0)


def test_a_blocks_polynomial_is_its_polymers_force_within_the_error_estimate():
    """Where the force is analytic on the bracket the estimate bounds the error (here
    10-100 times over) and Markov's inequality, DEGREE² err / half-width, the stiffness's;
    halving the bracket cuts the error by about 2⁸ (degree 7)."""
    tables, bonds, cfg, shortest = _layer()
    v = jnp.asarray([1.0, -1.0, 0.0, 1.0])  # the bracket leans the way a block moves
    for stretch in (0.3, 0.6):  # of the shortest polymer's La
        u = stretch * shortest
        errors = []
        for halfwidth in (0.02, 0.05, 0.1):
            fit, err, _ = fit_blocks(u, v, jnp.full(u.shape, halfwidth), bonds, tables, cfg.polymer)
            assert np.all(np.asarray(fit.lo) < np.asarray(u)) and np.all(np.asarray(u) < fit.hi)
            half = 0.5 * (fit.hi - fit.lo)
            for s in np.linspace(0.0, 1.0, 41):
                x = fit.lo + s * (fit.hi - fit.lo)
                f, k = fit_force(fit, x)
                f_ref, k_ref = block_polymer_force(x, bonds, tables, cfg.polymer)
                assert np.all(np.abs(np.asarray(f - f_ref)) <= np.asarray(err) + 1e-11)
                markov = DEGREE**2 * err / half
                assert np.all(np.abs(np.asarray(k - k_ref)) <= np.asarray(markov) + 1e-9)
            errors.append(np.asarray(err))
        assert np.all(errors[1] < errors[2] / 2**5) and np.all(errors[0] < errors[1] / 2**5)


def test_a_bracket_stops_where_a_polymers_force_law_is_not_analytic():
    """The tangent continuation past z_reg (the force is C¹ there) cuts the bracket, so that
    the Chebyshev coefficients decay geometrically; a bracket reaching the pole's
    neighbourhood gives an estimate as large as its error, which the solver refuses."""
    tables, bonds, cfg, shortest = _layer()
    u = 0.6 * shortest
    fit, err, _ = fit_blocks(
        u, jnp.ones_like(u), jnp.full(u.shape, 2.0), bonds, tables, cfg.polymer
    )
    np.testing.assert_allclose(fit.hi, cfg.polymer.z_reg * shortest, rtol=1e-12)
    worst = 0.0
    for s in np.linspace(0.0, 1.0, 41):
        x = fit.lo + s * (fit.hi - fit.lo)
        miss = np.abs(
            np.asarray(fit_force(fit, x)[0] - block_polymer_force(x, bonds, tables, cfg.polymer)[0])
        )
        worst = np.maximum(worst, miss)
    assert np.all(np.asarray(err) >= worst * (1 - 1e-9))
    assert np.all(np.asarray(err) > 1.0)  # pN: far over any tolerance the solver uses


def test_an_unloading_block_bounds_no_hold():
    """A block unloading over its whole bracket bounds no hold (inf): its rate integrals
    stand still, for any time, at forces whose rates would cross every threshold at once;
    the other blocks keep their bound."""
    tables, bonds, cfg, shortest = _layer()
    p = cfg.polymer
    u = 0.9 * shortest  # stiff polymers: fast rates
    bonds = dataclasses.replace(
        bonds, integral_s=0.999 * bonds.theta_now, integral_e=0.999 * tables.theta_e
    )
    fit, _, ends = fit_blocks(u, jnp.zeros_like(u), jnp.full(u.shape, 2.0), bonds, tables, p)
    tol = cfg.solver.integration_tol
    bound = block_hold(ends, bonds, tables, p, tol)
    frozen = jnp.asarray([False, True, False, True])
    held = block_hold(ends, bonds, tables, p, tol, frozen=frozen)
    assert bool(jnp.all(jnp.isfinite(bound))) and float(jnp.max(bound)) < 1e-3
    np.testing.assert_array_equal(held, jnp.where(frozen, jnp.inf, bound))
    some = jnp.asarray([1, 2])
    w, n = tables.shape
    mine = block_hold(
        ends.reshape(2, w, n)[:, :, some], bonds, tables, p, tol, blocks=some, frozen=frozen[some]
    )
    np.testing.assert_array_equal(mine, held[some])
    # the premise: over a second (10^3 holds of the loading blocks), the unloading blocks'
    # integrals do not move and none of their bonds breaks
    kt = jax.jit(kinetics_trial)(bonds, tables, cfg, fit.hi, 1.0, ~frozen)
    still = np.asarray(per_slot(frozen, tables))  # [M]: the unloading blocks' slots
    assert kt.trial.state.integral_s.shape == still.shape  # every slot advanced
    for name in ("integral_s", "integral_e"):
        np.testing.assert_array_equal(
            np.asarray(getattr(kt.trial.state, name))[still],
            np.asarray(getattr(bonds, name))[still],
        )
    t = kt.trial
    hit = np.asarray(t.slots)[np.asarray((t.slots < tables.n_slots) & (t.hit_s | t.hit_e))]
    assert hit.size > 0 and not np.any(still[hit])  # only the loading blocks' bonds break


def test_no_integral_can_reach_its_threshold_within_the_hold_time():
    tables, bonds, cfg, shortest = _layer()
    u = 0.6 * shortest
    p = cfg.polymer
    # integrals part of the way to their thresholds, so that the hold time is finite
    key = jax.random.PRNGKey(5)
    bonds = dataclasses.replace(
        bonds,
        integral_s=bonds.theta_now * jax.random.uniform(key, bonds.theta_now.shape, maxval=0.999),
        integral_e=tables.theta_e * 0.5,
    )
    fit, _, ends = fit_blocks(u, jnp.zeros_like(u), jnp.full(u.shape, 2.0), bonds, tables, p)
    tol = cfg.solver.integration_tol
    per_block = block_hold(ends, bonds, tables, p, tol)
    hold = float(jnp.min(per_block))
    assert 0.0 < hold < np.inf
    # some blocks' alone (a renewed bracket's), from their polymers' forces
    some = jnp.asarray([2, 0])
    w, n = tables.shape
    mine = block_hold(ends.reshape(2, w, n)[:, :, some], bonds, tables, p, tol, blocks=some)
    np.testing.assert_array_equal(mine, per_block[some])
    # any path of the blocks within their brackets: the integrals stay below threshold,
    # and one trapezoid over the whole time errs by at most `tol`
    la, att = columns(bonds.available_length, tables), columns(bonds.attached, tables)
    sp = slot_params(p, tables, slice(None))
    g_s, g_e = [], []
    for s in np.linspace(0.0, 1.0, 11):
        x = fit.lo + s * (fit.hi - fit.lo)
        f = jnp.where(att, wlc_force(x[None], la, p), 0.0).reshape(-1)
        g_s.append(k_break(f, sp) * bonds.n_intact)
        g_e.append(k_end(f, sp))
    g_s, g_e = jnp.stack(g_s), jnp.stack(g_e)
    live = bonds.attached & (bonds.n_intact > 0)
    rise_s = jnp.where(live, jnp.max(g_s, axis=0) * hold, 0.0)
    assert bool(jnp.all(bonds.integral_s + rise_s <= bonds.theta_now))
    rise_e = jnp.where(bonds.attached, jnp.max(g_e, axis=0) * hold, 0.0)
    assert bool(jnp.all(bonds.integral_e + rise_e <= tables.theta_e))
    spread = jnp.where(live, jnp.max(g_s, axis=0) - jnp.min(g_s, axis=0), 0.0)
    assert float(jnp.max(spread)) * hold / 2 <= tol
    # and the bound is the time at which the fastest of them could get there
    f_hi = jnp.where(att, wlc_force(fit.hi[None], la, p), 0.0).reshape(-1)
    per_slot = hold_time(bonds, tables, f_hi, f_hi, p, jnp.inf)
    room = jnp.where(
        live, (bonds.theta_now - bonds.integral_s) / (k_break(f_hi, sp) * bonds.n_intact), jnp.inf
    )
    room_e = jnp.where(
        bonds.attached, (tables.theta_e - bonds.integral_e) / k_end(f_hi, sp), jnp.inf
    )
    np.testing.assert_allclose(per_slot, jnp.minimum(room, room_e), rtol=1e-12)


def _switched(**dynamic):
    """The yielding chain at its switch to the dynamic solver: (tables, the dynamic state,
    the default config, the config with the `DynamicParams` fields `dynamic`)."""
    cfg = sb.ChainConfig(**YIELDING).resolved()
    other = eqx.tree_at(lambda c: c.dynamic, cfg, dataclasses.replace(cfg.dynamic, **dynamic))
    tables, state = programs.setup(jax.random.PRNGKey(0), cfg)
    qs = Phase(
        chunk=lambda s: programs.quasistatic_chunk(s, tables, cfg, n_trials=2000),
        done=lambda s: quasistatic_done(s, cfg),
    )
    return tables, programs.start_dynamic(drive(qs, state), tables, cfg), cfg, other


@pytest.fixture(scope="module")
def ringing():
    """The yielding chain in the Newmark steps after a slip (steps of ~1e-12 s), and its
    config with held segments and without."""
    tables, dyn, cfg, full = _switched(held_rtol=None)
    yield_strain = float(cfg.fibril.yield_strain)
    for _ in range(200):
        dyn = programs.dynamic_chunk(dyn, tables, full, n_trials=20)
        slipped = np.any(np.asarray(dyn.history.max_strain) > yield_strain)
        if float(dyn.dt) < 1e-11 and not bool(dyn.relaxed) and slipped:
            return tables, dyn, cfg, full
    raise AssertionError("the yielding chain reached no slip")


@pytest.mark.slow
def test_held_steps_follow_the_steps_that_evaluate_every_polymer(ringing):
    """Over a slip's ringing (nanometres of motion in steps of ~1e-12 s) the held steps
    take the same steps to the same displacements as the full steps, to rounding: the
    polynomial errs by less than Newton's tolerance. The rate integrals, caught up by one
    trapezoid, differ by far less than `integration_tol`. On brackets a twentieth as wide
    the blocks leave them dozens of times: each gets a new bracket and the segment goes on,
    to the same numbers."""
    tables, dyn, held, full = ringing
    for span, shrink in ((5e-11, 1.0), (2e-10, 1.0), (2e-10, 0.05)):
        start = dataclasses.replace(
            dyn, t_end=dyn.t + span, held_halfwidth=shrink * dyn.held_halfwidth
        )
        a = programs.dynamic_chunk(start, tables, full, n_trials=100_000)
        b = programs.dynamic_chunk(start, tables, held, n_trials=100_000)
        assert float(a.t) == float(b.t) == float(start.t_end)
        assert int(a.n_trials) == int(b.n_trials)
        assert int(b.n_held - dyn.n_held) > 0.8 * int(b.n_trials - dyn.n_trials)
        moved = float(jnp.max(jnp.abs(a.u - dyn.u)))
        assert moved > 0.5  # nm: the slip's release, not a chain at rest
        np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-10)
        np.testing.assert_allclose(
            b.velocity, a.velocity, rtol=0, atol=1e-9 * float(jnp.max(jnp.abs(a.velocity)))
        )
        np.testing.assert_array_equal(b.bonds.attached, a.bonds.attached)
        np.testing.assert_array_equal(b.bonds.n_intact, a.bonds.n_intact)
        tol = float(held.solver.integration_tol)
        assert float(jnp.max(jnp.abs(b.bonds.integral_s - a.bonds.integral_s))) < 1e-3 * tol
        assert int(b.held_events) == 0
        assert float(b.external_work) == pytest.approx(float(a.external_work), rel=1e-12)
        assert int(b.n_segments - dyn.n_segments) == 1
        if shrink < 1.0:
            assert int(b.n_renewals - dyn.n_renewals) > 10
        _held_rows_match(a, b, int(dyn.n_out), float(held.dynamic.held_rtol))


def _held_rows_match(a, b, first, rtol):
    """The rows a held segment wrote (`b`, from row `first` on) hold the full steps'
    (`a`): its polymer forces are the fits' (within `held_rtol` of the force scale), its
    polymers' stored energy the segment's first one plus the fits' work over every step
    (within that times the motion; 1e-14 of the energy here)."""
    rows = slice(first, int(a.n_out))
    assert int(b.n_out) == int(a.n_out) > first + 4
    np.testing.assert_array_equal(b.out.time[rows], a.out.time[rows])
    scale = float(jnp.max(jnp.abs(a.out.spring_force[rows])))
    np.testing.assert_allclose(
        b.out.polymer_force[rows], a.out.polymer_force[rows], rtol=0, atol=rtol * scale
    )
    stored = ENERGY_FIELDS.index("stored_polymers")
    e_a, e_b = a.out.energy[rows, stored], b.out.energy[rows, stored]
    path = float(jnp.sum(jnp.abs(jnp.diff(a.out.block_displacement[rows], axis=0))))
    np.testing.assert_allclose(e_b, e_a, rtol=0, atol=rtol * scale * path)
    assert float(jnp.max(jnp.abs(e_b - e_a))) < 1e-12 * float(jnp.max(jnp.abs(e_a)))


@pytest.mark.slow
def test_a_run_with_held_segments_is_the_same_whatever_its_chunks():
    """A segment is not cut at a chunk's end: where it ends, and so every number of the
    run, does not depend on the chunking."""
    cfg = sb.ChainConfig(**YIELDING)
    key = jax.random.PRNGKey(0)
    a = sb.simulate(cfg, key, chunk_size=37)
    b = sb.simulate(cfg, key)
    assert int(a.stats["dynamic_held_steps"]) > 0
    tree_allclose(a, b)


def test_a_fit_follows_its_blocks_bonds_as_they_break_and_form():
    """`update` adds each changed polymer's term: the fit is then the new bonds' force
    within the old fit's error (a loop released, an end bond broken, a loop formed far
    from the bracket); a formed loop whose kink falls inside the bracket flags its block."""
    tables, bonds, cfg, shortest = _layer()
    p = cfg.polymer
    u = 0.3 * shortest
    fit, err, _ = fit_blocks(u, jnp.zeros_like(u), jnp.full(u.shape, 0.05), bonds, tables, p)
    w, n = tables.shape
    la, att = bonds.available_length, bonds.attached
    # slots j·n + b: block 0 loses a loop of its first polymer and the end bond of its
    # second, block 2 a loop of its first; block 3's first polymer forms a loop far out
    released, detached, far = 0 * n + 0, 1 * n + 0, 0 * n + 3
    assert bool(att[released] & att[detached] & att[far] & att[0 * n + 2])
    la1 = la.at[released].multiply(1.3).at[0 * n + 2].multiply(1.2).at[far].multiply(0.999)
    after = dataclasses.replace(bonds, available_length=la1, attached=att.at[detached].set(False))
    slots = jnp.asarray([released, detached, 0 * n + 2, far, tables.n_slots], jnp.int32)
    new, stale = update(fit, jnp.zeros((n,), bool), bonds, after, slots, tables, p)
    assert not bool(jnp.any(stale))
    scale = float(jnp.max(jnp.abs(block_polymer_force(u, bonds, tables, p)[0])))
    changed = 0.0
    for s_ in np.linspace(0.0, 1.0, 21):
        x = fit.lo + s_ * (fit.hi - fit.lo)
        f_new = block_polymer_force(x, after, tables, p)[0]
        f_old = block_polymer_force(x, bonds, tables, p)[0]
        changed = max(changed, float(jnp.max(jnp.abs(f_new - f_old))))
        assert np.all(
            np.abs(np.asarray(fit_force(new, x)[0] - f_new)) <= np.asarray(err) + 1e-12 * scale
        )
    assert changed > 1e3 * float(jnp.max(err))  # pN: the change is not within the error
    # a loop formed so that its kink z_reg La falls inside its block's bracket
    inside = 0.5 * (fit.lo[1] + fit.hi[1]) / p.z_reg
    formed = dataclasses.replace(bonds, available_length=la.at[0 * n + 1].set(inside))
    _, stale = update(fit, jnp.zeros((n,), bool), bonds, formed, slots.at[0].set(1), tables, p)
    np.testing.assert_array_equal(stale, [False, True, False, False])


def test_refitting_some_blocks_evaluates_theirs_alone_to_the_same_fit():
    """`refit` fits the stale blocks as `fit_blocks` fits every block (to rounding), their
    bracket end forces too, and leaves the others as they were; a block over the
    tolerance is fitted again on a narrower bracket until it meets it."""
    tables, bonds, cfg, shortest = _layer()
    p = cfg.polymer
    u, v = 0.3 * shortest, jnp.asarray([1.0, -1.0, 0.0, 1.0])
    h = jnp.full(u.shape, 0.05)
    ref, err, ends = fit_blocks(u, v, h, bonds, tables, p)
    old, err_old, ends_old = fit_blocks(u + 0.01, v, h, bonds, tables, p)
    stale = jnp.asarray([True, False, True, False])
    w, n = tables.shape
    r = refit(
        old,
        stale,
        u,
        v,
        h,
        bonds,
        tables,
        p,
        jnp.inf,
        1,
        8,
        err=err_old,
        ends=ends_old.reshape(2, w, n),
    )
    for mine, theirs, other in ((r.fit.coef, ref.coef, old.coef), (r.fit.lo, ref.lo, old.lo)):
        np.testing.assert_allclose(mine[..., ::2], theirs[..., ::2], rtol=1e-13, atol=1e-13)
        np.testing.assert_array_equal(mine[..., 1::2], other[..., 1::2])
    ends_r = r.ends.reshape(2, w, n)
    np.testing.assert_allclose(ends_r[..., ::2], ends.reshape(2, w, n)[..., ::2], rtol=1e-13)
    assert int(r.count) == 2 and not bool(jnp.any(r.stale))
    # a tolerance below the fits' error: the brackets shrink (about as h^-(DEGREE+1))
    tol = 0.1 * float(jnp.min(err))
    r = refit(ref, stale, u, v, h, bonds, tables, p, tol, 4, 8, err=err)
    assert np.all(np.asarray(r.err)[::2] <= tol) and np.all(np.asarray(r.halfwidth)[::2] < 0.05)
    np.testing.assert_array_equal(r.err[1::2], err[1::2])


def test_a_full_steps_row_takes_its_polymer_forces_from_newton_and_the_events(ringing):
    """A full step's row takes each block's polymer force from Newton's last evaluation
    with the step's events applied to it (`settled_block_force`, no pass over every
    polymer): after a step long enough to break loops and end bonds in most blocks, the
    forces are those of the committed bonds, summed over every polymer, to rounding."""
    tables, dyn, cfg, _ = ringing
    u1 = dyn.u + 0.5 * jnp.arange(dyn.u.shape[0])  # nm: the far blocks stretched further

    @jax.jit
    def step(bonds):
        force = polymer_force_tangent(u1, bonds, tables, cfg.polymer)[0]
        loading = jnp.ones(u1.shape, bool)
        kt = kinetics_trial(bonds, tables, cfg, u1, 1.0, loading, polymer_force=force)
        after = commit(bonds, kt.trial, tables, 1.0, jnp.asarray(True), 1.0)
        settled = settled_block_force(force, bonds, kt.trial, u1, tables, cfg.polymer)
        return after, settled, jnp.sum(force, axis=0)

    after, settled, unsettled = step(dyn.bonds)
    changed = jnp.sum(columns(after.n_intact != dyn.bonds.n_intact, tables), axis=0)
    lost = jnp.sum(columns(after.attached != dyn.bonds.attached, tables), axis=0)
    assert int(jnp.sum(changed > 0)) > 5 and int(jnp.sum(lost)) > 0
    exact = block_polymer_force(u1, after, tables, cfg.polymer)[0]
    np.testing.assert_allclose(settled, exact, rtol=0, atol=1e-12 * float(jnp.max(exact)))
    # the events' own share, which the rows need
    assert float(jnp.max(jnp.abs(unsettled - exact))) > 1e-3 * float(jnp.max(exact))


@pytest.mark.slow
def test_newton_started_from_the_guide_fits_takes_the_same_steps_to_the_same_chain():
    """From the switch to the first yield (the approach: Newmark steps of up to `dt_max`,
    with bonds breaking in most of them), Newton started from the guide fits' solution
    takes the same steps to the same displacements (1e-13 nm apart here, over 0.76 nm of
    motion and 45 released loops), with a tenth of the iterations or fewer (32 against
    1 576: most steps need none, their start passing Newton's test)."""
    tables, dyn, cfg, plain = _switched(guide=False)
    yield_strain = float(cfg.fibril.yield_strain)
    probe = dyn
    while not np.any(np.asarray(probe.history.max_strain) > yield_strain):
        probe = programs.dynamic_chunk(probe, tables, plain, n_trials=50)
    start = dataclasses.replace(dyn, t_end=dyn.t + 0.9 * (probe.t - dyn.t))
    a = programs.dynamic_chunk(start, tables, plain, n_trials=100_000)
    b = programs.dynamic_chunk(start, tables, cfg, n_trials=100_000)
    assert float(a.t) == float(b.t) == float(start.t_end)
    assert int(a.n_trials) == int(b.n_trials) and int(a.n_accepted) == int(b.n_accepted)
    assert int(jnp.sum(a.bonds.n_intact != dyn.bonds.n_intact)) > 10  # loops released
    assert float(jnp.max(jnp.abs(a.u - dyn.u))) > 0.5  # nm
    np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-11)
    np.testing.assert_array_equal(b.bonds.attached, a.bonds.attached)
    np.testing.assert_array_equal(b.bonds.n_intact, a.bonds.n_intact)
    assert int(b.n_iter - dyn.n_iter) <= int(a.n_iter - dyn.n_iter) / 10
    assert int(b.n_guide_fits) > 0
