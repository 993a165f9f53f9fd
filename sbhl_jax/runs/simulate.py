"""Drivers of chain runs: `simulate` (one run) and `simulate_ensemble` (a batch).

A long run is a Python loop over jitted chunks of trial steps, with a progress
line (simulated time, crack length). The chunk size changes nothing but how
often control comes back to Python: the step sequence is the same.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import sys
import time as _time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validation import require_x64
from ..chain import dynamic
from ..chain.config import ChainConfig
from ..chain.dynamic import DynState
from ..chain.layout import chain_tables
from ..chain.quasistatic import ENERGY_FIELDS, QSState, column_levels, init_state, run_chunk
from ..outcome import ENDINGS, FAILURES, RESULTS
from . import host
from .checkpoint import open_checkpoint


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


def _merge_rows(qs_out, n_qs, dyn_out, n_dyn):
    """Quasistatic rows 0..n_qs-1, then dynamic rows 0..n_dyn-1, then the last row repeated."""

    def one(q, nq, d, nd):
        rows = jnp.arange(q.shape[0] + d.shape[0])
        total = nq + nd
        r = jnp.where(rows < total, rows, total - 1)
        from_q = q[jnp.clip(r, 0, q.shape[0] - 1)]
        from_d = d[jnp.clip(r - nq, 0, d.shape[0] - 1)]
        pick = (r < nq).reshape((-1,) + (1,) * (q.ndim - 1))
        return jnp.where(pick, from_q, from_d)

    def merge(q, d):
        if n_qs.ndim == 0:
            return one(q, n_qs, d, n_dyn)
        return jax.vmap(one)(q, n_qs, d, n_dyn)

    return jax.tree.map(merge, qs_out, dyn_out)


def _to_result(
    state: QSState, config: ChainConfig, dyn: DynState | None = None
) -> SimulationResult:
    o = state.out
    n_valid = state.n_out
    if dyn is not None:
        n_dyn = jnp.minimum(dyn.n_out, config.dynamic.output_rows)
        o = _merge_rows(o, state.n_out, dyn.out, n_dyn)
        n_valid = state.n_out + n_dyn
    else:

        def pad_one(a, n):
            rows = jnp.arange(a.shape[0])
            return a[jnp.where(rows < n, rows, n - 1)]

        def pad(a):
            # rows past the last output repeat it: padded outputs plot and reduce sanely
            if n_valid.ndim == 0:
                return pad_one(a, n_valid)
            return jax.vmap(pad_one)(a, n_valid)

        o = jax.tree.map(pad, o)

    e = o.energy
    energy = {k: e[..., i] for i, k in enumerate(ENERGY_FIELDS)}
    energy["stored"] = energy["stored_springs"] + energy["stored_polymers"] + energy["kinetic"]
    energy["dissipated"] = (
        energy["dissipated_polymers"]
        + energy["dissipated_fibril"]
        + energy["dissipated_relaxation"]
    )
    energy["balance_error"] = energy["external_work"] - energy["stored"] - energy["dissipated"]
    f_int = o.interface_force
    nan = jnp.full_like(state.t, jnp.nan)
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
                # s between dynamic outputs at the end (output_interval, doubled each time
                # the buffer filled: DynamicParams.output_rows)
                "dynamic_output_interval": dyn.dt_out,
            }
        )
    active = None if dyn is None else _dyn_active(dyn)
    ending = _ending(state, config, dyn, active)
    return SimulationResult(
        time=o.time,
        edge_displacement=o.edge_displacement,
        crack_length=o.crack_length,
        interface_force=f_int,
        f_avg=f_int / jnp.expand_dims(jnp.asarray(config.fibril.length), -1),
        energy=energy,
        block_displacement=o.block_displacement,
        spring_force=o.spring_force,
        polymer_force=o.polymer_force,
        mode=o.mode,
        n_attached=o.n_attached,
        block_detach_time=state.block_detach_time if dyn is None else dyn.block_detach_time,
        n_outputs=n_valid,
        result=state.result,
        instability_time=jnp.where(
            state.result == RESULTS.qs_instability, state.fail_time, jnp.nan
        ),
        stats=stats,
        switch_time=nan if dyn is None else jnp.where(active, dyn.t_switch, jnp.nan),
        break_time=nan if dyn is None else dyn.t_break,
        dynamic_result=jnp.full_like(state.result, -1)
        if dyn is None
        else jnp.where(active, dyn.result, -1),
        ending=ending,
        event_time=_block_major((state.bonds if dyn is None else dyn.bonds).event_time, config),
        event_extension=_block_major(
            (state.bonds if dyn is None else dyn.bonds).event_extension, config
        ),
        fibril_length=float(np.ravel(np.asarray(config.fibril.length))[0]),
        block_length=float(np.ravel(np.asarray(config.fibril.block_length))[0]),
    )


def _block_major(log, config: ChainConfig):
    """[..., width·n, K] slot log (slot j·n + b, `chain_tables`) -> [..., n·width, K] by
    block: row b·width + j is block b's j-th longest polymer."""
    n, w = config.fibril.n_blocks, config.slots_per_block
    lead, k = log.shape[:-2], log.shape[-1]
    return jnp.swapaxes(log.reshape(lead + (w, n, k)), -3, -2).reshape(lead + (n * w, k))


