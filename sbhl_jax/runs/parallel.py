"""Chain runs across processes: one single-threaded worker per core, or a Dask cluster.

"Single-threaded" means pinned: JAX sizes XLA's CPU thread pool from the process's
CPU affinity, and XLA flags alone do not shrink it, so each worker is pinned to its
own core before it first computes (`pin_to_core`; Dask workers by `pin_dask_workers`).

On a CPU, XLA spreads one run over the cores poorly (the second of two cores
gives 1.17x) and a vmapped batch of adaptive runs is slower still (every seed
steps until the slowest ends, and both sides of every branch run for all).
Independent runs in separate single-threaded processes use every core fully.
The same code path runs on a Dask distributed cluster (the `dask` extra), given
the scheduler's address: `concurrent.futures` locally, `distributed.Client`
beyond one machine. Each worker compiles once; JAX's persistent compilation
cache (`enable_compilation_cache`) lets later workers and later `sbhl` calls
load the compiled program instead.

A run's numbers do not depend on which worker ran it: each calls
`simulate(config, key)` exactly as a sequential loop would. They can depend, at
about 1e-12 relative, on how many threads the process had (XLA splits some loops
across its threads): a one-thread worker and a two-thread process differ there.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import time

import numpy as np

from .host import (
    add_xla_flags,
    default_cache_dir,
    enable_compilation_cache,
    pin_to_core,
    usable_cores,
)
from .simulate import simulate

#: XLA flags of a worker process. They keep Eigen's own kernels on one thread, but they
#: do not size XLA's CPU thread pool (measured: a worker with only these flags used 1.8
#: cores); the pool is sized from the process's CPU affinity, so workers are also pinned.
#: (XLA_FLAGS holds flags only: a word without "--" makes XLA ignore every flag after it.)
WORKER_XLA_FLAGS = {"--xla_cpu_multi_thread_eigen": "false"}

_POOL: dict = {}  # (workers, cache dir) -> ProcessPoolExecutor, kept for later calls
_WORKER_READY = False  # this process has been set up as a worker (`_init_worker`)


def _init_worker(cache: bool = True, cores=None):
    # before the first computation initialises XLA's CPU backend in this process; once
    # per process (a Dask worker calls it for every run)
    global _WORKER_READY
    if _WORKER_READY:
        return
    _WORKER_READY = True
    if cores is not None:
        try:
            pin_to_core(cores.get(timeout=5))  # this worker's core, one per worker
        except Exception:  # noqa: BLE001 - an empty queue or a dead manager: run unpinned
            pass
    add_xla_flags(WORKER_XLA_FLAGS)
    import jax

    jax.config.update("jax_enable_x64", True)
    if cache:
        # XLA splits loops for the thread pool it compiles for, and the cache key does
        # not record the pool's size: a worker keeps its programs apart from those of
        # processes with another number of threads
        enable_compilation_cache(default_cache_dir() / f"threads-{len(usable_cores())}")


def _xla_started() -> bool:
    """Whether this process has created its XLA backends (and so sized their thread pool)."""
    import sys

    if "jax" not in sys.modules:
        return False
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def _pin_dask_worker(index: int) -> bool:
    # runs inside a Dask worker process: its index among its host's workers picks its core
    usable = usable_cores()
    if _xla_started() and len(usable) > 1:
        # its thread pool already has a thread per core: pinned now, they would share one
        # core (measured: 2.1x slower); such a worker is left as it is
        return False
    return pin_to_core(usable[index % len(usable)])


def pin_dask_workers(client) -> int:
    """Pin each single-threaded worker of a Dask cluster to its own core of its host (the
    workers of one host take its cores in address order). Workers with several threads are
    left alone: they are set up to run several tasks at once, and so are workers that
    computed with JAX before unpinned (their XLA thread pool is sized already; pinning
    them now would put all its threads on one core). Returns how many were pinned."""
    hosts: dict = {}
    for address, info in sorted(client.scheduler_info()["workers"].items()):
        if info.get("nthreads") == 1:
            hosts.setdefault(info.get("host"), []).append(address)
    pinned = 0
    for addresses in hosts.values():
        for i, address in enumerate(addresses):
            pinned += bool(client.run(_pin_dask_worker, i, workers=[address])[address])
    return pinned


def run_one(config, key, chunk_size: int = 2000, throw: bool = True, cache: bool = True):
    """One `simulate(config, key)` in this process, as numpy arrays (what a worker returns).
    With `throw`, a failed run raises here, and the pool or Dask re-raises it in the caller."""
    _init_worker(cache)
    import jax

    t0 = time.perf_counter()
    res = simulate(config, np.asarray(key), chunk_size=chunk_size, throw=throw)
    res = jax.tree.map(np.asarray, res)
    res.stats["wall_s"] = np.asarray(time.perf_counter() - t0)  # this run in this worker, s
    return res


#: what a script that starts workers at import needs (worker processes import the script)
GUARD_ADVICE = (
    "worker processes import the script that starts them, so a script that runs an "
    'ensemble in processes must do so under `if __name__ == "__main__":` '
    '(or pass parallel="sequential")'
)


def _check_not_bootstrapping() -> None:
    """Refuse to start workers from a process that is itself a worker still importing its
    parent's script: without the guard every worker would start workers of its own."""
    # multiprocessing marks a spawned child so while it imports the parent's main module
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        raise RuntimeError(f"simulate_ensemble was called while a worker started: {GUARD_ADVICE}")


