"""What a chain run hands back: `SimulationResult`, assembled from the solver states of its
phases (`to_result`), and the errors a failed run raises (`raise_on_failure`)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..chain.config import ChainConfig
from ..chain.dynamic import DynState
from ..chain.equilibrium import Energy
from ..chain.quasistatic import ENERGY_FIELDS, QSState
from ..outcome import ENDINGS, FAILURES, RESULTS, budget_hint
from .executables import Program


class SimulationResult(eqx.Module):
    """Outputs of a chain run at the output times (SPEC 11); batched runs add a leading axis.

    T is the output buffer's length (`n_outputs` rows valid, the rows past them
    repeating the last), n the number of blocks.

    Attributes:
        time: [T] s.
        edge_displacement: [T] nm, the loaded edge block's displacement.
        crack_length: [T] nm.
        interface_force: [T] pN, F_int = Σ_i F_p,i.
        f_avg: [T] pN/nm, F_int / L_f.
        energy: name -> [T] pN·nm (the `ENERGY_FIELDS` terms, stored, dissipated,
            balance_error).
        block_displacement: [T, n] nm.
        spring_force: [T, n-1] pN.
        polymer_force: [T, n] pN, F_p,i of each block.
        mode: [T] 0 quasistatic, 1 dynamic.
        n_attached: [T] polymers still bound.
        block_detach_time: [n] s, exact time each block lost its last polymer
            (NaN: never).
        n_outputs: Valid rows.
        result: `RESULTS` code (of the quasistatic phase).
        instability_time: s, NaN if none.
        stats: Counts: trial / accepted / forced steps, Newton iterations, rejections
            by cause (and those of the dynamic phase).
        switch_time: s, start of the dynamic phase (NaN: none).
        break_time: s, first spring failure in the dynamic phase (NaN: none).
        dynamic_result: `RESULTS` code of the dynamic phase (-1: none).
        ending: `ENDINGS` code: how the run ended.
        event_time: [n·width, N+1] s, every polymer's events (SPEC 3): row
            b·width + j the j-th longest polymer of block b (padding last), column
            k < N the k-th loop release, column N the end bond; NaN: not (yet).
        event_extension: [n·width, N+1] nm, the block's displacement at the event.
        fibril_length: Static: L_f, nm.
        block_length: Static: a, nm.
    """

    time: jax.Array  # [T] s
    edge_displacement: jax.Array  # [T] nm
    crack_length: jax.Array  # [T] nm
    interface_force: jax.Array  # [T] pN, F_int = Σ_i F_p,i
    f_avg: jax.Array  # [T] pN/nm, F_int / L_f
    energy: dict  # name -> [T] pN·nm (ENERGY_FIELDS, stored, dissipated, balance_error)
    block_displacement: jax.Array  # [T, n] nm
    spring_force: jax.Array  # [T, n-1] pN
    polymer_force: jax.Array  # [T, n] pN, F_p,i of each block
    mode: jax.Array  # [T] 0 quasistatic, 1 dynamic
    n_attached: jax.Array  # [T]
    block_detach_time: jax.Array  # [n] s, exact time each block lost its last polymer (NaN: never)
    n_outputs: jax.Array  # valid rows
    result: jax.Array  # RESULTS code
    instability_time: jax.Array  # s, NaN if none
    stats: dict  # trial / accepted / forced steps, Newton iterations
    switch_time: jax.Array = None  # s, start of the dynamic phase (NaN: none)
    break_time: jax.Array = None  # s, first spring failure in the dynamic phase (NaN: none)
    dynamic_result: jax.Array = None  # RESULTS code of the dynamic phase (-1: none)
    ending: jax.Array = None  # ENDINGS code: how the run ended
    # every polymer's events (SPEC 3): [n·width, N+1], row b·width + j the j-th longest
    # polymer of block b (padding last), column k < N the k-th loop release, column N
    # the end bond; NaN: not (yet)
    event_time: jax.Array = None  # s
    event_extension: jax.Array = None  # nm, the block's displacement at the event
    fibril_length: float = eqx.field(static=True, default=2000.0)
    block_length: float = eqx.field(static=True, default=20.0)


def _per_run(f, n_valid, *arrays):
    """f(*arrays, n) for one run, vmapped over a batch (n_valid with a leading axis)."""
    return f(*arrays, n_valid) if n_valid.ndim == 0 else jax.vmap(f)(*arrays, n_valid)


def _pad_rows(out, n_valid):
    """Rows past the last output repeat it: padded outputs plot and reduce sanely."""

    def one(a, n):
        rows = jnp.arange(a.shape[0])
        return a[jnp.where(rows < n, rows, n - 1)]

    return jax.tree.map(lambda a: _per_run(one, n_valid, a), out)


def _merge_rows(qs_out, n_qs, dyn_out, n_dyn):
    """Quasistatic rows 0..n_qs-1, then dynamic rows 0..n_dyn-1, then the last row repeated."""

    def one(q, d, nq, nd):
        rows = jnp.arange(q.shape[0] + d.shape[0])
        total = nq + nd
        r = jnp.where(rows < total, rows, total - 1)
        from_q = q[jnp.clip(r, 0, q.shape[0] - 1)]
        from_d = d[jnp.clip(r - nq, 0, d.shape[0] - 1)]
        pick = (r < nq).reshape((-1,) + (1,) * (q.ndim - 1))
        return jnp.where(pick, from_q, from_d)

    def merge(q, d):
        if n_qs.ndim == 0:
            return one(q, d, n_qs, n_dyn)
        return jax.vmap(one)(q, d, n_qs, n_dyn)

    return jax.tree.map(merge, qs_out, dyn_out)


def energy_terms(rows) -> dict:
    """The energy account of every output row (`Energy`, pN·nm), [..., T, ENERGY_FIELDS]
    -> {term: [..., T]}, with its sums (stored, dissipated) and the balance error."""
    e = Energy(**{k: rows[..., i] for i, k in enumerate(ENERGY_FIELDS)})
    terms = {k: getattr(e, k) for k in ENERGY_FIELDS}
    terms.update(stored=e.stored, dissipated=e.dissipated, balance_error=e.balance_error)
    return terms


def _stats(state: QSState, dyn: DynState | None) -> dict:
    stats = {
        "trial_steps": state.n_trials,
        "accepted_steps": state.n_accepted,
        "forced_steps": state.n_forced,
        "newton_iterations": state.n_newton,
        # a rejected step counts under every cause that applied
        "rejected_newton": state.rejections[..., 0],
        "rejected_event_overshoot": state.rejections[..., 1],
        "rejected_double_event": state.rejections[..., 2],
        "rejected_deferred_events": state.rejections[..., 3],
        "rejected_integration": state.rejections[..., 4],
    }
    if dyn is not None:
        stats.update(
            {
                "dynamic_trial_steps": dyn.n_trials,
                "dynamic_accepted_steps": dyn.n_accepted,
                "dynamic_iterations": dyn.n_iter,
                "dynamic_rejected_convergence": dyn.rejections[..., 0],
                "dynamic_rejected_events": dyn.rejections[..., 1]
                + dyn.rejections[..., 2]
                + dyn.rejections[..., 3]
                + dyn.rejections[..., 4],
                "dynamic_rejected_motion": dyn.rejections[..., 5],
                # accepted steps that followed the chain as an equilibrium
                # (DynamicParams.relax_transits)
                "dynamic_equilibrium_steps": dyn.n_equilibrium,
                # accepted Newmark steps with the bonds held, and the segments they made
                # (DynamicParams.held_rtol); rate-integral events that a segment's
                # catch-up found (the hold's bound leaves none)
                "dynamic_held_steps": dyn.n_held,
                "dynamic_held_segments": dyn.n_segments,
                "dynamic_held_events": dyn.held_events,
                # brackets renewed within held segments (blocks that left theirs)
                "dynamic_held_renewals": dyn.n_renewals,
                # blocks whose guide fit was made (DynamicParams.guide)
                "dynamic_guide_fits": dyn.n_guide_fits,
                # s between dynamic outputs at the end (output_interval, doubled each time
                # the buffer filled: DynamicParams.output_rows)
                "dynamic_output_interval": dyn.dt_out,
            }
        )
    return stats


def dynamic_active(dyn: DynState):
    """Runs that have a dynamic phase (the others were given t_end = t_switch)."""
    return dyn.t_end > dyn.t_switch


def to_result(state: QSState, config: ChainConfig, dyn: DynState | None = None) -> SimulationResult:
    """The result of a run (or a batch) from its last quasistatic state and, where it had
    one, its last dynamic state (jnp throughout: it traces, and batches broadcast)."""
    return SimulationResult(**_result_arrays(state, config, dyn), **_lengths(config))


def assemble_result(state: QSState, config: ChainConfig, dyn: DynState | None = None):
    """`to_result` for concrete states, as one compiled program (`_result_program`): run
    op by op, its forty-odd small operations would each compile, 1.5 s of a new process's
    first result."""
    return SimulationResult(**_result_program(state, config, dyn), **_lengths(config))


def _lengths(config: ChainConfig) -> dict:
    """The result's static lengths (nm): the fibril's and a block's (a batch's first)."""
    return {
        "fibril_length": float(np.ravel(np.asarray(config.fibril.length))[0]),
        "block_length": float(np.ravel(np.asarray(config.fibril.block_length))[0]),
    }


def _result_arrays(state: QSState, config: ChainConfig, dyn: DynState | None) -> dict:
    """Every field of `SimulationResult` but its static lengths (`to_result`)."""
    if dyn is None:
        n_valid = state.n_out
        o = _pad_rows(state.out, n_valid)
    else:
        n_dyn = jnp.minimum(dyn.n_out, config.dynamic.output_rows)
        o = _merge_rows(state.out, state.n_out, dyn.out, n_dyn)
        n_valid = state.n_out + n_dyn
    last = state if dyn is None else dyn  # the phase the run ended in
    active = None if dyn is None else dynamic_active(dyn)
    nan = jnp.full_like(state.t, jnp.nan)
    return dict(
        time=o.time,
        edge_displacement=o.edge_displacement,
        crack_length=o.crack_length,
        interface_force=o.interface_force,
        f_avg=o.interface_force / jnp.expand_dims(jnp.asarray(config.fibril.length), -1),
        energy=energy_terms(o.energy),
        block_displacement=o.block_displacement,
        spring_force=o.spring_force,
        polymer_force=o.polymer_force,
        mode=o.mode,
        n_attached=o.n_attached,
        block_detach_time=last.block_detach_time,
        n_outputs=n_valid,
        result=state.result,
        instability_time=jnp.where(
            state.result == RESULTS.qs_instability, state.fail_time, jnp.nan
        ),
        stats=_stats(state, dyn),
        switch_time=nan if dyn is None else jnp.where(active, dyn.t_switch, jnp.nan),
        break_time=nan if dyn is None else dyn.t_break,
        dynamic_result=jnp.full_like(state.result, -1)
        if dyn is None
        else jnp.where(active, dyn.result, -1),
        ending=_ending(state, config, dyn, active),
        event_time=_block_major(last.bonds.event_time, config),
        event_extension=_block_major(last.bonds.event_extension, config),
    )


_result_program = Program("result_arrays", jax.jit(_result_arrays))


def _block_major(log, config: ChainConfig):
    """[..., width·n, K] slot log (slot j·n + b, `chain_tables`) -> [..., n·width, K] by
    block: row b·width + j is block b's j-th longest polymer."""
    n = config.fibril.n_blocks
    lead, k = log.shape[:-2], log.shape[-1]
    w = log.shape[-2] // n  # the config's slots_per_block, read where the config is traced
    return jnp.swapaxes(log.reshape(lead + (w, n, k)), -3, -2).reshape(lead + (n * w, k))


