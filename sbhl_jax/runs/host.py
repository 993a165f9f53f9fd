"""This host's cores and JAX's persistent compilation cache: what a run, a worker and an
entry point set up before XLA starts."""

from __future__ import annotations

import os

# where compiled programs are kept, and turning the cache on (the base module `_cache`,
# whose default every public entry point applies)
from .._cache import default_cache_dir, enable_compilation_cache  # noqa: F401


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


def add_xla_flags(flags: dict) -> str:
    """Add `flags` ({"--xla_name": "value"}) to $XLA_FLAGS, each unless the variable names it
    already (a flag the user set is kept). Acts only before XLA starts in this process, and
    on the subprocesses it starts later. Returns the new $XLA_FLAGS."""
    current = os.environ.get("XLA_FLAGS", "")
    added = [f"{name}={value}" for name, value in flags.items() if name not in current]
    os.environ["XLA_FLAGS"] = " ".join([current, *added]).strip()
    return os.environ["XLA_FLAGS"]
