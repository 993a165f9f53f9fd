"""The compiled programs of a chain run, each built one way: a module-level jitted function,
wrapped in a `Program` (`executables.py`) where a single run calls it.

A program is compiled when first called, or ahead of time by `Program.compile`
(`compile_levels`, on a thread per core beside the run): one lowering of one function with
the config as an argument (no values baked in), so both paths give one executable, kept in
memory, in the store of executables and under one key of the persistent compilation cache
(`host.enable_compilation_cache`): a program compiled by either path is found by the
other, and by any later run of a config of the same static choices. For that the state a
phase starts from has the types of every later one (`strong_types`): a program compiled
from the first state is the program of every chunk.

Batches (`simulate_batch`, the vmapped ensemble) run the programs `batch_*`, vmapped but
for the dynamic chunk, which steps the runs one after another (`lax.map`), on one config
per run (stacked, `stack_configs`; an ensemble's one config broadcast).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools

import equinox as eqx
import jax
import jax.numpy as jnp

from ..chain import dynamic, quasistatic
from ..chain.layout import chain_tables, tables_config
from ..outcome import RESULTS
from . import host
from .executables import Program


def strong_types(state):
    """`state` with no weakly typed leaf (`jax.numpy` weak types).

    A chunk hands back strongly typed leaves (its loop carries them so), and a leaf made
    from a Python number is weakly typed: without this the first chunk of a phase would
    be a program of its own, compiled again for the second chunk, and a level compiled
    ahead from the first state would not be the one compiled from a later state."""
    return jax.tree.map(lambda x: jax.lax.convert_element_type(x, x.dtype), state)


#: XLA's options for the programs a run calls once (its setup, the dynamic phase's start):
#: LLVM at -O1 instead of XLA's default -O2. The setup's population sampling (vmapped
#: redraw loops of threefry hashes) compiles in a third of the CPU time at -O1 (2.2 s
#: instead of 4.5 s of wall time at paper scale), and the program runs in milliseconds;
#: the numbers are the same bit for bit (no fast-math either way: the level changes how
#: LLVM optimises the code, not what it computes). The step programs keep -O2: they are
#: the run's time.
ONCE = {"xla_backend_optimization_level": 1}


def first_state(key, config):
    """(tables, first quasistatic state) of the run of `config` drawn with `key`."""
    tables = chain_tables(key, config)
    return tables, strong_types(quasistatic.init_state(tables, config))


#: draw_tables(key, tables_config(config)): the bond tables, compiled once for every config
#: of the same fibril, population and slots (most of the setup's compile time is the draw).
draw_tables = Program("draw_tables", jax.jit(chain_tables, compiler_options=ONCE))

#: initial_state(tables, config): the first quasistatic state.
initial_state = Program(
    "initial_state",
    jax.jit(
        lambda tables, config: strong_types(quasistatic.init_state(tables, config)),
        compiler_options=ONCE,
    ),
)


def setup(key, config):
    """`first_state(key, config)` as two programs, the tables' draw shared by the configs
    that differ only in what the draw does not read (`tables_config`)."""
    tables = draw_tables(key, tables_config(config))
    return tables, initial_state(tables, config)


#: quasistatic_chunk(state, tables, config, n_trials=..., level=...): `quasistatic.run_chunk`.
#: `n_trials` is traced (one program for every chunk size), `level` static.
quasistatic_chunk = Program(
    "quasistatic_chunk",
    jax.jit(quasistatic.run_chunk, static_argnames=("level",)),
    static_argnames=("level",),
)

#: dynamic_chunk(state, tables, config, n_trials=...): `dynamic.run_chunk`
dynamic_chunk = Program("dynamic_chunk", jax.jit(dynamic.run_chunk))


def dynamic_first_state(state, tables, config):
    """The dynamic phase's start, for every run that switched (or all, in mode "dynamic");
    the others get t_end = t_switch, a phase of no steps."""
    dyn = dynamic.init_from_quasistatic(state, tables, config)
    if config.dynamic.mode == "dynamic":
        go = jnp.asarray(True)
    else:
        go = (
            (state.result == RESULTS.switched)
            | (state.result == RESULTS.qs_instability)
            | (state.result == RESULTS.runaway)
        )
    dyn = eqx.tree_at(lambda d: d.t_end, dyn, jnp.where(go, dyn.t_end, dyn.t_switch))
    return strong_types(dyn)


start_dynamic = Program("start_dynamic", jax.jit(dynamic_first_state, compiler_options=ONCE))

#: dynamic_running(dyn): which runs of a dynamic state (or batch) are still stepping
dynamic_running = Program("dynamic_running", jax.jit(lambda dyn: dynamic.running(dyn, None)))


@functools.partial(jax.jit, compiler_options=ONCE)
def batch_setup(keys, config):
    return jax.vmap(first_state)(keys, config)


@jax.jit
def batch_quasistatic_chunk(state, tables, config, n_trials):
    # every column (level None): the runs of a batch narrow at different steps
    return jax.vmap(lambda s, t, c: quasistatic.run_chunk(s, t, c, n_trials))(state, tables, config)


@jax.jit
def batch_dynamic_chunk(state, tables, config, n_trials):
    # one run after another (`lax.map`), not vmapped: a run's dynamic phase takes full
    # steps, held segments and equilibrium steps at times of its own, and a vmapped loop
    # takes every run through every branch that any run of the batch takes, a held step
    # then costing a full one and a segment's fit every run's
    return jax.lax.map(lambda a: dynamic.run_chunk(*a, n_trials), (state, tables, config))


@functools.partial(jax.jit, compiler_options=ONCE)
def batch_start_dynamic(state, tables, config):
    return jax.vmap(dynamic_first_state)(state, tables, config)


def batch_programs(config, n_trials):
    """(setup(keys), quasistatic chunk(state, tables), dynamic chunk(state, tables),
    start_dynamic(state, tables)) of a batch of stacked configs, one per run
    (`stack_configs`): the module-level `batch_*` programs, the config an argument."""
    return (
        lambda keys: batch_setup(keys, config),
        lambda s, t: batch_quasistatic_chunk(s, t, config, n_trials),
        lambda s, t: batch_dynamic_chunk(s, t, config, n_trials),
        lambda s, t: batch_start_dynamic(s, t, config),
    )


def compile_levels(state, tables, config, chunk_size, executor):
    """{level: future of its compiled chunk program} for the state's column level and
    every narrower one, compiled on `executor`'s threads, the state's own first.

    A run to full detachment passes through every level. The state's own level is built
    alone, so the first chunk starts as early as it can; the narrower ones are built after
    it, beside the run's first chunks instead of stalling it at each level change. (Two
    builds side by side are no faster: a compile with jaxlib 0.10 keeps 1.7 cores busy,
    MODEL.md, "Slot layout"; and tracing holds the interpreter: with a warm cache a level
    traced beside the first holds back the first chunk, by 1.4 s of a paper-scale run.)"""
    first = int(state.level)
    n_levels = len(quasistatic.column_levels(tables, config))

    def build(k):
        return quasistatic_chunk.compile(state, tables, config, n_trials=chunk_size, level=k)

    own = executor.submit(build, first)

    def after_own(k):
        own.result()  # the others wait: traced beside it, they would hold back the first chunk
        return build(k)

    return {first: own, **{k: executor.submit(after_own, k) for k in range(first + 1, n_levels)}}


@contextlib.contextmanager
def levels_compiling(state, tables, config, chunk_size, steps_left: bool = True):
    """A context giving {level: future of its program} (`compile_levels`) while a thread per
    core compiles them, or None where that does not pay: a one-core process (an ensemble
    worker compiles each level when it reaches it), a single level, or no quasistatic step
    left (`steps_left`: mode "dynamic", a finished checkpoint). Leaving it drops the
    compiles not yet started (an interrupted run does not wait for them)."""
    n_cores = len(host.usable_cores())
    levels = len(quasistatic.column_levels(tables, config)) - int(state.level)
    if n_cores < 2 or levels < 2 or not steps_left:
        yield None
        return
    pool = concurrent.futures.ThreadPoolExecutor(min(n_cores, levels), "sbhl-compile")
    try:
        yield compile_levels(state, tables, config, chunk_size, pool)
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def narrowing_chunk(tables, config, chunk_size, compiled=None):
    """chunk(state) for one run: a chunk at the state's column level (`quasistatic.run_chunk`),
    by that level's program in `compiled` {level: future of it} where one is there (waiting
    for its compile), else by `quasistatic_chunk`."""

    def chunk(state):
        level = int(state.level)
        if compiled is not None and level in compiled:
            return compiled[level].result()(state, tables, config, n_trials=chunk_size)
        return quasistatic_chunk(state, tables, config, n_trials=chunk_size, level=level)

    return chunk