def _code(c):
    return jnp.asarray(int(c), jnp.int32)


def _ending(state: QSState, config, dyn: DynState | None, active) -> jax.Array:
    """ENDINGS code of each run, from the phase it ended in (jnp: batches too)."""

    def failed(r):
        return jnp.isin(r, jnp.asarray(FAILURES))

    qs_end = jnp.where(
        state.n_attached == 0,
        _code(ENDINGS.detached),
        jnp.where(
            state.result == RESULTS.qs_instability,
            _code(ENDINGS.instability),
            _code(ENDINGS.loading_ended),
        ),
    )
    qs_end = jnp.where(failed(state.result), _code(ENDINGS.solver_failed), qs_end)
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
    dyn_end = jnp.where(failed(dyn.result), _code(ENDINGS.solver_failed), dyn_end)
    return jnp.where(active & ~failed(state.result), dyn_end, qs_end)


@jax.jit
def _setup(key, config):
    tables = chain_tables(key, config)
    return tables, init_state(tables, config)


def _chunk(state, tables, config, n_trials, level=None):
    return run_chunk(state, tables, config, n_trials, level)


_chunk_jit = jax.jit(_chunk, static_argnames=("n_trials", "level"))


def _narrowing_chunk(config, chunk_size, compiled=None):
    """chunk(state, tables) for one run: the program of the state's column level
    (`quasistatic.run_chunk`), from `compiled` {level: program, or a future of one}
    where given."""

    def chunk(s, t):
        level = int(s.level)
        if compiled is not None and level in compiled:
            program = compiled[level]
            if isinstance(program, concurrent.futures.Future):
                program = program.result()
            return program(s, t, config)
        return _chunk_jit(s, t, config, n_trials=chunk_size, level=level)

    return chunk


def compile_levels(state, tables, config, chunk_size, executor):
    """{level: future of its compiled chunk program} for the state's column level and
    every narrower one, compiled on `executor`'s threads, the state's own first.

    A run to full detachment passes through every level. Submitted together, on a pool
    of one thread per core, they compile beside the run's first chunks instead of
    stalling it at each level change. (Side by side they compile no faster than one
    after another with jaxlib 0.10, whose compile of one program keeps 1.7 cores busy;
    MODEL.md, "Slot layout".)"""
    first = int(state.level)
    n_levels = len(column_levels(tables, config))

    def build(k):
        return _chunk_jit.lower(state, tables, config, n_trials=chunk_size, level=k).compile()

    return {k: executor.submit(build, k) for k in range(first, n_levels)}


def _done(state, config) -> bool:
    # duration is a scalar, or one per run for a batch of configs (simulate_batch)
    return not bool(
        np.any(
            (np.asarray(state.t) < np.asarray(config.loading.duration))
            & (np.asarray(state.n_attached) > 0)
            & (np.asarray(state.result) == RESULTS.successful)
        )
    )


