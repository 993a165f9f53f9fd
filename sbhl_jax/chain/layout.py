"""Where the chain's polymers sit in the bond tables (MODEL.md, "Slot layout").

Slot j·n + b is the j-th longest polymer of block b: polymers are laid out
column by column, so the attached ones gather in a prefix of whole columns
that a step can restrict its work to (the column levels).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..params import SolverParams
from ..polymer.kinetics import BondState, BondTables, make_tables
from ..polymer.population import Population
from .config import ChainConfig, sample_chain_population
from .fibril import (
    FibrilParams,
)


def event_block_size(n_blocks: int, largest: int = 32) -> int:
    """Slots per event block (the first level of the kinetics' event compaction): the
    largest divisor of `n_blocks` up to `largest`. Slots run column by column (slot
    j·n + b, `chain_tables`), so every prefix of whole columns is whole event blocks.
    Only the granularity of that first level depends on it."""
    return max(c for c in range(1, min(largest, n_blocks) + 1) if n_blocks % c == 0)


def _longest_first(pop: Population) -> Population:
    """Each block's polymers in decreasing contour length (padding last), stable."""
    key = jnp.where(pop.exists, -pop.contour_length, jnp.inf)
    order = jnp.argsort(key, axis=1, stable=True)

    def take(a):
        idx = order.reshape(order.shape + (1,) * (a.ndim - 2))
        return jnp.take_along_axis(a, idx, axis=1)

    return jax.tree.map(take, pop)


def chain_tables(key, config: ChainConfig) -> BondTables:
    """The chain's bond tables. Slot layout (MODEL.md, "Slot layout"): slot j·n + b is
    the j-th longest polymer of block b, so the polymers are laid out column by column
    and, as polymers detach roughly shortest first, the attached ones gather in a
    prefix of whole columns that the step program can restrict its work to."""
    k_pop, k_theta = jax.random.split(key)
    pop = _longest_first(sample_chain_population(k_pop, config))
    pop = jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), pop)  # [width, n, ...]
    return make_tables(
        pop,
        config.thresholds,
        k_theta if config.thresholds == "stochastic" else None,
        block_size=event_block_size(config.fibril.n_blocks),
        max_event_blocks=config.solver.max_event_blocks,
    )


def tables_config(config: ChainConfig) -> ChainConfig:
    """What `chain_tables` reads of `config` (a resolved one): its fibril, population,
    threshold mode, block width and event-row budget, every other field at its default.
    A program drawing the tables from it is shared by the configs that differ elsewhere
    (the solver's, the loading's, the dynamic phase's static choices)."""
    return ChainConfig(
        fibril=config.fibril,
        population=config.population,
        thresholds=config.thresholds,
        max_polymers_per_block=config.slots_per_block,
        solver=SolverParams(max_event_blocks=config.solver.max_event_blocks),
        output_rows=2,
    )


def columns(a, tables: BondTables, width: int | None = None):
    """[M, ...] slot values -> [w, n, ...]: the first w polymers (columns) of every block;
    w = the full width when `width` is None."""
    w_all, n = tables.shape
    w = w_all if width is None else width
    return a[: w * n].reshape((w, n) + a.shape[1:])


def active_slots(tables: BondTables, width: int | None = None) -> int:
    """Slots in the first `width` columns (all slots when None)."""
    w_all, n = tables.shape
    return (w_all if width is None else width) * n


def per_slot(per_block, tables: BondTables, width: int | None = None):
    """[n] per-block values -> [w·n] slot values of the first w columns."""
    w_all, n = tables.shape
    w = w_all if width is None else width
    return jnp.broadcast_to(per_block, (w, n)).reshape(-1)


def attached_per_block(bonds: BondState, tables: BondTables, width=None):
    """[n] int32: the attached polymers of each block (of the first `width` columns)."""
    return jnp.sum(columns(bonds.attached, tables, width), axis=0, dtype=jnp.int32)


def leading_detached(att_block):
    """int32: j+1 for the farthest block j with blocks 0..j all detached (0 if block 0
    holds), from each block's attached polymers `att_block` [n]: the crack tip's block."""
    return jnp.sum(jnp.cumprod((att_block == 0).astype(jnp.int32)), dtype=jnp.int32)


def crack_length(att_block, fibril: FibrilParams):
    """a·(j+1) (nm) for the farthest block j with blocks 0..j all detached; 0 if block 0
    holds (SPEC 5), from each block's attached polymers `att_block` [n]."""
    return fibril.block_length * leading_detached(att_block)
