"""Displacement-controlled pulling of one polymer or a bundle (paper Figs. 4-5, SPEC 11).

Every polymer of the population shares one end-to-end extension x(t) given by
a `Protocol`. Steps are adaptive with event-driven rejection (`SolverParams`):
the whole run is one `lax.while_loop` inside one `jit`, so `pull` can be vmapped
over populations and speeds (results then keep their padded length `max_steps`,
with `n_steps` valid entries; called eagerly, `pull` trims them).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validation import is_concrete, require_x64
from ..outcome import RESULTS, budget_hint, step_result
from ..params import PolymerParams, SolverParams, check_thresholds
from .kinetics import (
    BondState,
    BondTables,
    after_reads,
    bond_prefix,
    commit,
    halving_ladder,
    init_bonds,
    make_tables,
    narrowest,
    polymer_forces,
    trial_step,
    with_prefix,
)
from .population import Population
from .protocol import Protocol, constant_speed
from .step_control import judge, next_dt
from .wlc import wlc_force


class EventLog(eqx.Module):
    """Per-polymer record of ruptures; column k < N is the k-th loop, the last the end bond.

    Entries that did not happen hold NaN. `flat()` lists events in time order.

    Attributes:
        time: [..., P, N+1] s, time of each event.
        extension: [..., P, N+1] nm, extension at each event.
        force: [..., P, N+1] pN, the polymer's force just before the event.
    """

    time: jax.Array  # [..., P, N+1] s
    extension: jax.Array  # [..., P, N+1] nm
    force: jax.Array  # [..., P, N+1] pN, force just before the event

    def flat(self) -> dict:
        """Events as 1-D numpy arrays sorted by time: time, extension, force, kind, polymer.

        kind is "sacrificial" or "end".

        Returns:
            A dict of 1-D numpy arrays: "time" (s), "extension" (nm), "force" (pN),
            "kind" ("sacrificial" or "end") and "polymer" (the slot index).

        Raises:
            ValueError: the log is batched (its time array is not [P, N+1]).
        """
        t = np.asarray(self.time)
        if t.ndim != 2:
            raise ValueError("EventLog.flat() works on one run; index a batch first")
        p_idx, k_idx = np.nonzero(np.isfinite(t))
        order = np.lexsort((k_idx, t[p_idx, k_idx]))
        p_idx, k_idx = p_idx[order], k_idx[order]
        n_end = t.shape[1] - 1
        return {
            "time": t[p_idx, k_idx],
            "extension": np.asarray(self.extension)[p_idx, k_idx],
            "force": np.asarray(self.force)[p_idx, k_idx],
            "kind": np.where(k_idx == n_end, "end", "sacrificial"),
            "polymer": p_idx,
        }


class PullResult(eqx.Module):
    """The outcome of a `pull`: the force-extension record and the rupture log.

    The [T] arrays hold the accepted steps. Called eagerly, `pull` trims them to
    `n_steps` entries; under `jit` or `vmap` they keep the padded length
    `SolverParams.max_steps`, padded with the last valid value.

    Attributes:
        time: [T] s, accepted steps (first entry: t = 0).
        extension: [T] nm, the shared extension.
        force: [T] pN, summed over polymers, after the step's events.
        n_attached: [T] polymers still bound.
        dissipated: [T] pN·nm, cumulative energy released by ruptures.
        work: [T] pN·nm, cumulative work of the pulling (trapezoid of the force over
            each step, before its events).
        events: The per-polymer rupture log (`EventLog`).
        n_steps: Valid entries in the [T] arrays.
        n_trials: Trial steps, accepted and rejected.
        n_forced: Steps accepted at `dt_min` against the tolerances.
        n_regularised: Polymer evaluations past `z_reg`.
        result: `RESULTS` code of the run.
    """

    time: jax.Array  # [T] s, accepted steps (first entry: t = 0)
    extension: jax.Array  # [T] nm
    force: jax.Array  # [T] pN, summed over polymers, after the step's events
    n_attached: jax.Array  # [T] polymers still bound
    dissipated: jax.Array  # [T] pN·nm, cumulative energy released by ruptures
    work: jax.Array  # [T] pN·nm, cumulative work done by the pulling
    events: EventLog
    n_steps: jax.Array  # valid entries in the [T] arrays
    n_trials: jax.Array  # trial steps, accepted and rejected
    n_forced: jax.Array  # steps accepted at dt_min against the tolerances
    n_regularised: jax.Array  # polymer evaluations past z_reg
    result: jax.Array  # RESULTS code

    @property
    def n_rejected(self):
        return self.n_trials - (self.n_steps - 1)


class _Records(eqx.Module):
    """The recorded accepted steps: [rows] each (the whole run's, or a window of it)."""

    time: jax.Array
    extension: jax.Array
    force: jax.Array
    attached: jax.Array
    dissipated: jax.Array
    work: jax.Array


class _Carry(eqx.Module):
    t: jax.Array
    x: jax.Array
    dt: jax.Array
    bonds: BondState
    n_attached: jax.Array
    n_out: jax.Array
    n_trials: jax.Array
    n_forced: jax.Array
    n_reg: jax.Array
    dissipated: jax.Array
    work: jax.Array
    force: jax.Array  # pN, total force after the last accepted step's events
    result: jax.Array
    window: _Records  # the accepted steps from row `base` on, copied into the run's records
    base: jax.Array  # by `_flush` when the window is full or the level's loop ends
    level: jax.Array  # index into the slot prefixes that hold every attached polymer


def window_rows(max_steps: int) -> int:
    """Rows of the step loop's record window: the power of two nearest √max_steps (at least
    16, at most max_steps). Under `vmap` a loop copies all it carries at every step (the
    lanes that are done keep their values by a select), so the loop over steps carries this
    window, not the `max_steps` rows of the records: a step copies the window, a flush
    every window's worth of steps copies the records, about 2√max_steps rows per step
    instead of max_steps."""
    return int(min(max_steps, max(16, 2 ** round(np.log2(np.sqrt(max_steps))))))


def _longest_first(tables: BondTables):
    """(the tables with their slots in decreasing contour length, padding last; the
    inverse permutation). Polymers detach roughly shortest first, so the attached
    ones gather in a prefix of slots that the steps can restrict their work to."""
    key = jnp.where(tables.exists, -tables.contour_length, jnp.inf)
    order = jnp.argsort(key, stable=True)

    def fields(t):
        rates = tuple(a for a in (t.alpha0_scale, t.alpha_end_scale) if a is not None)
        return t.contour_length, t.hidden_lengths, t.n_bonds, t.exists, t.theta_s, t.theta_e, *rates

    return eqx.tree_at(fields, tables, tuple(a[order] for a in fields(tables))), jnp.argsort(order)


def slot_prefixes(tables: BondTables, solver: SolverParams) -> tuple:
    """The slot counts the steps are compiled for: all slots, then halvings rounded up to
    whole event blocks, `solver.column_levels` in all, none below `min_level_slots`."""
    c = tables.block_size
    return halving_ladder(tables.n_slots, solver.column_levels, c, c, solver.min_level_slots)


def _initial_carry(tables, params, protocol, solver, prefixes, t0, x0):
    """(the carry at t0, at extension x0 (nm), every bond intact; the records, holding the
    first row; dt_cap (s), the speed bound on dt: at most `max_displacement_step` of
    extension per step)."""
    dtype = tables.contour_length.dtype
    bonds0 = init_bonds(tables, params, x0, solver.precision)
    n = solver.max_steps
    f0 = jnp.sum(polymer_forces(x0, bonds0, params))
    n_att0 = jnp.sum(bonds0.attached, dtype=jnp.int32)
    rates = jnp.abs(jnp.diff(protocol.extensions)) / jnp.diff(protocol.times)
    dt_cap = jnp.minimum(solver.dt_max, solver.max_displacement_step / jnp.max(rates))
    dt_cap = jax.lax.stop_gradient(dt_cap)  # step control, not a function of the speed

    def first_row(rows):
        return _Records(
            time=jnp.zeros((rows,), dtype).at[0].set(t0),
            extension=jnp.zeros((rows,), dtype).at[0].set(x0),
            force=jnp.zeros((rows,), dtype).at[0].set(f0),
            attached=jnp.zeros((rows,), jnp.int32).at[0].set(n_att0),
            dissipated=jnp.zeros((rows,), dtype),
            work=jnp.zeros((rows,), dtype),
        )

    w = window_rows(n)
    carry = _Carry(
        t=t0,
        x=x0,
        dt=jnp.minimum(solver.dt_initial, dt_cap),
        bonds=bonds0,
        n_attached=n_att0,
        n_out=jnp.asarray(1, jnp.int32),
        n_trials=jnp.asarray(0, jnp.int32),
        n_forced=jnp.asarray(0, jnp.int32),
        n_reg=jnp.asarray(0, jnp.int32),
        dissipated=jnp.asarray(0.0, dtype),
        work=jnp.asarray(0.0, dtype),
        force=f0,
        result=jnp.asarray(int(RESULTS.successful), jnp.int32),
        window=first_row(w),
        base=jnp.asarray(0, jnp.int32),
        level=narrowest(bonds0.attached, prefixes),
    )
    # the records have a window's rows beyond max_steps, so that a flush never
    # writes past their end (dynamic_update_slice would move it back); cut in `_result`
    return carry, first_row(n + w), dt_cap


def _step_body(tables, params, protocol, solver, dt_cap, prefixes, t_end, boundaries):
    """The loop body `body(carry, n_active)`: one trial step at the first `n_active`
    slots (a level's prefix), judged by the step controller, committed if accepted and
    recorded in the outputs. `boundaries`: `trial_step`'s moving-boundary terms."""
    n = solver.max_steps

    def body(c: _Carry, n_active: int):
        # the step times are the controller's, not functions of the parameters (their
        # derivatives would be step-control noise); a step that lands on a breakpoint of
        # the protocol keeps the breakpoint's derivative, as the protocol moves it
        t_next = jax.lax.stop_gradient(c.t + c.dt)
        bp = protocol.next_breakpoint(c.t)
        t1 = jnp.where(t_next < bp, t_next, bp)
        dt = t1 - c.t
        x1 = protocol(t1)
        trial = trial_step(
            c.bonds,
            tables,
            x1,
            dt,
            x1 > c.x,
            params,
            extension_start=c.x,
            precision=solver.precision,
            n_active=n_active,
            boundaries=boundaries,
        )
        v = judge(trial, tables.max_event_blocks, solver)
        too_coarse = v.too_coarse
        at_floor = dt <= solver.dt_min
        accept = after_reads((~too_coarse | at_floor) & trial.finite, trial)
        bonds = commit(c.bonds, trial, tables, t1, accept, dt, boundaries)
        n_att = c.n_attached - jnp.sum(trial.hit_e, dtype=jnp.int32)
        diss = c.dissipated + trial.dissipated
        work = c.work + 0.5 * (c.force + trial.force_before) * (x1 - c.x) + trial.work_shift
        w = c.window.time.shape[0]
        i = jnp.where(accept, c.n_out - c.base, w)  # out-of-range index: the write is dropped

        def rec(buf, v):  # one row: unique, so its tangent is a plain scatter too
            return buf.at[i].set(v, mode="drop", unique_indices=True)

        n_out = c.n_out + accept
        n_trials = c.n_trials + 1
        t_new = jnp.where(accept, t1, c.t)
        att_new = jnp.where(accept, n_att, c.n_attached)
        running = (t_new < t_end) & (att_new > 0)
        result = step_result(
            c.result,
            [
                (~trial.finite, RESULTS.nonfinite),
                ((n_out >= n) & running, RESULTS.output_full),
                ((n_trials >= solver.max_trials) & running, RESULTS.max_trials_reached),
            ],
        )
        return _Carry(
            t=t_new,
            x=jnp.where(accept, x1, c.x),
            dt=jax.lax.stop_gradient(next_dt(dt, v.used, accept, dt_cap, solver)),
            bonds=bonds,
            n_attached=att_new,
            n_out=n_out,
            n_trials=n_trials,
            n_forced=c.n_forced + (accept & too_coarse),
            n_reg=c.n_reg + jnp.where(accept, trial.n_regularised, 0),
            dissipated=jnp.where(accept, diss, c.dissipated),
            work=jnp.where(accept, work, c.work),
            force=jnp.where(accept, trial.force_after, c.force),
            result=result.astype(jnp.int32),
            window=_Records(
                time=rec(c.window.time, t1),
                extension=rec(c.window.extension, x1),
                force=rec(c.window.force, trial.force_after),
                attached=rec(c.window.attached, n_att),
                dissipated=rec(c.window.dissipated, diss),
                work=rec(c.window.work, work),
            ),
            base=c.base,
            level=narrowest(bonds.attached, prefixes),
        )

    return body


def _flush(c: _Carry, records: _Records):
    """(the carry with its window emptied, from row `n_out` on; the records with the
    window's rows written at row `base`). Rows of the window past `n_out` are stale: they
    land past the last accepted step, where the next flush or `_result`'s padding
    overwrites them."""
    records = jax.tree.map(
        lambda r, w: jax.lax.dynamic_update_slice(r, w, (c.base,)), records, c.window
    )
    return eqx.tree_at(lambda c: c.base, c, c.n_out), records


def _level_loop(c: _Carry, records: _Records, bonds: BondState, k: int, p: int, cond, body):
    """Level `k`'s loop: steps at the first `p` slots while the run goes on and its
    attached polymers need them, in windows of steps (`window_rows`), each copied into the
    records when it is full or the loop ends. The loop carries the bond state of the
    prefix alone (`bond_prefix`); (its last carry, the records, `bonds` with the prefix
    written back)."""
    c = eqx.tree_at(lambda c: c.bonds, c, bond_prefix(bonds, p))
    w = c.window.time.shape[0]

    def on_level(c):
        return cond(c) & (c.level == k)

    def room(c):
        return on_level(c) & (c.n_out - c.base < w)

    def window(cr):  # steps until the window is full or the level's loop ends, then flush
        return _flush(jax.lax.while_loop(room, lambda c: body(c, p), cr[0]), cr[1])

    c, records = jax.lax.while_loop(lambda cr: on_level(cr[0]), window, (c, records))
    return c, records, with_prefix(bonds, c.bonds)


def _result(
    c: _Carry, records: _Records, inverse, tables: BondTables, params: PolymerParams
) -> PullResult:
    """The outputs of the final carry and records (bonds in sorted slot order, `inverse`
    the permutation back to `tables`' order), padded with the last valid value, so padded
    outputs plot and reduce sanely."""
    n = records.time.shape[0] - c.window.time.shape[0]  # max_steps
    valid = jnp.arange(n) < c.n_out
    last = c.n_out - 1

    def pad(a):
        a = a[:n]
        return jnp.where(valid, a, a[last])

    return PullResult(
        time=pad(records.time),
        extension=pad(records.extension),
        force=pad(records.force),
        n_attached=pad(records.attached),
        dissipated=pad(records.dissipated),
        work=pad(records.work),
        events=_event_log(jax.tree.map(lambda a: a[inverse], c.bonds), tables, params),
        n_steps=c.n_out,
        n_trials=c.n_trials,
        n_forced=c.n_forced,
        n_regularised=c.n_reg,
        result=c.result,
    )


def _run(
    tables: BondTables,
    params: PolymerParams,
    protocol: Protocol,
    solver: SolverParams,
    boundaries: bool = False,
):
    """The whole pull, one traced program: a `lax.while_loop` for each slot prefix.
    `boundaries` (static): the steps carry the derivatives' moving-boundary terms
    (`trial_step`); the numbers are the same either way."""
    t0 = protocol.times[0]
    x0 = protocol(t0)
    # the run works on the slots sorted longest first, in a sequence of loops over
    # shorter and shorter prefixes of them (each ends when the attached polymers fit
    # the next); the event log comes back in the population's own order
    by_length, inverse = _longest_first(tables)
    prefixes = slot_prefixes(by_length, solver)
    carry, records, dt_cap = _initial_carry(by_length, params, protocol, solver, prefixes, t0, x0)
    t_end = protocol.end_time

    def cond(c: _Carry):
        return (c.t < t_end) & (c.n_attached > 0) & (c.result == RESULTS.successful)

    body = _step_body(by_length, params, protocol, solver, dt_cap, prefixes, t_end, boundaries)
    c, bonds = carry, carry.bonds
    for k, p in enumerate(prefixes):
        c, records, bonds = _level_loop(c, records, bonds, k, p, cond, body)
    return _result(eqx.tree_at(lambda c: c.bonds, c, bonds), records, inverse, tables, params)


def _event_log(bonds: BondState, tables: BondTables, params: PolymerParams) -> EventLog:
    t = tables.unflatten(bonds.event_time)
    x = tables.unflatten(bonds.event_extension)
    h = tables.unflatten(tables.hidden_lengths)
    lc = tables.unflatten(tables.contour_length)
    n = h.shape[-1]
    cum = jnp.concatenate([jnp.zeros_like(lc)[..., None], jnp.cumsum(h, axis=-1)], axis=-1)
    l0 = lc - cum[..., -1]
    # loops released strictly before each event set La just before it
    t_s = t[..., :n]
    t_end = t[..., n:]
    before_end = jnp.sum(jnp.isfinite(t_s) & (t_s < t_end), axis=-1)
    k_before = jnp.concatenate(
        [jnp.broadcast_to(jnp.arange(n), t_s.shape), before_end[..., None]], axis=-1
    )
    la_before = l0[..., None] + jnp.take_along_axis(cum, k_before, axis=-1)
    f = jnp.where(jnp.isfinite(t), wlc_force(jnp.nan_to_num(x), la_before, params), jnp.nan)
    return EventLog(time=t, extension=x, force=f)


@eqx.filter_custom_jvp
def _pull_program(tables, params, protocol, solver):
    """`_run`, with the pathwise derivatives of MODEL.md's "Derivatives"."""
    return _run(tables, params, protocol, solver)


def _none(x):
    return x is None


@_pull_program.def_jvp
def _pull_program_jvp(primals, tangents):
    """Tangents through the pull, expressed as J·t so that reverse mode can transpose them.

    J is the Jacobian with respect to the perturbed inputs alone (the bond tables' lengths,
    the polymer parameters, the protocol; never the solver's settings), one column per
    perturbed number, computed by forward mode through the loop with the moving-boundary
    terms (`_run(..., boundaries=True)`): k perturbed numbers cost one run carrying k
    tangents, for `jax.jvp` and `jax.grad` alike. The values returned are those of the
    plain program, bit for bit. Entries that did not happen (NaN in the event log) have
    derivative 0."""
    out = _run(*primals)
    p_leaves, p_def = jax.tree.flatten(primals[:3], is_leaf=_none)
    t_leaves = jax.tree.leaves(tangents[:3], is_leaf=_none)
    idx = [i for i, t in enumerate(t_leaves) if t is not None]
    if not idx:
        return out, jax.tree.map(lambda _: None, out)
    vals = [jnp.asarray(p_leaves[i]) for i in idx]

    def run(*perturbed):
        leaves = list(p_leaves)
        for i, v in zip(idx, perturbed, strict=True):
            leaves[i] = v
        return _run(*jax.tree.unflatten(p_def, leaves), primals[3], boundaries=True)

    sizes = [v.size for v in vals]
    k, offsets = sum(sizes), np.cumsum([0, *sizes])
    eye = jnp.eye(k, dtype=jnp.result_type(*vals))
    basis = [
        eye[:, o : o + n].reshape(k, *v.shape).astype(v.dtype)
        for v, o, n in zip(vals, offsets, sizes, strict=False)
    ]
    # the values are the plain run's: those of the pass with the tangents differ in the
    # last bits (another program, its sums fused otherwise)
    jac = jax.vmap(lambda *b: jax.jvp(run, tuple(vals), b)[1])(*basis)
    t_in = jnp.concatenate([jnp.ravel(t_leaves[i]) for i in idx]).astype(eye.dtype)

    def contract(j, y):
        if not jnp.issubdtype(jnp.result_type(y), jnp.floating):
            return None
        return jnp.tensordot(t_in, jnp.where(jnp.isfinite(y), j, 0.0), axes=1)

    return out, jax.tree.map(contract, jac, out)


_pull_jit = jax.jit(_pull_program)


def pull(
    population: Population,
    params: PolymerParams | None = None,
    speed=1e3,
    x_max=300.0,
    *,
    thresholds: str = "deterministic",
    key=None,
    protocol: Protocol | None = None,
    solver: SolverParams | None = None,
    throw: bool = True,
) -> PullResult:
    """Pull every polymer of `population` to a shared extension (SPEC 11).

    speed: nm/s (ignored when `protocol` is given); x_max: nm, the end of a
    constant-speed pull. The run stops at the protocol's end or when every
    polymer has detached. thresholds: "deterministic" (θ = 1, the paper) or
    "stochastic" (θ ~ Exp(1), needs `key`).

    Differentiable (`jax.jvp`, `jax.jacfwd`, `jax.grad`) with respect to `params`, the
    population's arrays, `speed` and `protocol`: the pathwise derivative under fixed
    thresholds (MODEL.md, "Derivatives"); the values are the same either way.

    Args:
        population: The polymers (`Population`, shape [..., P]).
        params: Polymer parameters; None: the defaults.
        speed: Pulling speed (nm/s) of the constant-speed protocol.
        x_max: Final extension (nm) of the constant-speed protocol.
        thresholds: "deterministic" or "stochastic".
        key: JAX PRNG key for the stochastic thresholds.
        protocol: An imposed extension history x(t); None: `constant_speed(speed, x_max)`.
        solver: Step control parameters; None: the defaults.
        throw: Raise when a concrete run ends with a `result` other than successful.

    Returns:
        The `PullResult`; trimmed to `n_steps` entries when the run is concrete.

    Raises:
        RuntimeError: float64 is not enabled, or (with `throw`) the run did not
            end successfully (the message names the `RESULTS` code).
        ValueError: `thresholds` is neither mode, `speed` or `x_max` is not
            positive, or `thresholds="stochastic"` without a `key`.
    """
    require_x64()
    params = PolymerParams() if params is None else params
    solver = SolverParams() if solver is None else solver
    check_thresholds("pull", thresholds)
    if protocol is None:
        protocol = constant_speed(speed, x_max)
    tables = make_tables(population, thresholds, key, max_event_blocks=solver.max_event_blocks)
    res = _pull_jit(tables.as_slots(), params, protocol, solver)
    # the program logs every slot; the population's own shape is cut here
    res = eqx.tree_at(lambda r: r.events, res, jax.tree.map(_cut(tables.unflatten), res.events))
    if is_concrete(res.n_steps):
        code = RESULTS(int(res.result))
        if throw and code != RESULTS.successful:
            t = float(res.time[int(res.n_steps) - 1])
            hint = ""
            if code == RESULTS.max_trials_reached:
                t0, t1 = float(protocol.times[0]), float(protocol.end_time)
                hint = "; " + budget_hint("SolverParams.max_trials", solver.max_trials, t, t0, t1)
            raise RuntimeError(f"sb.pull stopped at t = {t:.6g} s: {code.message}{hint}")
        k = int(res.n_steps)

        def per_step(r):
            return (r.time, r.extension, r.force, r.n_attached, r.dissipated, r.work)

        res = eqx.tree_at(per_step, res, tuple(_cut(lambda a: a[:k])(a) for a in per_step(res)))
    return res


def _cut(index):
    """`index` (a slice or reshape) applied on the host to a concrete array (a device
    slice compiles a program for every new length), traced to a tracer (a field under
    `jax.jvp` or `jax.grad` is one while `n_steps` is not)."""

    def cut(a):
        return jnp.asarray(index(np.asarray(a))) if is_concrete(a) else index(a)

    return cut