def _dyn_active(dyn: DynState):
    """Runs that have a dynamic phase (the others were given t_end = t_switch)."""
    return dyn.t_end > dyn.t_switch


_running_jit = jax.jit(lambda dyn: dynamic.running(dyn, None))


def _dyn_done(dyn: DynState, config) -> bool:
    return not bool(np.any(np.asarray(_running_jit(dyn))))


def _dyn_init(state, tables, config):
    """The dynamic phase's start, for every run that switched (or all, in mode "dynamic")."""
    dyn = dynamic.init_from_quasistatic(state, tables, config)
    if config.dynamic.mode == "dynamic":
        go = jnp.asarray(True)
    else:
        go = (
            (state.result == RESULTS.switched)
            | (state.result == RESULTS.qs_instability)
            | (state.result == RESULTS.runaway)
        )
    return eqx.tree_at(lambda d: d.t_end, dyn, jnp.where(go, dyn.t_end, dyn.t_switch))


_dyn_init_jit = jax.jit(_dyn_init)
_dyn_chunk_jit = jax.jit(dynamic.run_chunk, static_argnames=("n_trials",))


def _wants_dynamic(state, config) -> bool:
    if config.dynamic.mode == "quasistatic":
        return False
    if config.dynamic.mode == "dynamic":
        return True
    r = np.asarray(state.result)
    handed = (RESULTS.switched, RESULTS.qs_instability, RESULTS.runaway)
    return bool(np.any(np.isin(r, handed)))


def _check_config(config: ChainConfig):
    if not isinstance(config, ChainConfig):
        raise TypeError(f"simulate needs a ChainConfig, got {type(config).__name__}")
    if config.slots_per_block < 1:
        raise ValueError(
            f"ChainConfig: round(D·a) = {config.slots_per_block} polymers per block; "
            "raise population.density or the block length"
        )


def _progress(state, config, started, stream, final=False):
    t = float(np.max(np.asarray(state.t)))
    crack = float(np.max(np.asarray(state.out.crack_length)))
    frac = min(t / float(np.max(np.asarray(config.loading.duration))), 1.0)
    finished = (np.asarray(state.n_attached) == 0) | (
        np.asarray(state.t) >= np.asarray(config.loading.duration)
    )
    if final and np.all(finished):
        # a run ends at full detachment, usually well before loading.duration: it is done
        # (one stopped by a failure or handed to the dynamic solver is not, and says so)
        frac = 1.0
    bar = "#" * int(30 * frac)
    stream.write(
        f"\r[{bar:<30}] {100 * frac:3.0f} %  t = {t:.4f} s  crack = {crack:7.1f} nm  "
        f"({_time.perf_counter() - started:5.1f} s)"
    )
    stream.flush()


def _drive(state, tables, config, chunk, progress, done=_done, show=_progress, save=None):
    """Call the jitted `chunk(state, tables)` until every run has ended (`save(state)` after each)."""
    started = _time.perf_counter()
    if progress:
        # the first chunk compiles the program (seconds, silent otherwise); later calls reuse
        # it, and the narrower column levels compile beside the run (`compile_levels`) or,
        # in a one-core process, when the run first reaches them
        sys.stderr.write("compiling (first chunk) ...")
        sys.stderr.flush()
    first = True
    while not done(state, config):
        state = chunk(state, tables)
        if save is not None:
            save(state)
        if progress:
            if first:
                sys.stderr.write(f" {_time.perf_counter() - started:.1f} s\n")
                first = False
            show(state, config, started, sys.stderr)
    if progress:
        if first:
            sys.stderr.write(" nothing to run\n")
        else:
            show(state, config, started, sys.stderr, final=True)
        sys.stderr.write("\n")
    return state


def _dyn_progress(state, config, started, stream, final=False):
    t = float(np.max(np.asarray(state.t - state.t_switch)))
    stream.write(
        f"\r[dynamic] t - t_switch = {t * 1e9:10.3f} ns  steps = {int(np.max(np.asarray(state.n_trials)))}"
        f"  ({_time.perf_counter() - started:5.1f} s)"
    )
    stream.flush()


