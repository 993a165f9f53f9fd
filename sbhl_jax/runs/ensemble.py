"""Ensembles of chain runs, one per key: in worker processes, on a Dask cluster, one after
another, or as one vmapped batch; each run's numbers are those of `simulate(config, key)`."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .._validation import require_x64
from ..chain.config import ChainConfig
from .parallel import map_runs
from .result import SimulationResult
from .simulate import broadcast_config, check_config, run_batch, simulate

#: Below this many polymer slots a run takes about a second: worker processes (which
#: start and compile in seconds) would cost more than they save, so such an ensemble
#: on a CPU runs its seeds one after another in this process.
PROCESS_MIN_SLOTS = 20_000

PARALLEL_MODES = ("auto", "processes", "sequential", "vmap")


def _stack_results(results) -> SimulationResult:
    """One batched SimulationResult from per-run ones (numpy or JAX), on a leading axis.

    Runs whose output buffers differ in length (a dynamic phase adds rows) are padded
    by repeating their last row, as `result.to_result` pads a single run; statistics that
    only some runs have (the dynamic phase's) are 0 for the others.
    """
    results = [jax.tree.map(np.asarray, r) for r in results]
    rows = max(r.time.shape[0] for r in results)

    def pad_rows(a, n_rows):
        a = np.asarray(a)
        if a.ndim == 0 or a.shape[0] != n_rows or n_rows == rows:
            return a
        return np.concatenate([a, np.repeat(a[-1:], rows - n_rows, axis=0)])

    padded = []
    names = sorted(set().union(*(r.stats.keys() for r in results)))
    for r in results:
        n_rows = r.time.shape[0]
        fields = {
            f.name: getattr(r, f.name)
            for f in dataclasses.fields(r)
            if not f.metadata.get("static", False)
        }
        for name in (
            "time",
            "edge_displacement",
            "crack_length",
            "interface_force",
            "f_avg",
            "block_displacement",
            "spring_force",
            "polymer_force",
            "mode",
            "n_attached",
        ):
            fields[name] = pad_rows(fields[name], n_rows)
        fields["energy"] = {k: pad_rows(v, n_rows) for k, v in r.energy.items()}
        fields["stats"] = {k: np.asarray(r.stats.get(k, 0)) for k in names}
        padded.append(dataclasses.replace(r, **fields))
    stacked = jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs)), *padded)
    return stacked


def simulate_ensemble(
    config: ChainConfig | None = None,
    keys=None,
    *,
    chunk_size: int = 2000,
    progress: bool = False,
    throw: bool = True,
    shard: bool = True,
    parallel: str = "auto",
    workers: int | None = None,
    scheduler=None,
) -> SimulationResult:
    """A batch of runs, one per key (results gain a leading axis); each run's numbers are
    those of `simulate(config, key)`.

    `parallel`:
    - "processes": one single-threaded worker process per core (`workers` of them), or
      the workers of the Dask cluster at `scheduler` (an address or a `distributed.Client`);
    - "sequential": the seeds one after another in this process;
    - "vmap": one vmapped batch, sharded across local devices when there are several
      (what pays on accelerators, or for gradients through a whole ensemble);
    - "auto" (default): "processes" when a scheduler is given, or on a CPU for runs of at
      least `PROCESS_MIN_SLOTS` polymer slots; "vmap" on an accelerator; else "sequential".

    Args:
        config: The configuration of every run; None: `ChainConfig()`.
        keys: [runs, 2] PRNG keys, one per run.
        chunk_size: Trial steps per compiled chunk of the host loop.
        progress: Draw progress lines on stderr.
        throw: Raise when a run fails (a non-finite state, the trial-step limit, or
            a failed dynamic phase); False: the failure is only in `result` and
            `dynamic_result`.
        shard: "vmap": split the batch across the local devices where there are
            several and they divide it.
        parallel: "auto", "processes", "sequential" or "vmap".
        workers: Local worker processes for "processes"; None: one per usable core.
        scheduler: A Dask scheduler address or `distributed.Client` for "processes".

    Returns:
        The `SimulationResult`, every field with a leading axis of length runs
        (rows padded to the longest run where runs are stacked from separate results).

    Raises:
        TypeError: `config` is not a `ChainConfig`.
        ValueError: round(D·a) < 1 polymers per block, `parallel` is not one of the
            modes, `workers` is not a positive integer, or `keys` is not 2-D.
        FloatingPointError: with `throw`, a run became non-finite.
        RuntimeError: float64 is not enabled, or, with `throw`, a run reached the
            trial-step limit or its dynamic phase failed.
    """
    require_x64()
    config = ChainConfig() if config is None else config
    check_config(config)
    if parallel not in PARALLEL_MODES:
        raise ValueError(
            f"simulate_ensemble: parallel must be one of {PARALLEL_MODES}, got {parallel!r}"
        )
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ValueError(f"simulate_ensemble: workers must be a positive integer, got {workers!r}")
    config = config.resolved()
    keys = jnp.asarray(keys)
    if keys.ndim != 2:
        raise ValueError(
            f"simulate_ensemble: keys must be a [runs, 2] array of PRNG keys, got shape {keys.shape}"
        )
    if parallel == "auto":
        n_slots = config.fibril.n_blocks * config.slots_per_block
        if scheduler is not None:
            parallel = "processes"
        elif jax.default_backend() != "cpu":
            parallel = "vmap"
        elif n_slots >= PROCESS_MIN_SLOTS and keys.shape[0] > 1 and (workers or 2) > 1:
            parallel = "processes"
        else:
            parallel = "sequential"
    if parallel == "processes":
        # each worker's `simulate` raises on failure, with its own message
        return _stack_results(
            map_runs(
                config,
                keys,
                workers=workers,
                scheduler=scheduler,
                chunk_size=chunk_size,
                throw=throw,
            )
        )
    if parallel == "sequential":
        runs = [
            simulate(config, k, chunk_size=chunk_size, progress=progress, throw=throw) for k in keys
        ]
        return _stack_results(runs)
    return run_batch(
        keys,
        broadcast_config(config, keys.shape[0]),
        chunk_size=chunk_size,
        progress=progress,
        throw=throw,
        shard=shard,
    )
