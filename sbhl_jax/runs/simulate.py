"""Entry points of chain runs: `simulate` (one run) and `simulate_batch` (a vmapped batch
of configs); `run_batch` is the vmapped pipeline that `simulate_batch` and the in-process
vmapped ensemble (`runs.ensemble`) share.

Every run goes through one host loop (`driver.run_chain`: the quasistatic phase, then the
dynamic one where it is wanted) over the programs of `programs.py`; its states become a
`SimulationResult` (`result.to_result`).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validation import require_x64
from ..chain.config import ChainConfig
from . import programs
from .checkpoint import open_checkpoint
from .driver import chain_phases, quasistatic_done, run_chain
from .result import SimulationResult as SimulationResult
from .result import assemble_result, raise_on_failure


def check_config(config: ChainConfig):
    """Refuse what is not a ChainConfig, or one whose blocks carry no polymer."""
    if not isinstance(config, ChainConfig):
        raise TypeError(f"simulate needs a ChainConfig, got {type(config).__name__}")
    if config.slots_per_block < 1:
        raise ValueError(
            f"ChainConfig: round(D·a) = {config.slots_per_block} polymers per block; "
            "raise population.density or the block length"
        )


def finish(state, config, dyn, throw: bool) -> SimulationResult:
    """The result of a run's last states, raising for a failed run where `throw`."""
    res = assemble_result(state, config, dyn)
    if throw:
        raise_on_failure(res, state, dyn, config)
    return res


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
    from it, with results identical to an uninterrupted run (`checkpoint.py`).

    Args:
        config: The run's configuration; None: `ChainConfig()` (the paper's Fig. 6 case).
        key: JAX PRNG key of the polymers and thresholds; None: `PRNGKey(0)`.
        chunk_size: Trial steps per compiled chunk of the host loop.
        progress: Draw progress lines on stderr.
        throw: Raise when a run fails (a non-finite state, the trial-step limit, or
            a failed dynamic phase); False: the failure is only in `result` and
            `dynamic_result`.
        checkpoint: A folder path or a `Checkpoint`; None: no checkpoint.

    Returns:
        The `SimulationResult` of the run.

    Raises:
        TypeError: `config` is not a `ChainConfig`.
        ValueError: round(D·a) < 1 polymers per block.
        CheckpointMismatch: the checkpoint folder holds another run's checkpoint
            (a `ValueError`).
        FloatingPointError: with `throw`, a run became non-finite.
        RuntimeError: float64 is not enabled, or, with `throw`, a run reached the
            trial-step limit or its dynamic phase failed.
    """
    require_x64()
    config = ChainConfig() if config is None else config
    check_config(config)
    config = config.resolved()
    key = jax.random.PRNGKey(0) if key is None else key
    ckpt = None if checkpoint is None else open_checkpoint(checkpoint, config, key)
    tables, state = programs.setup(key, config)
    if ckpt is not None:
        state = ckpt.restore("quasistatic", state)
    steps_left = config.dynamic.mode != "dynamic" and not quasistatic_done(state, config)
    with programs.levels_compiling(state, tables, config, chunk_size, steps_left) as compiled:
        phases = chain_phases(
            config,
            programs.narrowing_chunk(tables, config, chunk_size, compiled),
            lambda s: programs.dynamic_chunk(s, tables, config, n_trials=chunk_size),
            lambda s: programs.start_dynamic(s, tables, config),
            checkpoint=ckpt,
        )
        state, dyn = run_chain(phases, state, progress)
    return finish(state, config, dyn, throw)


def run_batch(
    keys, config, *, chunk_size=2000, progress=False, throw=True, shard=False
) -> SimulationResult:
    """A vmapped batch of runs, one per key, of stacked configs, one per key
    (`stack_configs`; an ensemble's one config broadcast, `broadcast_config`); results
    gain a leading axis. `shard`: split the batch across the local devices where there
    are several and they divide it."""
    setup, qs_chunk, dyn_chunk, start_dynamic = programs.batch_programs(config, chunk_size)
    tables, state = setup(keys)
    devices = jax.local_devices()
    if shard and len(devices) > 1 and keys.shape[0] % len(devices) == 0:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        spec = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
        tables, state = jax.device_put((tables, state), spec)
    phases = chain_phases(
        config,
        lambda s: qs_chunk(s, tables),
        lambda s: dyn_chunk(s, tables),
        lambda s: start_dynamic(s, tables),
    )
    state, dyn = run_chain(phases, state, progress)
    return finish(state, config, dyn, throw)


def stack_configs(configs) -> ChainConfig:
    """One ChainConfig whose every leaf has a leading batch axis, from a list of configs.

    The configs may differ in any numeric parameter (density, mineralization, rates,
    speed, ...). They must agree on the static choices (n_blocks, n_bonds, thresholds,
    solver modes) and on the chain length and loading duration, which size the outputs.
    Every config is padded to the widest block (`max_polymers_per_block`) and the longest
    output buffer, so a sweep over D is one batch (SPEC 2).

    Args:
        configs: An iterable of `ChainConfig`.

    Returns:
        One resolved `ChainConfig` whose leaves are stacked along a leading axis of
        length len(configs).

    Raises:
        ValueError: `configs` is empty, a config has round(D·a) < 1 polymers per
            block, configs differ in a static choice, or they differ in
            `fibril.length`, `loading.duration` or `solver.output_interval`.
        TypeError: an item is not a `ChainConfig`.
    """
    configs = list(configs)
    if not configs:
        raise ValueError("stack_configs needs at least one ChainConfig")
    for i, c in enumerate(configs):
        if not isinstance(c, ChainConfig):
            raise TypeError(f"stack_configs: item {i} is a {type(c).__name__}, not a ChainConfig")
        check_config(c)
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
        elif (f.metadata.get("static", False) and va != vb) or ((va is None) != (vb is None)):
            # a field that is None (no leaf) in one config and a number in the other
            # changes the tree's structure as a static choice does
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

    Args:
        configs: An iterable of `ChainConfig` (see `stack_configs`).
        keys: [len(configs), 2] PRNG keys, one per config; None: `PRNGKey(0)` for all.
        chunk_size: Trial steps per compiled chunk of the host loop.
        progress: Draw progress lines on stderr.
        throw: Raise when a run fails (a non-finite state, the trial-step limit, or
            a failed dynamic phase); False: the failure is only in `result` and
            `dynamic_result`.

    Returns:
        The `SimulationResult`, every field with a leading axis of length len(configs).

    Raises:
        ValueError: the configs cannot be stacked (`stack_configs`), or the number of
            keys differs from the number of configs.
        TypeError: an item of `configs` is not a `ChainConfig`.
        FloatingPointError: with `throw`, a run became non-finite.
        RuntimeError: float64 is not enabled, or, with `throw`, a run reached the
            trial-step limit or its dynamic phase failed.
    """
    require_x64()
    batch = stack_configs(configs)
    n = jax.tree.leaves(batch)[0].shape[0]
    keys = jnp.stack([jax.random.PRNGKey(0)] * n) if keys is None else jnp.asarray(keys)
    if keys.shape[0] != n:
        raise ValueError(f"simulate_batch: {n} configs but {keys.shape[0]} keys")
    return run_batch(keys, batch, chunk_size=chunk_size, progress=progress, throw=throw)


def broadcast_config(config: ChainConfig, n: int) -> ChainConfig:
    """`config` (resolved) as the stacked config of `n` runs of it: every leaf with a
    leading axis of length n, so that an ensemble of one config runs the programs of
    `simulate_batch` (and gets its numbers bit for bit)."""
    return jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (n, *jnp.shape(x))), config)