def _run(state, tables, config, qs_chunk, dyn_chunk, progress, dyn_init, ckpt=None):
    """The quasistatic phase, then the dynamic one where it is wanted (SPEC 7);
    `dyn_init(state, tables)` starts the dynamic phase from the quasistatic state.

    With a `Checkpoint`, each phase saves after every chunk; `state` is the quasistatic
    phase's start (the caller has restored it), the dynamic phase starts from its saved
    state, if any, or is recomputed from the final quasistatic state."""
    save = {} if ckpt is None else {p: ckpt.saver(p) for p in ("quasistatic", "dynamic")}
    if config.dynamic.mode != "dynamic":
        state = _drive(state, tables, config, qs_chunk, progress, save=save.get("quasistatic"))
    if not _wants_dynamic(state, config):
        return state, None
    dyn = dyn_init(state, tables)
    if ckpt is not None:
        dyn = ckpt.restore("dynamic", dyn)
    dyn = _drive(
        dyn,
        tables,
        config,
        dyn_chunk,
        progress,
        done=_dyn_done,
        show=_dyn_progress,
        save=save.get("dynamic"),
    )
    return state, dyn


def _raise_on_failure(result: SimulationResult, state: QSState, dyn: DynState | None = None):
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
    if dyn is None:
        return
    codes = np.atleast_1d(np.asarray(result.dynamic_result))
    blocks = np.atleast_1d(np.asarray(dyn.fail_block))
    times = np.atleast_1d(np.asarray(dyn.fail_time))
    trials = np.atleast_1d(np.asarray(dyn.n_trials))
    for i, code in enumerate(codes):
        if code > 0:
            err = FloatingPointError if code == RESULTS.nonfinite else RuntimeError
            raise err(
                f"run {i}, dynamic phase: {RESULTS(code).message} at dynamic step "
                f"{int(trials[i])}, t = {times[i]:.9g} s, block {int(blocks[i])}"
            )


def simulate(
    config: ChainConfig | None = None,
    key=None,
    *,
    chunk_size: int = 2000,
    progress: bool = False,
    throw: bool = True,
    checkpoint=None,
) -> SimulationResult:
    """One chain run (SPEC 7): quasistatic, switching to the dynamic solver near yield or
    at a quasistatic instability (`config.dynamic.mode`). A quasistatic instability is a
    result, not an error: its time is `instability_time`, and in mode "auto" the run
    continues dynamically from the last equilibrium.

    `checkpoint`: a folder (or a `Checkpoint`); the state is saved there after every
    chunk, and a folder holding a checkpoint of the same config and key is continued
    from it, with results identical to an uninterrupted run (`checkpoint.py`)."""
    require_x64()
    config = ChainConfig() if config is None else config
    _check_config(config)
    config = config.resolved()
    key = jax.random.PRNGKey(0) if key is None else key
    ckpt = None if checkpoint is None else open_checkpoint(checkpoint, config, key)
    tables, state = _setup(key, config)
    if ckpt is not None:
        state = ckpt.restore("quasistatic", state)
    n_cores = len(host.usable_cores())
    levels = len(column_levels(tables, config)) - int(state.level)
    # narrower levels compile on spare cores while the run starts (`compile_levels`);
    # a one-core process (an ensemble worker) compiles each when it reaches it, and a
    # run with no quasistatic steps left (mode "dynamic", a finished checkpoint) none
    steps_left = config.dynamic.mode != "dynamic" and not _done(state, config)
    pool = (
        concurrent.futures.ThreadPoolExecutor(min(n_cores, levels), "sbhl-compile")
        if n_cores > 1 and levels > 1 and steps_left
        else None
    )
    programs = None if pool is None else compile_levels(state, tables, config, chunk_size, pool)
    try:
        state, dyn = _run(
            state,
            tables,
            config,
            _narrowing_chunk(config, chunk_size, programs),
            lambda s, t: _dyn_chunk_jit(s, t, config, n_trials=chunk_size),
            progress,
            lambda s, t: _dyn_init_jit(s, t, config),
            ckpt=ckpt,
        )
    finally:
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
    res = _to_result(state, config, dyn)
    if throw:
        _raise_on_failure(res, state, dyn)
    return res


