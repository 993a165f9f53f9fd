"""What the quasistatic and the Newmark chain steppers share (paper A2; SPEC 7).

A chain step is a trial: the solver proposes the chain at t1 = t + Δt (an equilibrium,
or a Newmark step), the bond kinetics advance to it (`kinetics_trial`), the step
control judges it, and the events and the energy account follow where it is accepted
(`account_step`). An accepted trial becomes the state (`accept`); a rejected one leaves
the state as it was but for the trial counters (`tally`). An output row is written
where one is due (`record_if_due`), and the step's outcome joins the run's result,
the first failure sticking (`conclude`, `outcome.step_result`).
"""

import dataclasses
import functools
import operator
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from equinox import AbstractVar

from ..outcome import RESULTS, step_result
from ..polymer.kinetics import BondState, BondTables, after_reads, commit, trial_step
from ..polymer.step_control import EventVerdicts, judge
from ..polymer.wlc import wlc_force
from .config import ChainConfig
from .equilibrium import block_polymer_force, reaction_force, spring_forces, strains
from .fibril import SpringHistory, update_history
from .layout import active_slots, attached_per_block, crack_length, per_slot

MODE_QUASISTATIC = 0
MODE_DYNAMIC = 1

ENERGY_FIELDS = (
    "external_work",
    "stored_springs",
    "stored_polymers",
    "kinetic",
    "dissipated_polymers",
    "dissipated_fibril",
    "dissipated_relaxation",
)


class Outputs(eqx.Module):
    """Fixed-size output buffers, one row per output time."""

    time: jax.Array  # [T] s
    edge_displacement: jax.Array  # [T] nm
    crack_length: jax.Array  # [T] nm
    interface_force: jax.Array  # [T] pN
    n_attached: jax.Array  # [T]
    block_displacement: jax.Array  # [T, n] nm
    spring_force: jax.Array  # [T, n-1] pN
    polymer_force: jax.Array  # [T, n] pN, F_p,i of each block
    energy: jax.Array  # [T, 7] pN·nm, ENERGY_FIELDS
    mode: jax.Array  # [T] MODE_*


def empty_outputs(rows: int, n_blocks: int, dtype) -> Outputs:
    """`rows` rows of zeros for a chain of `n_blocks` blocks."""
    return Outputs(
        time=jnp.zeros((rows,), dtype),
        edge_displacement=jnp.zeros((rows,), dtype),
        crack_length=jnp.zeros((rows,), dtype),
        interface_force=jnp.zeros((rows,), dtype),
        n_attached=jnp.zeros((rows,), jnp.int32),
        block_displacement=jnp.zeros((rows, n_blocks), dtype),
        spring_force=jnp.zeros((rows, n_blocks - 1), dtype),
        polymer_force=jnp.zeros((rows, n_blocks), dtype),
        energy=jnp.zeros((rows, len(ENERGY_FIELDS)), dtype),
        mode=jnp.zeros((rows,), jnp.int32),
    )


def record(
    out: Outputs,
    i,
    t,
    u,
    bonds,
    history,
    tables,
    config,
    energy,
    mode,
    width=None,
    force=None,
    attached=None,
):
    """`out` with row i holding the chain at time t (s): displacements u [n] (nm), the
    bonds, the spring history and the energy account `energy` (equilibrium.Energy);
    `force`, if given, is every block's polymer force F_p,i [n] (pN) at u already known
    to the caller, else it is summed over every polymer here; `attached`, if given, each
    block's attached polymers [n] (the step's account has them), else counted here."""
    fib = config.fibril
    f = block_polymer_force(u, bonds, tables, config.polymer, width)[0] if force is None else force
    if attached is None:
        attached = attached_per_block(bonds, tables, width)
    e = jnp.stack([getattr(energy, k) for k in ENERGY_FIELDS])

    def put(buf, v):
        return buf.at[i].set(v, mode="drop")

    return Outputs(
        time=put(out.time, t),
        edge_displacement=put(out.edge_displacement, u[0]),
        crack_length=put(out.crack_length, crack_length(attached, fib)),
        interface_force=put(out.interface_force, jnp.sum(f)),
        n_attached=put(out.n_attached, jnp.sum(attached, dtype=jnp.int32)),
        block_displacement=put(out.block_displacement, u),
        spring_force=put(out.spring_force, spring_forces(u, history, fib)),
        polymer_force=put(out.polymer_force, f),
        energy=put(out.energy, e),
        mode=put(out.mode, jnp.asarray(mode, jnp.int32)),
    )