def _local_pool(workers: int):
    _check_not_bootstrapping()
    key = (workers, os.environ.get("SBHL_CACHE_DIR"))
    pool = _POOL.get(key)
    if pool is None:
        # spawn, not fork: a forked child would inherit this process's XLA threads
        ctx = multiprocessing.get_context("spawn")
        # Each worker takes one core of this process's affinity mask (round robin when
        # there are more workers than cores). Unpinned, each worker's XLA starts a thread
        # per core, and two workers on two cores slowed each other 2.3x (measured).
        cores = ctx.Queue()
        usable = usable_cores()
        for i in range(workers):
            cores.put(usable[i % len(usable)])
        pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=workers, mp_context=ctx, initializer=_init_worker, initargs=(True, cores)
        )
        _POOL[key] = pool
    return pool


def shutdown_pools() -> None:
    """Stop the worker processes kept for later calls."""
    for pool in _POOL.values():
        pool.shutdown(cancel_futures=True)
    _POOL.clear()


def default_workers() -> int:
    """One worker per core this process may use."""
    return len(usable_cores())


def map_runs(config, keys, *, workers=None, scheduler=None, chunk_size=2000, throw=True) -> list:
    """`simulate(config, key)` for every key, in worker processes: a local pool of `workers`
    single-threaded processes, or the Dask cluster at `scheduler` (an address such as
    "tcp://10.0.0.5:8786", or a `distributed.Client`). Results in the order of `keys`."""
    keys = [np.asarray(k) for k in np.asarray(keys)]
    out = [None] * len(keys)
    runs = iter_runs(
        [(config, k) for k in keys],
        workers=workers,
        scheduler=scheduler,
        chunk_size=chunk_size,
        throw=throw,
    )
    for i, res in runs:
        out[i] = res
    return out


def iter_runs(runs, *, workers=None, scheduler=None, chunk_size=2000, throw=True):
    """`simulate(config, key)` for each (config, key) pair of `runs`, in worker processes
    (as `map_runs`), yielding (index, result) as each run finishes: a study can store
    every run the moment it is done, so that an interrupted study loses none of them."""
    runs = [(c, np.asarray(k)) for c, k in runs]
    if not runs:
        return
    if scheduler is not None:
        try:
            import distributed
        except ImportError as e:
            raise ImportError(
                "a Dask scheduler was given but Dask is not installed: "
                'pip install "sbhl-jax[dask]" (or dask[distributed])'
            ) from e
        client = (
            scheduler
            if isinstance(scheduler, distributed.Client)
            else distributed.Client(scheduler)
        )
        try:
            pin_dask_workers(client)
            # each worker uses its own machine's cache folder
            futures = client.map(
                run_one,
                [c for c, _ in runs],
                [k for _, k in runs],
                chunk_size=chunk_size,
                throw=throw,
                pure=False,
            )
            index = {f.key: i for i, f in enumerate(futures)}
            for f in distributed.as_completed(futures):
                yield index[f.key], f.result()
        finally:
            if client is not scheduler:
                client.close()
        return
    pool = _local_pool(workers or default_workers())
    futures = {pool.submit(run_one, c, k, chunk_size, throw): i for i, (c, k) in enumerate(runs)}
    try:
        for f in concurrent.futures.as_completed(futures):
            yield futures[f], f.result()
    except concurrent.futures.process.BrokenProcessPool as err:
        _POOL.pop((workers or default_workers(), os.environ.get("SBHL_CACHE_DIR")), None)
        raise RuntimeError(
            f"a worker process died before its run ended ({err}); if it died while starting, "
            f"the usual cause: {GUARD_ADVICE}"
        ) from err
    finally:
        for f in futures:
            f.cancel()  # a caller that stops early leaves no queued runs behind