def stack_configs(configs) -> ChainConfig:
    """One ChainConfig whose every leaf has a leading batch axis, from a list of configs.

    The configs may differ in any numeric parameter (density, mineralization, rates,
    speed, ...). They must agree on the static choices (n_blocks, n_bonds, thresholds,
    solver modes) and on the chain length and loading duration, which size the outputs.
    Every config is padded to the widest block (`max_polymers_per_block`) and the longest
    output buffer, so a sweep over D is one batch (SPEC 2).
    """
    configs = list(configs)
    if not configs:
        raise ValueError("stack_configs needs at least one ChainConfig")
    for i, c in enumerate(configs):
        if not isinstance(c, ChainConfig):
            raise TypeError(f"stack_configs: item {i} is a {type(c).__name__}, not a ChainConfig")
        _check_config(c)
    res = [c.resolved() for c in configs]
    width = max(c.max_polymers_per_block for c in res)
    rows = max(c.output_rows for c in res)
    res = [dataclasses.replace(c, max_polymers_per_block=width, output_rows=rows) for c in res]
    ref_def = jax.tree.structure(res[0])
    for i, c in enumerate(res[1:], start=1):
        if jax.tree.structure(c) != ref_def:
            raise ValueError(
                f"stack_configs: config {i} differs from config 0 in a static choice "
                f"(n_blocks, n_bonds, thresholds, solver modes or iteration limits): {_static_diff(res[0], c)}"
            )
    for name, get in (
        ("fibril.length", lambda c: c.fibril.length),
        ("loading.duration", lambda c: c.loading.duration),
        ("solver.output_interval", lambda c: c.solver.output_interval),
    ):
        vals = {float(get(c)) for c in res}
        if len(vals) > 1:
            raise ValueError(
                f"stack_configs: every config of a batch needs the same {name}; got {sorted(vals)}"
            )
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *res)


def _static_diff(a, b) -> str:
    """The first static field (dotted path) in which two configs differ."""
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, eqx.Module):
            if jax.tree.structure(va) != jax.tree.structure(vb):
                inner = _static_diff(va, vb)
                return f"{f.name}.{inner}" if inner else f.name
        elif f.metadata.get("static", False) and va != vb:
            return f"{f.name} ({va!r} vs {vb!r})"
    return ""


def simulate_batch(
    configs,
    keys=None,
    *,
    chunk_size: int = 2000,
    progress: bool = False,
    throw: bool = True,
) -> SimulationResult:
    """Runs of different configs (and keys) as one vmapped batch: a parameter sweep.

    `configs`: a list of ChainConfig (see `stack_configs` for what may differ), `keys`:
    one PRNG key per config (default: PRNGKey(0) for all). Results gain a leading axis in
    the order of `configs`; each run's numbers are those of `simulate(config, key)`.
    """
    require_x64()
    batch = stack_configs(configs)
    n = jax.tree.leaves(batch)[0].shape[0]
    keys = jnp.stack([jax.random.PRNGKey(0)] * n) if keys is None else jnp.asarray(keys)
    if keys.shape[0] != n:
        raise ValueError(f"simulate_batch: {n} configs but {keys.shape[0]} keys")
    tables, state = jax.jit(jax.vmap(lambda k, c: _setup(k, c)))(keys, batch)
    qs_chunk = jax.jit(jax.vmap(lambda s, t, c: run_chunk(s, t, c, chunk_size)))
    dyn_chunk = jax.jit(jax.vmap(lambda s, t, c: dynamic.run_chunk(s, t, c, chunk_size)))
    init = jax.jit(jax.vmap(_dyn_init))
    state, dyn = _run(
        state,
        tables,
        batch,
        lambda s, t: qs_chunk(s, t, batch),
        lambda s, t: dyn_chunk(s, t, batch),
        progress,
        lambda s, t: init(s, t, batch),
    )
    res = _to_result(state, batch, dyn)
    if throw:
        _raise_on_failure(res, state, dyn)
    return res