def _code(c):
    return jnp.asarray(int(c), jnp.int32)


def _failed(r):
    return jnp.isin(r, jnp.asarray(FAILURES))


def _ending(state: QSState, config, dyn: DynState | None, active) -> jax.Array:
    """ENDINGS code of each run, from the phase it ended in (jnp: batches too)."""
    qs_end = jnp.where(
        state.n_attached == 0,
        _code(ENDINGS.detached),
        jnp.where(
            state.result == RESULTS.qs_instability,
            _code(ENDINGS.instability),
            _code(ENDINGS.loading_ended),
        ),
    )
    qs_end = jnp.where(_failed(state.result), _code(ENDINGS.solver_failed), qs_end)
    if dyn is None:
        return qs_end
    duration = jnp.asarray(config.loading.duration)
    dyn_end = jnp.where(
        jnp.isfinite(dyn.t_break),
        _code(ENDINGS.fibril_failed),
        jnp.where(
            dyn.n_attached == 0,
            _code(ENDINGS.detached),
            jnp.where(
                dyn.t >= duration * (1 - 1e-12),
                _code(ENDINGS.loading_ended),
                jnp.where(
                    config.dynamic.stop_at_detachment
                    & jnp.any(dyn.block_detach_time >= dyn.t_switch[..., None], axis=-1),
                    _code(ENDINGS.first_detachment),
                    _code(ENDINGS.time_limit),
                ),
            ),
        ),
    )
    dyn_end = jnp.where(_failed(dyn.result), _code(ENDINGS.solver_failed), dyn_end)
    return jnp.where(active & ~_failed(state.result), dyn_end, qs_end)