def settled_block_force(polymer_force, before: BondState, trial, u, tables: BondTables, params):
    """F_p,i [n] (pN) at u [n] after a trial step's events, without a pass over every
    polymer: the block sums of `polymer_force` [w, n] (each polymer's force at u with the
    bonds `before` the step: Newton's last evaluation) and each event slot's change of
    force there (its available length and attachment after the events, `trial`'s
    `event_values`; every other slot is as it was)."""
    n = tables.shape[1]
    slot = jnp.minimum(trial.slots, tables.n_slots - 1)  # n_slots: no event slot
    block = slot % n  # slot j·n + b is a polymer of block b
    x = u[block]
    ev = trial.event_values
    was = jnp.where(before.attached[slot], wlc_force(x, before.available_length[slot], params), 0)
    now = jnp.where(ev.attached, wlc_force(x, ev.available_length, params), 0.0)
    change = jnp.where(trial.slots < tables.n_slots, now - was, 0.0)
    return jnp.sum(polymer_force, axis=0) + jnp.zeros((n,), change.dtype).at[block].add(change)


class ChainState(eqx.Module):
    """The fields of every chain stepper's state (`QSState`, `DynState`).

    Abstract: each state declares these fields itself, in its own order, which is the
    leaf order of its checkpoints (`equinox.tree_serialise_leaves`). (No postponed
    annotations in this module: equinox reads the `AbstractVar` ones.)
    """

    t: AbstractVar[jax.Array]  # s
    u: AbstractVar[jax.Array]  # [n] nm
    velocity: AbstractVar[jax.Array]  # [n] nm/s
    dt: AbstractVar[jax.Array]  # s, the next trial step
    bonds: AbstractVar[BondState]
    history: AbstractVar[SpringHistory]
    external_work: AbstractVar[jax.Array]  # pN·nm
    reaction: AbstractVar[jax.Array]  # pN, R after the last step's events
    dissipated_polymers: AbstractVar[jax.Array]  # pN·nm
    dissipated_relaxation: AbstractVar[jax.Array]  # pN·nm, Energy.dissipated_relaxation
    n_attached: AbstractVar[jax.Array]
    block_detach_time: AbstractVar[
        jax.Array
    ]  # [n] s, when each block lost its last polymer (NaN: not yet)
    n_trials: AbstractVar[jax.Array]  # trial steps, accepted and rejected
    n_accepted: AbstractVar[jax.Array]
    rejections: AbstractVar[jax.Array]  # [causes] rejected steps by cause
    result: AbstractVar[jax.Array]  # RESULTS code
    fail_time: AbstractVar[jax.Array]  # s, the step that set `result` (NaN: none)
    fail_block: AbstractVar[jax.Array]  # the block it names (-1: none)
    n_out: AbstractVar[jax.Array]  # rows of `out` written
    out: AbstractVar[Outputs]


class KineticsTrial(eqx.Module):
    """The bond kinetics of a trial step at the solved displacements, and its verdicts."""

    trial: object  # kinetics.Trial
    verdicts: EventVerdicts  # what the kinetics rules say of it (step_control.judge)


def kinetics_trial(
    bonds,
    tables,
    config,
    u1,
    dt,
    loading_block,
    *,
    polymer_force=None,
    u0=None,
    width=None,
    boundaries=False,
    jump=None,
) -> KineticsTrial:
    """Advance every polymer's rate integrals to its block's displacement u1 [n];
    `loading_block` [n] says which blocks load. `polymer_force` [w, n] (pN): the forces
    at u1 from the last Newton evaluation, reused so the kinetics evaluate no WLC; `u0`
    [n]: the step's start, for the log. `width`: only the first `width` columns of
    polymers (all the attached ones) advance. `boundaries` (static): the events carry the
    derivatives' moving-boundary terms (`kinetics.trial_step`; the tangent runs of
    `study.derivatives`), and `jump` [n] (nm) is how far the last step's ruptures settled
    each block."""

    def to_slots(a):
        return per_slot(a, tables, width)

    trial = trial_step(
        bonds,
        tables,
        to_slots(u1),
        dt,
        to_slots(loading_block),
        config.polymer,
        force=None if polymer_force is None else polymer_force.reshape(-1),
        extension_start=None if u0 is None else to_slots(u0),
        precision=config.solver.precision,
        n_active=active_slots(tables, width),
        boundaries=boundaries,
        extension_jump=None if jump is None else to_slots(jump),
    )
    return KineticsTrial(trial, judge(trial, tables.max_event_blocks, config.solver))


class StepAccount(eqx.Module):
    """A trial step's bonds, spring history and energy account, as of its end."""

    bonds: BondState  # the step's events committed where it is accepted
    history: SpringHistory
    external_work: jax.Array  # pN·nm, W + ½ (R_0 + R_1) Δu_0 (trapezoid)
    dissipated_polymers: jax.Array  # pN·nm
    reaction: jax.Array  # pN, R after the step's events
    attached_per_block: jax.Array  # [n]


