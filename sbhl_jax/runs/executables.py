"""Compiled programs kept on disk and loaded without tracing: the run's start-up.

JAX's persistent compilation cache (`host.enable_compilation_cache`) saves a program's
compile, but a new process still traces and lowers the program to find its cache key:
for the paper case about 0.5 s for the setup and 1 s for each column level's program
(most of a warm start beside the import). A `Program` keeps, beside that cache, each
executable it compiles (`jax.experimental.serialize_executable`) under a key made of what
the program depends on, computed without tracing:

- the function (its module and name) and the package's source (a hash of every `.py`
  file of `sbhl_jax`: an edited package never loads an older program);
- the arguments: their tree with its static fields (the config's static choices, the
  static arguments such as the column level) and every leaf's shape, dtype and weak type;
- JAX's configuration values (float64 on or off, ...), `XLA_FLAGS`, the versions of jax,
  jaxlib and equinox, the backend (platform, its version, the devices) and the CPU's
  instruction-set flags (a cache copied to another machine is compiled anew).

A key not in the store is compiled as before, through the persistent cache, and saved;
where that cache gave the executable (an edited or upgraded package whose programs did
not change), it is compiled once more by XLA to be saved: the first process after such a
change compiles as a new install does, and every later one loads.
The store is a folder `executables/` inside the library's cache folder, used when the
cache is the library's own (`_cache.enable_compilation_cache`, the default of every entry
point); with the cache off, or a cache the user configured for JAX, a `Program` compiles
in memory only, as `jax.jit` does. The store is used on the CPU backend with one local
device (an executable is bound to the devices it was compiled for; on an accelerator,
JAX's cache serves as before).
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import math
import os
import pathlib
import pickle
import platform
import threading
import time

import jax

from .. import _cache

#: the store's folder inside the compilation cache folder
STORE = "executables"


@functools.cache
def _source_hash() -> str:
    """sha256 of every .py file of the package (names and contents), once per process."""
    root = pathlib.Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


@functools.cache
def _machine() -> str:
    """Versions, backend and CPU flags: what a process of this install on this machine
    shares with every other."""
    import equinox
    import jaxlib

    backend = jax.extend.backend.get_backend()
    cpu_flags = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu_flags = next((line for line in f if line.startswith("flags")), "")
    except OSError:
        cpu_flags = platform.processor()
    devices = [(d.platform, d.device_kind) for d in jax.local_devices()]
    return repr(
        (
            jax.__version__,
            jaxlib.__version__,
            equinox.__version__,
            backend.platform,
            backend.platform_version,
            devices,
            cpu_flags,
        )
    )


def _environment() -> str:
    """What may change within a process: JAX's configuration (but for the cache's own
    settings) and XLA_FLAGS."""
    values = sorted((k, repr(v)) for k, v in jax.config.values.items() if "cache" not in k)
    return repr((values, os.environ.get("XLA_FLAGS", "")))


def store_folder() -> pathlib.Path | None:
    """The store's folder: `executables/` in the library's active cache, or None."""
    folder = _cache.active_folder()
    # CPU only: there a loaded executable is checked against the compiled one (tests);
    # on an accelerator its runtime's kernels may need an initialisation that only
    # lowering does (as LAPACK's on CPU, `_lapack_ready`), unverified
    if folder is None or jax.default_backend() != "cpu" or jax.local_device_count() != 1:
        return None
    return folder / STORE


class Program:
    """A jitted function whose executables are kept in memory and in the store, under
    `name` (unique among the package's programs).

    `program(*args, **kwargs)` runs the executable of the arguments' signature (loaded
    from the store, or compiled and saved); `program.compile(*args, **kwargs)` returns it
    (a `jax.stages.Compiled`, called without the static arguments). The numbers are those
    of the jitted function: an executable from the store is the one its compile gave.
    """

    def __init__(self, name: str, jitted, static_argnames=()):
        self.name = name  # unique among the programs: part of the key
        self.jitted = jitted
        self.static_argnames = tuple(static_argnames)
        fn = getattr(jitted, "__wrapped__", jitted)
        names = list(inspect.signature(fn).parameters)
        # a static argument is passed by keyword: its value is then part of the key
        self._first_static = min((names.index(n) for n in self.static_argnames), default=None)
        self._compiled = {}
        self._lock = threading.Lock()
        self.__doc__ = fn.__doc__

    def n_compiled(self) -> int:
        """How many signatures this process has an executable for."""
        return len(self._compiled)

    def _split(self, args, kwargs):
        if self._first_static is not None and len(args) > self._first_static:
            raise TypeError(f"{self.name}: pass {', '.join(self.static_argnames)} by keyword")
        static = tuple(sorted((k, v) for k, v in kwargs.items() if k in self.static_argnames))
        dynamic = {k: v for k, v in kwargs.items() if k not in self.static_argnames}
        return static, dynamic

    def compile(self, *args, **kwargs):
        return self._executable(args, kwargs)[0]

    def __call__(self, *args, **kwargs):
        compiled, dynamic = self._executable(args, kwargs)
        return compiled(*args, **dynamic)

    def _executable(self, args, kwargs):
        """(the executable of the arguments' signature, the non-static keyword arguments)."""
        static, dynamic = self._split(args, kwargs)
        leaves, tree = jax.tree.flatten((args, dynamic))
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            # inside a transformation
            return functools.partial(self.jitted, **dict(static)), dynamic
        avals = tuple(jax.typeof(x) for x in leaves)
        env = _environment()
        key = (tree, avals, static, env)
        compiled = self._compiled.get(key)
        if compiled is None:
            compiled = self._load_or_compile(args, kwargs, tree, avals, static, env)
            with self._lock:
                compiled = self._compiled.setdefault(key, compiled)
        return compiled, dynamic

    def _load_or_compile(self, args, kwargs, tree, avals, static, env):
        folder = store_folder()
        if folder is None:
            return self.jitted.lower(*args, **kwargs).compile()  # in memory only
        digest = hashlib.sha256(
            repr((self.name, _source_hash(), _machine(), env, repr(tree), avals, static)).encode()
        ).hexdigest()[:40]
        path = folder / f"{self.name}-{_source_hash()[:8]}-{digest}.bin"
        compiled = _load(path, tree)
        if compiled is None:
            _listen()
            _thread.jax_cache_hits = 0
            lowered = self.jitted.lower(*args, **kwargs)
            compiled = lowered.compile()
            if _thread.jax_cache_hits:  # JAX's cache gave it: compiled again, to be saved
                _thread.jax_cache_hits = 0
                compiled = _compiled_by_xla(lowered)
            if _thread.jax_cache_hits == 0:
                _save(path, compiled)
        return compiled


# An executable that JAX's persistent cache gave (itself deserialised) serialises without
# its kernels, and loaded from such a file it fails at its first call: only executables
# XLA compiled in this process are saved. A program that JAX's cache holds and the store
# does not (the package edited or upgraded, its programs unchanged) is compiled once more,
# by XLA (`_compiled_by_xla`), and saved: without that every later process would trace,
# lower and read it from JAX's cache (0.2-0.5 s a program) instead of loading it.
_thread = threading.local()
_CACHE_HIT = "/jax/compilation_cache/cache_hits"

#: the option of that second compile: it changes nothing XLA compiles (a dump is written
#: only where XLA_FLAGS names a folder) but the key JAX's cache files it under, and
#: nothing is ever filed under that key (`_compiled_by_xla`), so XLA compiles it
FRESH = {"xla_enable_dumping": False}


def _compiled_by_xla(lowered):
    """`lowered` compiled by XLA, not read from JAX's cache: under a key of that cache of
    its own (`FRESH`) that this thread never writes (JAX's minimum compile time for an
    entry set to infinity, as a context: other threads keep the cache's settings)."""
    from jax._src import config as jax_config  # the setting as a thread's context

    with jax_config.persistent_cache_min_compile_time_secs(math.inf):
        return lowered.compile(compiler_options=FRESH)


@functools.cache
def _listen() -> None:
    """Count JAX's persistent-cache hits per thread (`_thread.jax_cache_hits`): an event
    is recorded in the thread that compiles."""

    def on_event(event, **kwargs):
        if event == _CACHE_HIT:
            _thread.jax_cache_hits = getattr(_thread, "jax_cache_hits", 0) + 1

    jax.monitoring.register_event_listener(on_event)


@functools.cache
def _lapack_ready() -> None:
    """Load JAX's LAPACK kernels, as lowering a program that calls one does (the Newton
    step's tridiagonal solve): an executable loaded without lowering calls them as they
    are, and before this they are null (a crash). `jax.export` does the same before it
    runs a deserialised program. Raises where JAX has no such function (a miss)."""
    from jax._src.lax import linalg

    linalg.initialize_lapack()


# A tree's structure is saved as the tree itself with 0 for every leaf, pickled as its
# objects are (a pickled PyTreeDef does not restore equinox's MISSING sentinel), and read
# back with `jax.tree.structure`.


def _load(path: pathlib.Path, in_tree):
    """The executable saved at `path` for arguments of structure `in_tree`, or None (absent,
    or unreadable: compiled anew)."""
    from jax.experimental.serialize_executable import deserialize_and_load

    try:
        _lapack_ready()
        payload, out_skeleton = pickle.loads(path.read_bytes())
        return deserialize_and_load(payload, in_tree, jax.tree.structure(out_skeleton))
    except Exception:  # a missing, truncated or foreign file is a miss, never an error
        return None


def _save(path: pathlib.Path, compiled) -> None:
    """Write `compiled` to `path` atomically (another process may be writing it too);
    a store that cannot be written is passed over."""
    from jax.experimental.serialize_executable import serialize

    try:
        payload, _, out_tree = serialize(compiled)
        skeleton = jax.tree.unflatten(out_tree, [0] * out_tree.num_leaves)
        data = pickle.dumps((payload, skeleton))
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except Exception:  # a full disk or an executable that cannot be serialised
        return
    _prune(path.parent)


#: files of another source (an edited or other version of the package) untouched this long
#: are removed: no process of this install can load them
STALE_DAYS = 7


@functools.cache
def _prune(folder: pathlib.Path) -> None:
    """Remove, once per process, the store's files of other package sources not written
    for `STALE_DAYS` (each edit of the package makes a new set of a few MB)."""
    current = _source_hash()[:8]
    cutoff = time.time() - STALE_DAYS * 86400
    for f in folder.iterdir():
        try:
            parts = f.name.split("-")
            stale = f.name.endswith(".tmp") or (len(parts) >= 3 and parts[-2] != current)
            if stale and f.stat().st_mtime < cutoff:
                f.unlink()
        except OSError:
            continue