def raise_on_failure(
    result: SimulationResult, state: QSState, dyn: DynState | None = None, config=None
):
    """Raise for the first run of `result` that failed (a non-finite state: FloatingPointError;
    the trial-step limit or a failed dynamic phase: RuntimeError), naming its step and block;
    for the quasistatic trial-step limit, with `config` (a ChainConfig), the budget that
    would reach the loading's end (`outcome.budget_hint`)."""
    codes = np.atleast_1d(np.asarray(result.result))
    blocks = np.atleast_1d(np.asarray(state.fail_block))
    times = np.atleast_1d(np.asarray(state.fail_time))
    trials = np.atleast_1d(np.asarray(state.n_trials))
    for i, code in enumerate(codes):
        if code == RESULTS.nonfinite:
            raise FloatingPointError(
                f"run {i}: {RESULTS(code).message} at trial step {int(trials[i])}, t = {times[i]:.6g} s, "
                f"block {int(blocks[i])}"
            )
        if code == RESULTS.max_trials_reached:
            hint = "" if config is None else "; " + _qs_budget(config, state, i)
            raise RuntimeError(f"run {i}: {RESULTS(code).message}{hint}")
    if dyn is None:
        return
    codes = np.atleast_1d(np.asarray(result.dynamic_result))
    blocks = np.atleast_1d(np.asarray(dyn.fail_block))
    times = np.atleast_1d(np.asarray(dyn.fail_time))
    trials = np.atleast_1d(np.asarray(dyn.n_trials))
    steps = np.atleast_1d(np.asarray(dyn.dt))
    for i, code in enumerate(codes):
        if code > 0:
            err = FloatingPointError if code == RESULTS.nonfinite else RuntimeError
            # the phase's end is not known ahead (a spring's failure plus settle_time, or a
            # detachment): the knob and the step it had reached, no number made up
            hint = (
                f"; the last step {steps[i]:.3g} s: raise DynamicParams.max_steps (the phase "
                "ends at a spring's failure plus settle_time, or at detachment)"
                if code == RESULTS.max_trials_reached
                else ""
            )
            raise err(
                f"run {i}, dynamic phase: {RESULTS(code).message} at dynamic step "
                f"{int(trials[i])}, t = {times[i]:.9g} s, block {int(blocks[i])}{hint}"
            )


def _qs_budget(config, state: QSState, i: int) -> str:
    """The max_trials that would reach the loading's end for run `i`, at the pace kept
    (`outcome.budget_hint`); a batch's runs share one duration."""
    t = float(np.atleast_1d(np.asarray(state.t))[i])
    duration = float(np.max(np.asarray(config.loading.duration)))
    return budget_hint("SolverParams.max_trials", int(config.solver.max_trials), t, 0.0, duration)