def account_step(
    state: ChainState,
    kt: KineticsTrial,
    tables,
    config,
    u1,
    t1,
    accept,
    width=None,
    boundaries=False,
) -> StepAccount:
    """Commit the events (where accepted) and advance the spring history and the energy
    account over the step from `state` to the displacements u1 [n] at t1. `boundaries`
    (static): the trial was made with them (`kinetics_trial`)."""
    fib = config.fibril
    r_pre = reaction_force(u1, state.history, state.bonds, tables, config, width)
    accept = after_reads(accept, kt.trial, r_pre)  # the same flag, after the reads
    bonds = commit(state.bonds, kt.trial, tables, t1, accept, t1 - state.t, boundaries)
    history = update_history(strains(u1, fib), state.history, fib)
    r_post = reaction_force(u1, history, bonds, tables, config, width)
    work = state.external_work + 0.5 * (state.reaction + r_pre) * (u1[0] - state.u[0])
    diss = state.dissipated_polymers + kt.trial.dissipated
    return StepAccount(bonds, history, work, diss, r_post, attached_per_block(bonds, tables, width))


def pick(accepted, new, old):
    """`new` where the step is accepted, else `old` (pytrees of one structure)."""
    return jax.tree.map(lambda a, b: jnp.where(accepted, a, b), new, old)


def accept(state: ChainState, accepted, **proposal) -> ChainState:
    """`state` with each field named in `proposal` taking the trial's value where the
    step is accepted; a rejected step keeps the old value."""
    return dataclasses.replace(
        state, **{k: pick(accepted, v, getattr(state, k)) for k, v in proposal.items()}
    )


def detach_times(state: ChainState, accepted, attached_per_block, t_detach):
    """[n] s: the blocks that lost their last polymer in an accepted step detach at
    `t_detach` (s, [n] or scalar); the others keep their time (NaN: still attached)."""
    new = accepted & jnp.isnan(state.block_detach_time) & (attached_per_block == 0)
    return jnp.where(new, t_detach, state.block_detach_time)


def fresh_tally(n_causes: int, dtype) -> dict:
    """The trial counters and result of a stepper that has not stepped yet: no trials,
    no rejections (`n_causes` of them, the length of `ChainState.rejections`), the
    result successful, no failure time or block."""
    return {
        "n_trials": jnp.asarray(0, jnp.int32),
        "n_accepted": jnp.asarray(0, jnp.int32),
        "rejections": jnp.zeros((n_causes,), jnp.int32),
        "result": jnp.asarray(int(RESULTS.successful), jnp.int32),
        "fail_time": jnp.asarray(jnp.nan, dtype),
        "fail_block": jnp.asarray(-1, jnp.int32),
    }


def tally(state: ChainState, accepted, causes: Sequence) -> dict:
    """The trial counters after one more trial: `n_trials`, `n_accepted` and
    `rejections`, where a rejected step counts under every one of `causes` (bools, in
    the order of `state.rejections`) that held."""
    return {
        "n_trials": state.n_trials + 1,
        "n_accepted": state.n_accepted + accepted,
        "rejections": state.rejections
        + (~accepted).astype(jnp.int32) * jnp.stack(causes).astype(jnp.int32),
    }


def record_if_due(
    state: ChainState,
    write,
    energy: Callable,
    t1,
    u1,
    bonds,
    history,
    tables: BondTables,
    config: ChainConfig,
    mode: int,
    width=None,
    force=None,
    attached=None,
) -> dict:
    """`out` with row `n_out` recorded where `write`, and `n_out` counted on; `energy()`
    gives the energy account, evaluated only where a row is written (`lax.cond`), and
    `force()`, if given, `record`'s `force`, likewise; `attached`: `record`'s."""

    def write_row(o):
        f = None if force is None else force()
        return record(
            o,
            state.n_out,
            t1,
            u1,
            bonds,
            history,
            tables,
            config,
            energy(),
            mode,
            width,
            f,
            attached,
        )

    return {
        "out": jax.lax.cond(write, write_row, lambda o: o, state.out),
        "n_out": state.n_out + write,
    }


def conclude(state: ChainState, outcomes: Sequence, t1, bad_block, blamed_for=None) -> dict:
    """`result`, `fail_time` and `fail_block` after a step ending at t1 (s).

    `outcomes`: (condition, RESULTS code) pairs, highest priority first
    (`outcome.step_result`: the first failure sticks). The step that sets the result
    stamps its time, and names `bad_block` where the result is one of `blamed_for`
    (None: every one).
    """
    result = step_result(state.result, outcomes)
    failed_now = (result != RESULTS.successful) & (state.result == RESULTS.successful)
    blamed = failed_now
    if blamed_for is not None:
        blamed = failed_now & functools.reduce(operator.or_, [result == c for c in blamed_for])
    return {
        "result": result,
        "fail_time": jnp.where(failed_now, t1, state.fail_time),
        "fail_block": jnp.where(blamed, bad_block, state.fail_block),
    }
