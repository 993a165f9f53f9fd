"""This host's cores and JAX's persistent compilation cache: what a run, a worker and an
entry point set up before XLA starts."""

from __future__ import annotations

import os
import pathlib


def default_cache_dir() -> pathlib.Path:
    """Where compiled programs are kept: $SBHL_CACHE_DIR, else ~/.cache/sbhl-jax/xla."""
    env = os.environ.get("SBHL_CACHE_DIR")
    return pathlib.Path(env) if env else pathlib.Path.home() / ".cache" / "sbhl-jax" / "xla"


def enable_compilation_cache(path=None) -> pathlib.Path | None:
    """Turn on JAX's persistent compilation cache (for entry points and workers; the library
    never sets it at import). `SBHL_CACHE_DIR=off` disables it. Returns the folder used."""
    import jax

    if os.environ.get("SBHL_CACHE_DIR", "").lower() == "off":
        return None
    folder = pathlib.Path(path) if path is not None else default_cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # a read-only home: run without the cache rather than fail
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # the chain programs take seconds to compile; tiny helpers are not worth a file
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return folder


def pin_to_core(core: int) -> bool:
    """Pin this process, every thread it has now and every thread it starts later, to one
    CPU core. Called before JAX first computes, it makes XLA's CPU thread pool one thread
    (JAX sizes the pool from the affinity mask). Returns False where affinity cannot be set
    (not Linux, or the core is not this process's to use)."""
    if not hasattr(os, "sched_setaffinity"):
        return False
    try:
        os.sched_setaffinity(0, {core})
        for tid in os.listdir("/proc/self/task"):  # threads Python or a library already started
            os.sched_setaffinity(int(tid), {core})
    except (OSError, ValueError):
        return False
    return True


def usable_cores() -> list:
    """The cores this process may run on (all of them where affinity is not known)."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))
