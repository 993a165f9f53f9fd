"""Quasistatic solver with adaptive event stepping (paper A2; SPEC 7).

Per step: move the edge block to u_0 = v_0 t1, solve equilibrium by Newton on
the tridiagonal tangent with the polymers' available lengths of the step's
start, then advance the bond kinetics of every polymer at its block's new
displacement. The step is rejected and halved when Newton fails or when the
kinetics ask for it (see `SolverParams`: threshold overshoot with a large
force release, a double event, events in too many blocks, a coarse rate
integral); it grows by `growth` when accepted. Newton failing at `dt_min` is a
quasistatic instability (an unstable crack, or a softening spring): the run
stops and reports its time.

A stepper is `init_state(...)` and `run_chunk(...)`: a chunk advances a fixed
number of trial steps (or to the end), so a long run is a Python loop over
chunks whose results do not depend on the chunk size.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp

from ..outcome import RESULTS
from ..polymer.kinetics import (
    BondState,
    BondTables,
    Trial,
    bond_prefix,
    halving_ladder,
    init_bonds,
    materialized,
    moving_boundary,
    narrowest,
    rate_slopes,
    with_prefix,
)
from ..polymer.step_control import next_dt
from .config import ChainConfig
from .equilibrium import energy_account, newton_equilibrium, strains
from .fibril import SpringHistory, init_history
from .layout import active_slots, attached_per_block, leading_detached, per_slot
from .stepping import ENERGY_FIELDS as ENERGY_FIELDS
from .stepping import (
    MODE_QUASISTATIC,
    ChainState,
    KineticsTrial,
    Outputs,
    accept,
    account_step,
    conclude,
    detach_times,
    empty_outputs,
    fresh_tally,
    kinetics_trial,
    record,
    record_if_due,
    tally,
)


class QSState(ChainState):
    """The quasistatic stepper's state (the fields of `ChainState` and its own)."""

    t: jax.Array
    u: jax.Array  # [n] nm
    # [n] nm/s, from the last accepted step (a predictor, and for a dynamic switch)
    velocity: jax.Array
    settle: jax.Array  # [n] nm, where the last step's ruptures move the equilibrium (predictor)
    dt: jax.Array
    bonds: BondState
    history: SpringHistory
    external_work: jax.Array  # pN·nm
    reaction: jax.Array  # pN, R after the last step's events
    dissipated_polymers: jax.Array
    dissipated_relaxation: jax.Array  # pN·nm, Energy.dissipated_relaxation
    n_attached: jax.Array
    block_detach_time: jax.Array  # [n] s, when each block lost its last polymer (NaN: not yet)
    n_trials: jax.Array
    n_accepted: jax.Array
    n_forced: jax.Array
    n_newton: jax.Array
    # [5] rejected steps by cause: Newton, event overshoot, double event, deferred, integration
    rejections: jax.Array
    result: jax.Array
    fail_time: jax.Array
    fail_block: jax.Array
    n_out: jax.Array
    out: Outputs
    jumps: CrackJumps
    # the narrowest of `column_levels` whose leading columns of polymer slots hold every
    # attached polymer: the step program's work is restricted to them (an index)
    level: jax.Array


class CrackJumps(eqx.Module):
    """The crack tip's jumps so far, for SPEC 8's runaway rule evaluated online.

    A jump is an accepted step after which more leading blocks have lost every polymer.
    Times are kept from the first jump (t - t_first) so the least-squares sums keep
    their digits.
    """

    tip: jax.Array  # leading blocks detached (crack length / a)
    count: jax.Array  # jumps in the stable regime so far
    t_first: jax.Array  # s, the first jump (crack initiation); NaN before
    sums: jax.Array  # [5]: Στ, Σc, Στ², Στc over the regime's jumps (τ = t - t_first), count
    recent: jax.Array  # [w, 2]: (τ, c) of the last w jumps, oldest first


def _init_jumps(window: int, dtype) -> CrackJumps:
    return CrackJumps(
        tip=jnp.asarray(0, jnp.int32),
        count=jnp.asarray(0, jnp.int32),
        t_first=jnp.asarray(jnp.nan, dtype),
        sums=jnp.zeros((4,), dtype),
        recent=jnp.zeros((window, 2), dtype),
    )


