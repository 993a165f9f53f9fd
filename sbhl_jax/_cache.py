"""JAX's persistent compilation cache: where sbhl-jax keeps compiled programs, and the
default that every public entry point applies once before it compiles.

A chain program takes 5-20 s to compile; with the cache a new process loads it in well
under a second. The library turns the cache on at the first call of an entry point
(`use_default_cache`), in `default_cache_dir()`, unless `SBHL_CACHE_DIR=off` or a cache
is configured already (`jax_compilation_cache_dir` set through `jax.config` or
`JAX_COMPILATION_CACHE_DIR`): a cache the user configured is never touched.
"""

from __future__ import annotations

import os
import pathlib

_default_checked = False
_active: pathlib.Path | None = None  # the folder enable_compilation_cache turned on


def default_cache_dir() -> pathlib.Path:
    """Where compiled programs are kept: $SBHL_CACHE_DIR, else ~/.cache/sbhl-jax/xla."""
    env = os.environ.get("SBHL_CACHE_DIR")
    return pathlib.Path(env) if env else pathlib.Path.home() / ".cache" / "sbhl-jax" / "xla"


def cache_off() -> bool:
    """True when the user switched the cache off (`SBHL_CACHE_DIR=off`)."""
    return os.environ.get("SBHL_CACHE_DIR", "").lower() == "off"


def enable_compilation_cache(path=None) -> pathlib.Path | None:
    """Turn on JAX's persistent compilation cache in `path` (None: `default_cache_dir()`),
    for programs that take over 0.1 s to compile. `SBHL_CACHE_DIR=off` disables it.
    Returns the folder used (None: off, or a folder that cannot be made)."""
    import jax

    if cache_off():
        return None
    folder = pathlib.Path(path) if path is not None else default_cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # a read-only home: run without the cache rather than fail
    global _active
    jax.config.update("jax_compilation_cache_dir", str(folder))
    _active = folder
    # the chain programs take seconds to compile, the run's first state and its result
    # 0.2-0.3 s each (loaded from the cache, about 0.01 s); below 0.1 s a file does not pay
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)
    return folder


def active_folder() -> pathlib.Path | None:
    """The folder `enable_compilation_cache` turned on, while it is JAX's cache (None: the
    cache is off, or one the user configured is in use)."""
    import jax

    if _active is None or jax.config.jax_compilation_cache_dir != str(_active):
        return None
    return _active


def use_default_cache() -> pathlib.Path | None:
    """The library's default, applied once per process: the cache in `default_cache_dir()`
    unless it is switched off or one is configured already (then nothing changes).
    Returns the folder it turned on, or None."""
    global _default_checked
    if _default_checked:
        return None
    _default_checked = True
    import jax

    if cache_off() or jax.config.jax_compilation_cache_dir:
        return None
    return enable_compilation_cache()
