"""Drivers of chain runs: `simulate` (one run) and `simulate_ensemble` (a batch).

A long run is a Python loop over jitted chunks of trial steps, with a progress
line (simulated time, crack length). The chunk size changes nothing but how
often control comes back to Python: the step sequence is the same.
"""

from __future__ import annotations

import sys
import time as _time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._validation import require_x64
from .chain import ChainConfig, chain_tables
from .quasistatic import ENERGY_FIELDS, RESULTS, QSState, init_state, run_chunk


class SimulationResult(eqx.Module):
    """Outputs of a chain run at the output times (SPEC 11); batched runs add a leading axis."""

    time: jax.Array  # [T] s
    edge_displacement: jax.Array  # [T] nm
    crack_length: jax.Array  # [T] nm
    interface_force: jax.Array  # [T] pN, F_int = Σ_i F_p,i
    f_avg: jax.Array  # [T] pN/nm, F_int / L_f
    energy: dict  # name -> [T] pN·nm (ENERGY_FIELDS, stored, dissipated, balance_error)
    block_displacement: jax.Array  # [T, n] nm
    spring_force: jax.Array  # [T, n-1] pN
    mode: jax.Array  # [T] 0 quasistatic, 1 dynamic
    n_attached: jax.Array  # [T]
    block_detach_time: jax.Array  # [n] s, exact time each block lost its last polymer (NaN: never)
    n_outputs: jax.Array  # valid rows
    result: jax.Array  # RESULTS code
    instability_time: jax.Array  # s, NaN if none
    stats: dict  # trial / accepted / forced steps, Newton iterations
    fibril_length: float = eqx.field(static=True, default=2000.0)
    block_length: float = eqx.field(static=True, default=20.0)


def _to_result(state: QSState, config: ChainConfig) -> SimulationResult:
    o = state.out
    n_valid = state.n_out

    def pad_one(a, n):
        rows = jnp.arange(a.shape[0])
        return a[jnp.where(rows < n, rows, n - 1)]

    def pad(a):
        # rows past the last output repeat it: padded outputs plot and reduce sanely
        if n_valid.ndim == 0:
            return pad_one(a, n_valid)
        return jax.vmap(pad_one)(a, n_valid)

    e = pad(o.energy)
    energy = {k: e[..., i] for i, k in enumerate(ENERGY_FIELDS)}
    energy["stored"] = energy["stored_springs"] + energy["stored_polymers"] + energy["kinetic"]
    energy["dissipated"] = energy["dissipated_polymers"] + energy["dissipated_fibril"]
    energy["balance_error"] = energy["external_work"] - energy["stored"] - energy["dissipated"]
    f_int = pad(o.interface_force)
    return SimulationResult(
        time=pad(o.time),
        edge_displacement=pad(o.edge_displacement),
        crack_length=pad(o.crack_length),
        interface_force=f_int,
        f_avg=f_int / config.fibril.length,
        energy=energy,
        block_displacement=pad(o.block_displacement),
        spring_force=pad(o.spring_force),
        mode=pad(o.mode),
        n_attached=pad(o.n_attached),
        block_detach_time=state.block_detach_time,
        n_outputs=n_valid,
        result=state.result,
        instability_time=jnp.where(
            state.result == RESULTS.qs_instability, state.fail_time, jnp.nan
        ),
        stats={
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
        },
        fibril_length=float(config.fibril.length),
        block_length=float(config.fibril.block_length),
    )


@jax.jit
def _setup(key, config):
    tables = chain_tables(key, config)
    return tables, init_state(tables, config)


def _chunk(state, tables, config, n_trials):
    return run_chunk(state, tables, config, n_trials)


_chunk_jit = jax.jit(_chunk, static_argnames=("n_trials",))


def _done(state, config) -> bool:
    return not bool(
        np.any(
            (np.asarray(state.t) < float(config.loading.duration))
            & (np.asarray(state.n_attached) > 0)
            & (np.asarray(state.result) == RESULTS.successful)
        )
    )


def _check_config(config: ChainConfig):
    if not isinstance(config, ChainConfig):
        raise TypeError(f"simulate needs a ChainConfig, got {type(config).__name__}")
    if config.slots_per_block < 1:
        raise ValueError(
            f"ChainConfig: round(D·a) = {config.slots_per_block} polymers per block; "
            "raise population.density or the block length"
        )


def _progress(state, config, started, stream):
    t = float(np.max(np.asarray(state.t)))
    crack = float(np.max(np.asarray(state.out.crack_length)))
    frac = min(t / float(config.loading.duration), 1.0)
    bar = "#" * int(30 * frac)
    stream.write(
        f"\r[{bar:<30}] t = {t:.4f} s  crack = {crack:7.1f} nm  ({_time.perf_counter() - started:5.1f} s)"
    )
    stream.flush()


def _drive(state, tables, config, chunk, progress):
    """Call the jitted `chunk(state, tables)` until every run has ended."""
    started = _time.perf_counter()
    while not _done(state, config):
        state = chunk(state, tables)
        if progress:
            _progress(state, config, started, sys.stderr)
    if progress:
        sys.stderr.write("\n")
    return state


def _raise_on_failure(result: SimulationResult, state: QSState):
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
            raise RuntimeError(f"run {i}: {RESULTS(code).message}")


def simulate(
    config: ChainConfig | None = None,
    key=None,
    *,
    chunk_size: int = 2000,
    progress: bool = False,
    throw: bool = True,
) -> SimulationResult:
    """One quasistatic chain run (SPEC 7). A quasistatic instability is a result, not an
    error: it ends the run and its time is `instability_time`."""
    require_x64()
    config = ChainConfig() if config is None else config
    _check_config(config)
    config = config.resolved()
    key = jax.random.PRNGKey(0) if key is None else key
    tables, state = _setup(key, config)
    state = _drive(
        state, tables, config, lambda s, t: _chunk_jit(s, t, config, n_trials=chunk_size), progress
    )
    res = _to_result(state, config)
    if throw:
        _raise_on_failure(res, state)
    return res


def simulate_ensemble(
    config: ChainConfig | None = None,
    keys=None,
    *,
    chunk_size: int = 2000,
    progress: bool = False,
    throw: bool = True,
    shard: bool = True,
) -> SimulationResult:
    """A batch of runs, one per key, vmapped as one batch (results gain a leading axis).

    With several local devices the batch axis is sharded across them
    (`jax.sharding`); each run's numbers do not depend on the batching.
    """
    require_x64()
    config = ChainConfig() if config is None else config
    _check_config(config)
    config = config.resolved()
    keys = jnp.asarray(keys)
    tables, state = jax.jit(jax.vmap(lambda k: _setup(k, config)))(keys)
    devices = jax.local_devices()
    if shard and len(devices) > 1 and keys.shape[0] % len(devices) == 0:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        mesh = Mesh(np.array(devices), ("batch",))
        spec = NamedSharding(mesh, PartitionSpec("batch"))
        tables, state = jax.device_put((tables, state), spec)
    chunk = jax.jit(jax.vmap(lambda s, t: run_chunk(s, t, config, chunk_size)))
    state = _drive(state, tables, config, chunk, progress)
    res = _to_result(state, config)
    if throw:
        _raise_on_failure(res, state)
    return res