def _advance_jumps(jumps: CrackJumps, att_block, detach_time, accepted, config: ChainConfig):
    """(new jumps, whether this step's jump is a runaway), SPEC 8 as in `metrics.stable_regime`,
    on the same jump times: the tip's arrival, the latest detachment of the leading blocks."""
    p, a = config.dynamic, config.fibril.block_length
    tip = leading_detached(att_block)
    jump = accepted & (tip > jumps.tip)
    leading = jnp.arange(att_block.shape[0]) < tip
    t1 = jnp.max(jnp.where(leading & jnp.isfinite(detach_time), detach_time, -jnp.inf))
    t_first = jnp.where(jump & (jumps.count == 0), t1, jumps.t_first)
    tau, c = t1 - t_first, tip.astype(t1.dtype) * a
    m = jumps.count.astype(t1.dtype)
    s_t, s_c, s_tt, s_tc = jumps.sums
    denom = m * s_tt - s_t**2
    speed = jnp.where(denom > 0, (m * s_tc - s_t * s_c) / jnp.where(denom > 0, denom, 1.0), jnp.nan)
    w = p.runaway_window
    oldest = jumps.recent[jnp.maximum(w - jumps.count, 0)]  # jump max(j - w, 0)
    dtau = tau - oldest[0]
    running = jnp.where(dtau > 0, (c - oldest[1]) / jnp.where(dtau > 0, dtau, 1.0), jnp.inf)
    runaway = jump & (jumps.count >= p.runaway_min_jumps) & (running > p.runaway_kappa * speed)
    grow = jump & ~runaway
    new = CrackJumps(
        tip=jnp.where(accepted, jnp.maximum(tip, jumps.tip), jumps.tip),
        count=jumps.count + grow,
        t_first=t_first,
        sums=jnp.where(grow, jumps.sums + jnp.stack([tau, c, tau**2, tau * c]), jumps.sums),
        recent=jnp.where(
            grow, jnp.roll(jumps.recent, -1, axis=0).at[-1].set(jnp.stack([tau, c])), jumps.recent
        ),
    )
    return new, runaway


def n_outputs(config: ChainConfig) -> int:
    if config.output_rows is None:
        raise ValueError("ChainConfig.output_rows unset: call config.resolved() first")
    return config.output_rows


def init_state(tables: BondTables, config: ChainConfig) -> QSState:
    """The unloaded chain at t = 0, with its first output recorded."""
    n = config.fibril.n_blocks
    dtype = tables.contour_length.dtype
    u = jnp.zeros((n,), dtype)
    bonds = init_bonds(tables, config.polymer, 0.0, config.solver.precision)
    history = init_history(n - 1, dtype)
    out = empty_outputs(n_outputs(config), n, dtype)
    zero = jnp.asarray(0.0, dtype)
    energy = energy_account(u, history, bonds, tables, config, zero, zero)
    out = record(out, 0, zero, u, bonds, history, tables, config, energy, MODE_QUASISTATIC)
    sol, load = config.solver, config.loading
    return QSState(
        t=zero,
        u=u,
        velocity=jnp.zeros_like(u).at[0].set(load.speed),
        settle=jnp.zeros_like(u),
        dt=jnp.minimum(sol.dt_initial, dt_cap(config)),
        bonds=bonds,
        history=history,
        external_work=zero,
        reaction=zero,
        dissipated_polymers=zero,
        dissipated_relaxation=zero,
        n_attached=jnp.sum(bonds.attached, dtype=jnp.int32),
        block_detach_time=jnp.where(attached_per_block(bonds, tables) == 0, zero, jnp.nan),
        n_forced=jnp.asarray(0, jnp.int32),
        n_newton=jnp.asarray(0, jnp.int32),
        **fresh_tally(5, dtype),
        n_out=jnp.asarray(1, jnp.int32),
        out=out,
        jumps=_init_jumps(config.dynamic.runaway_window, dtype),
        level=_level(bonds, tables, config),
    )


def column_levels(tables: BondTables, config: ChainConfig) -> tuple:
    """The widths (polymer columns per block) the step program is compiled for: the full
    width, then halved, `SolverParams.column_levels` widths in all, none below 8 columns
    or `min_level_slots` slots (MODEL.md, "Slot layout"). One compiled chunk program each."""
    (width, n), sol = tables.shape, config.solver
    # the ladder in slots, a column being the n slots of one polymer in every block
    slots = halving_ladder(width * n, sol.column_levels, n, 8 * n, sol.min_level_slots)
    return tuple(s // n for s in slots)


def _level(bonds: BondState, tables: BondTables, config: ChainConfig, width=None):
    """Index of the narrowest column level holding every attached polymer (of the first
    `width` columns, where all the attached ones are)."""
    bounds = tuple(active_slots(tables, w) for w in column_levels(tables, config))
    return narrowest(bonds.attached[: active_slots(tables, width)], bounds)


def dt_cap(config: ChainConfig):
    sol = config.solver
    return jnp.minimum(
        jnp.minimum(sol.dt_max, sol.output_interval),
        sol.max_displacement_step / config.loading.speed,
    )


def running(state: QSState, config: ChainConfig):
    return (
        (state.t < config.loading.duration)
        & (state.n_attached > 0)
        & (state.result == RESULTS.successful)
    )


def _per_fibril_block(trial, tables: BondTables, n_blocks: int, values, reduce: str):
    """Reduce [E] values of the step's event slots into the fibril blocks [n] ("sum" or
    "max"), through a one-hot [E, n]: a few thousand operations, where a scatter would be
    a serial loop on a CPU."""
    empty = 0.0 if reduce == "sum" else -jnp.inf
    # slot j·n + b is in block b; unused event slots (n_slots) fall past n - 1
    block = jnp.where(trial.slots < tables.n_slots, trial.slots % n_blocks, n_blocks)
    picked = jnp.where(block[:, None] == jnp.arange(n_blocks), values[:, None], empty)
    return jnp.sum(picked, axis=0) if reduce == "sum" else jnp.max(picked, axis=0)


def last_detachment(trial, tables: BondTables, t1, dt, n_blocks: int):
    """[n] s: the latest end-bond crossing of each fibril block within this step, from the
    event slots (interpolated as in the log; -inf where no end bond broke)."""
    t_cross = t1 - (1.0 - trial.event_values.event_time[:, 1]) * dt
    t_cross = jnp.where(trial.hit_e, t_cross, -jnp.inf)
    return _per_fibril_block(trial, tables, n_blocks, t_cross, "max")


def relaxation(trial, tables: BondTables, tangent, n_blocks: int):
    """(energy pN·nm, settlement [n] nm) of the chain settling into equilibrium after the
    step's ruptures. The energy is the elastic energy the chain gives up, to second order:
    ½ δr·(-J)⁻¹ δr, with δr_i the force the ruptures took off free block i and J the
    tangent of the step's equilibrium. An event resolved alone gives up a negligible δf²;
    the events a step gathers give up (Σ δf)², so this is the discretisation loss of
    grouping events, and it keeps the energy account balanced."""
    df = _per_fibril_block(trial, tables, n_blocks, trial.released_events, "sum")
    dr = df[1:]  # R_i = s_{i-1} - s_i - F_p,i grows by what the polymers let go
    energy, du = released_energy(dr, tangent)
    # the settlement -J⁻¹ δr also predicts the next step's equilibrium (fewer Newton steps)
    return energy, jnp.concatenate([jnp.zeros((1,), du.dtype), -du])


def released_energy(dr, tangent):
    """(½ δr·(-J)⁻¹ δr (pN·nm, at least 0), J⁻¹ δr (nm)): the elastic energy a chain gives
    up, to second order, settling by -J⁻¹ δr from unbalanced forces δr [n-1] (pN) on its
    free blocks, J = (lower, diag, upper) the tangent dR/du of its equilibrium."""
    du = jax.lax.linalg.tridiagonal_solve(*tangent, dr[:, None])[:, 0]
    return jnp.maximum(-0.5 * jnp.dot(dr, du), 0.0), du


def redistribution_boundaries(trial: Trial, tables, tangent, u1, dt, config, width=None):
    """`trial` with the derivatives' moving-boundary terms of the load its ruptures pass
    on added to its candidate and event-slot integrals (values unchanged,
    `moving_boundary`; the tangent runs alone): `commit` takes them where the step is
    accepted, in the passes that write the integrals anyway.

    A rupture at t* sheds its force onto the chain, which settles by δu = -J⁻¹ δr; every
    other polymer then loads at its rate's slope times δu from t* on. The solver settles
    the chain at the step's end, whose time carries no derivative: as t* moves, each
    integral gains dg/dx · δu_b(t1 - t*), whose tangent is the one the step misses. One
    tridiagonal solve gives all events' terms at once, the released forces weighted by
    their lateness. The slopes are those after the step's events: the candidate's off the
    event slots (no event changed them), the event values' on them."""
    sg = jax.lax.stop_gradient
    n = config.fibril.n_blocks
    frac = trial.event_values.event_time
    late = (1.0 - jnp.where(trial.hit_e, frac[:, 1], frac[:, 0])) * dt
    dr = _per_fibril_block(trial, tables, n, sg(trial.released_events) * late, "sum")[1:]
    lower, diag, upper = jax.tree.map(sg, tangent)
    dw = -jax.lax.linalg.tridiagonal_solve(lower, diag, upper, dr[:, None])[:, 0]
    w = per_slot(jnp.concatenate([jnp.zeros((1,), dw.dtype), dw]), tables, width)
    x = per_slot(sg(u1), tables, width)
    cand, ev = trial.state, trial.event_values
    m = cand.integral_s.shape[0]
    # each tangent's pass reads the slopes: they are made once, not once a tangent
    slope_s, slope_e = (materialized(sg(s)) for s in rate_slopes(cand, tables, x, config.polymer))
    at = jnp.minimum(trial.slots, m - 1)  # the slots without an event: commit drops them
    ev_slope_s, ev_slope_e = (
        sg(s) for s in rate_slopes(ev, tables, x[at], config.polymer, slots=at)
    )
    w_ev = w[at]

    def shifted(integral, slope, w):
        return integral + moving_boundary(slope * w).astype(integral.dtype)

    cand = dataclasses.replace(
        cand,
        integral_s=shifted(cand.integral_s, slope_s, w),
        integral_e=shifted(cand.integral_e, slope_e, w),
    )
    ev = dataclasses.replace(
        ev,
        integral_s=shifted(ev.integral_s, ev_slope_s, w_ev),
        integral_e=shifted(ev.integral_e, ev_slope_e, w_ev),
    )
    return dataclasses.replace(trial, state=cand, event_values=ev)


class QSVerdict(eqx.Module):
    """What the step control says of a quasistatic trial step."""

    accept: jax.Array
    too_coarse: jax.Array  # some rule asks for a shorter step (a forced step where accepted)
    at_floor: jax.Array  # the step is at dt_min: accepted whatever it does, if it solved
    finite: jax.Array  # displacements, forces and rate integrals finite
    unstable: jax.Array  # Newton failed at dt_min: a quasistatic instability
    to_switch: jax.Array  # the largest spring strain reached (1 - δ) ε_y (mode "auto")


def _trial(state: QSState, tables, config: ChainConfig, t1, width=None, boundaries=False):
    """(equilibrium, kinetics) of the trial step to t1: the edge block at u_0 = v_0 t1,
    Newton from the predicted displacements, the polymers' rate integrals at them.
    `boundaries` (static): the derivatives' terms (implicit equilibrium, moving
    boundaries of the events)."""
    load = config.loading
    dt = t1 - state.t
    # the last step's ruptures move the equilibrium by `settle`; the loading by v·dt
    guess = state.u + state.settle + state.velocity * dt
    guess = guess.at[0].set(load.speed * t1)
    eq = newton_equilibrium(
        guess, state.history, state.bonds, tables, config, width, implicit=boundaries
    )
    # each polymer loads when its block moves forward
    kt = kinetics_trial(
        state.bonds,
        tables,
        config,
        eq.u,
        dt,
        eq.u > state.u,
        polymer_force=eq.polymer_force,
        u0=state.u,
        width=width,
        boundaries=boundaries,
        jump=state.settle if boundaries else None,
    )
    return eq, kt


def _verdict(state: QSState, eq, kt: KineticsTrial, dt, config: ChainConfig) -> QSVerdict:
    """Accept or reject the trial step (`SolverParams`' kinetics rules, Newton, yield)."""
    sol, fib = config.solver, config.fibril
    too_coarse = kt.verdicts.too_coarse
    at_floor = dt <= sol.dt_min * (1 + 1e-9)
    finite = jnp.all(eq.finite) & kt.trial.finite
    if config.dynamic.mode == "auto":
        # switch (SPEC 7) at the first step whose largest spring strain reaches
        # (1 - δ) ε_y; a step that would pass ε_y itself is halved instead, so the
        # dynamic phase always starts before yield
        eps_top = jnp.max(strains(eq.u, fib))
        to_switch = eps_top >= (1.0 - config.dynamic.switch_margin) * fib.yield_strain
        past_yield = (eps_top >= fib.yield_strain) & (
            jnp.max(state.history.max_strain) < fib.yield_strain
        )
        too_coarse = too_coarse | (past_yield & ~at_floor)
    else:
        to_switch = jnp.asarray(False)
    accept = eq.converged & finite & (~too_coarse | at_floor)
    unstable = ~eq.converged & at_floor
    return QSVerdict(accept, too_coarse, at_floor, finite, unstable, to_switch)


def _outcomes(state: QSState, v: QSVerdict, runaway, n_att, config: ChainConfig) -> list:
    """The step's (condition, RESULTS code) pairs, highest priority first."""
    return [
        (~v.finite & v.at_floor, RESULTS.nonfinite),
        (v.unstable & v.finite, RESULTS.qs_instability),
        (v.accept & v.to_switch, RESULTS.switched),  # before a runaway of the same step
        (runaway & (n_att > 0), RESULTS.runaway),
        (state.n_trials + 1 >= config.solver.max_trials, RESULTS.max_trials_reached),
    ]


def step(
    state: QSState, tables: BondTables, config: ChainConfig, width=None, boundaries=False
) -> QSState:
    """One trial step: accepted (and recorded when an output time is due) or rejected.

    `width` (static): the polymer columns the step works on; every attached polymer must
    lie in them (`run_chunk` picks the narrowest of `column_levels` that holds them).
    `boundaries` (static): the derivatives' terms (`_trial`)."""
    sol, load, fib = config.solver, config.loading, config.fibril
    # the steps are the controller's: they carry no derivative (MODEL.md, "Derivatives")
    t1 = jax.lax.stop_gradient(jnp.minimum(state.t + state.dt, load.duration))
    dt = t1 - state.t
    eq, kt = _trial(state, tables, config, t1, width, boundaries)
    u1, trial = eq.u, kt.trial
    v = _verdict(state, eq, kt, dt, config)

    if boundaries:
        kt = dataclasses.replace(
            kt, trial=redistribution_boundaries(trial, tables, eq.tangent, u1, dt, config, width)
        )
    acc = account_step(state, kt, tables, config, u1, t1, v.accept, width, boundaries)
    relax_energy, settle = relaxation(trial, tables, eq.tangent, fib.n_blocks)
    relax = state.dissipated_relaxation + relax_energy
    # when its last polymer let go, interpolated within the step as the event log is
    t_detach = jnp.clip(last_detachment(trial, tables, t1, dt, fib.n_blocks), state.t, t1)
    detach_time = detach_times(state, v.accept, acc.attached_per_block, t_detach)
    jumps, runaway = _advance_jumps(
        state.jumps, acc.attached_per_block, detach_time, v.accept, config
    )
    runaway = runaway & (config.dynamic.mode == "auto") & config.dynamic.follow_runaway
    n_att = jnp.sum(acc.attached_per_block, dtype=jnp.int32)  # padding slots are never attached

    # outputs: the first accepted step at or past the next output time, and the last
    t_next = state.n_out.astype(t1.dtype) * sol.output_interval
    due = v.accept & (t1 >= t_next * (1 - 1e-12))
    ended = (t1 >= load.duration) | (n_att == 0)
    write = v.accept & (due | ended)

    def energy():  # the energy account is only needed where it is recorded
        return energy_account(
            u1,
            acc.history,
            acc.bonds,
            tables,
            config,
            acc.external_work,
            acc.dissipated_polymers,
            dissipated_relaxation=relax,
            width=width,
        )

    new = accept(
        state,
        v.accept,
        t=t1,
        u=u1,
        velocity=(u1 - state.u - state.settle) / dt,
        settle=settle,
        history=acc.history,
        external_work=acc.external_work,
        reaction=acc.reaction,
        dissipated_polymers=acc.dissipated_polymers,
        dissipated_relaxation=relax,
        n_attached=n_att,
    )
    used = jnp.where(eq.converged, kt.verdicts.used, 0.0)
    causes = [~eq.converged, kt.verdicts.bad_event, trial.double_event, trial.deferred]
    return dataclasses.replace(
        new,
        dt=next_dt(dt, used, v.accept, dt_cap(config), sol),
        bonds=acc.bonds,
        block_detach_time=detach_time,
        n_forced=state.n_forced + (v.accept & v.too_coarse),
        n_newton=state.n_newton + eq.iterations,
        jumps=jumps,
        level=_level(acc.bonds, tables, config, width),
        **tally(state, v.accept, causes + [kt.verdicts.coarse_integral]),
        **record_if_due(
            state,
            write,
            energy,
            t1,
            u1,
            acc.bonds,
            acc.history,
            tables,
            config,
            MODE_QUASISTATIC,
            width,
            attached=acc.attached_per_block,
        ),
        **conclude(
            state,
            _outcomes(state, v, runaway, n_att, config),
            t1,
            jnp.argmax(~eq.finite).astype(jnp.int32),
            blamed_for=(RESULTS.nonfinite,),  # an instability has no one block to blame
        ),
    )


def run_chunk(
    state: QSState,
    tables: BondTables,
    config: ChainConfig,
    n_trials,
    level=None,
    boundaries: bool = False,
) -> QSState:
    """Advance at most `n_trials` trial steps (an int or a traced integer), or to the end
    of the run.

    `level` (static): the steps work on the first `column_levels(...)[level]` polymer
    columns only, and the chunk also ends as soon as the attached polymers fit a
    narrower level (the caller goes on with that level's program, from the same step
    whatever the chunk size, so the numbers do not depend on it). None: every column,
    never ending early (batches under vmap, whose runs narrow at different steps).
    `boundaries` (static): the steps carry the derivatives' terms (`study.derivatives`).
    """
    stop_at = state.n_trials + jnp.asarray(n_trials, state.n_trials.dtype)

    def cond(s):
        go = running(s, config) & (s.n_trials < stop_at)
        return go if level is None else go & (s.level == level)

    def loop(s, width):
        body = lambda s: step(s, tables, config, width, boundaries)  # noqa: E731
        return (jax.lax.while_loop(cond, body, s),)

    return on_level(state, tables, config, level, loop)[0]


def on_level(state: QSState, tables: BondTables, config: ChainConfig, level, loop) -> tuple:
    """`loop(state, width) -> (state, *more)` at column `level` (static; None: every
    column), its width that level's: the loop carries the bond state of the level's slots
    alone (`bond_prefix`), and the returned state has them written back into the whole."""
    if level is None:
        return loop(state, None)
    width = column_levels(tables, config)[level]
    p = active_slots(tables, width)
    out, *more = loop(eqx.tree_at(lambda s: s.bonds, state, bond_prefix(state.bonds, p)), width)
    return (eqx.tree_at(lambda s: s.bonds, out, with_prefix(state.bonds, out.bonds)), *more)
