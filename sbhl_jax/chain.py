"""The fibril chain on its polymer layer (paper 2.1, 2.3, A2; SPEC 5-6).

n blocks of length a = L_f/n joined by n - 1 nonlinear springs (`fibril.py`).
Block 0 is the edge block, moved at u_0 = v_0 t; block n - 1 is the free end.
Every block carries its own polymers, whose extension is the block's
displacement from the start. Quasistatic equilibrium of block i >= 1:

    R_i = s_{i-1} - s_i - F_p,i(u_i) = 0,   s_{n-1} = 0,

with s_j = A σ(ε_j), ε_j = (u_j - u_{j+1})/a (tension positive).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._validation import (
    check_choice,
    check_optional_int,
    check_positive,
    check_type,
    is_concrete,
    show,
)
from .fibril import (
    FibrilParams,
    SpringHistory,
    dissipated_energy,
    spring_stress,
    spring_tangent,
    stored_energy,
)
from .kinetics import BondState, BondTables, make_tables
from .params import THRESHOLD_MODES, DynamicParams, PolymerParams, PopulationParams, SolverParams
from .population import Population, sample_population
from .wlc import wlc_energy, wlc_force, wlc_force_tangent


class LoadingParams(eqx.Module):
    """Displacement control of the edge block (paper 2.3)."""

    speed: float = 1000.0  # v_0, nm/s (1 µm/s)
    duration: float = 0.3  # s; a run stops earlier once every polymer has detached

    def __check_init__(self):
        check_positive("LoadingParams", "speed", self.speed)
        check_positive("LoadingParams", "duration", self.duration)


class ChainConfig(eqx.Module):
    """Everything a chain run needs. Defaults: the paper's Fig. 6 case (SPEC 11)."""

    fibril: FibrilParams = eqx.field(default_factory=FibrilParams)
    population: PopulationParams = eqx.field(default_factory=PopulationParams)
    polymer: PolymerParams = eqx.field(default_factory=PolymerParams)
    loading: LoadingParams = eqx.field(default_factory=LoadingParams)
    # chain runs: tolerances where the crack metrics agree with 4x tighter ones to 0.3 %
    # (MODEL.md, step control); SolverParams' own defaults are the pulling experiments'
    solver: SolverParams = eqx.field(
        default_factory=lambda: SolverParams(
            dt_max=5e-4, event_tol=2e-3, release_tol=2e-3, integration_tol=2e-3
        )
    )
    dynamic: DynamicParams = eqx.field(default_factory=DynamicParams)
    thresholds: str = eqx.field(default="deterministic", static=True)
    max_polymers_per_block: int | None = eqx.field(default=None, static=True)  # padding for sweeps
    output_rows: int | None = eqx.field(default=None, static=True)  # fixed by resolved()

    def __check_init__(self):
        # a dict or a wrong object here would surface as an AttributeError inside JAX
        for name, cls in (
            ("fibril", FibrilParams),
            ("population", PopulationParams),
            ("polymer", PolymerParams),
            ("loading", LoadingParams),
            ("solver", SolverParams),
            ("dynamic", DynamicParams),
        ):
            check_type("ChainConfig", name, getattr(self, name), cls)
        check_choice("ChainConfig", "thresholds", self.thresholds, THRESHOLD_MODES)
        check_optional_int("ChainConfig", "max_polymers_per_block", self.max_polymers_per_block, 1)
        # two rows at least: the start and the end of the run
        check_optional_int("ChainConfig", "output_rows", self.output_rows, 2)
        if is_concrete(self.population.density) and self.max_polymers_per_block is not None:
            if self.polymers_per_block_exact() > self.max_polymers_per_block:
                raise ValueError(
                    f"ChainConfig.max_polymers_per_block ({show(self.max_polymers_per_block)}) is below "
                    f"round(D·a) = {self.polymers_per_block_exact()}"
                )

    def polymers_per_block_exact(self) -> int:
        """P = round(D·a) (needs a concrete density)."""
        return int(np.round(float(self.population.density) * float(self.fibril.block_length)))

    def resolved(self) -> ChainConfig:
        """This config with the static block width fixed (done before any jit)."""
        width = self.max_polymers_per_block
        if width is None:
            width = self.polymers_per_block_exact()
        rows = self.output_rows
        if rows is None:
            rows = int(float(self.loading.duration) / float(self.solver.output_interval) + 1e-9) + 2
        return dataclasses.replace(self, max_polymers_per_block=width, output_rows=rows)

    @property
    def slots_per_block(self) -> int:
        """Static width of each block's polymer array."""
        if self.max_polymers_per_block is not None:
            return self.max_polymers_per_block
        return self.polymers_per_block_exact()


def sample_chain_population(key, config: ChainConfig) -> Population:
    """Polymers of every block, shape [n_blocks, slots]; block i draws from fold_in(key, i)."""
    n = config.fibril.n_blocks
    width = config.slots_per_block
    p_real = jnp.round(config.population.density * config.fibril.block_length).astype(jnp.int32)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))
    nb = config.population.n_bonds
    return jax.vmap(
        lambda k: sample_population(
            k, p_real, nb, config.population, max_polymers=width, max_bonds=nb
        )
    )(keys)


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


def _columns(a, tables: BondTables, width: int | None = None):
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


def polymer_force_tangent(u, bonds: BondState, tables: BondTables, params, width=None):
    """Force (pN) and tangent (pN/nm) of the polymers of the first `width` columns,
    [w, n], at block displacements u [n]."""
    la = _columns(bonds.available_length, tables, width)
    att = _columns(bonds.attached, tables, width)
    f, k = wlc_force_tangent(u[None, :], la, params)
    return jnp.where(att, f, 0.0), jnp.where(att, k, 0.0)


def block_polymer_force(u, bonds: BondState, tables: BondTables, params, width=None):
    """F_p,i (pN) and dF_p,i/du_i (pN/nm) of every block at displacements u [n]."""
    f, k = polymer_force_tangent(u, bonds, tables, params, width)
    return jnp.sum(f, axis=0), jnp.sum(k, axis=0)


def block_polymer_energy(u, bonds: BondState, tables: BondTables, params, width=None):
    la = _columns(bonds.available_length, tables, width)
    att = _columns(bonds.attached, tables, width)
    return jnp.sum(jnp.where(att, wlc_energy(u[None, :], la, params), 0.0))


def attached_per_block(bonds: BondState, tables: BondTables, width=None):
    return jnp.sum(_columns(bonds.attached, tables, width), axis=0, dtype=jnp.int32)


def crack_length(bonds: BondState, tables: BondTables, fibril: FibrilParams, width=None):
    """a·(j+1) for the farthest block j with blocks 0..j all detached; 0 if block 0 holds (SPEC 5)."""
    detached = attached_per_block(bonds, tables, width) == 0
    leading = jnp.cumprod(detached.astype(jnp.int32))
    return fibril.block_length * jnp.sum(leading)


def strains(u, fibril: FibrilParams):
    return (u[:-1] - u[1:]) / fibril.block_length


def spring_forces(u, history: SpringHistory, fibril: FibrilParams):
    """s_j = A σ(ε_j) (pN), j = 0..n-2."""
    return fibril.area * spring_stress(strains(u, fibril), history, fibril)


def _spring_stiffness(u, history, fibril):
    """ds_j/du_j = A σ'(ε_j)/a (pN/nm)."""
    return fibril.area * spring_tangent(strains(u, fibril), history, fibril) / fibril.block_length


def _evaluate(u, history, bonds, tables, config: ChainConfig, width=None):
    """Residual R_i (i = 1..n-1), its force scale, the tridiagonal tangent, and the
    force [w, n] of every polymer of the first `width` columns (for the kinetics of the
    step; all polymers past them must be detached), in one pass."""
    fib = config.fibril
    s = spring_forces(u, history, fib)
    s_k = _spring_stiffness(u, history, fib)
    f_poly, k_poly = polymer_force_tangent(u, bonds, tables, config.polymer, width)
    f, f_k = jnp.sum(f_poly, axis=0), jnp.sum(k_poly, axis=0)
    zero = jnp.zeros((1,), s.dtype)
    s_ext = jnp.concatenate([s, zero])
    r = s_ext[:-1] - s_ext[1:] - f[1:]
    scale = jnp.maximum(jnp.maximum(jnp.max(jnp.abs(s)), jnp.max(jnp.abs(f))), 1.0)
    k_ext = jnp.concatenate([s_k, zero])  # K_{n-1} = 0
    # a whisper of stiffness keeps the tangent regular when a broken spring
    # leaves blocks without any support; it never enters the residual
    diag = -k_ext[:-1] - k_ext[1:] - f_k[1:] - 1e-12 * fib.stiffness
    lower = jnp.concatenate([zero, s_k[1:]])  # dR_i/du_{i-1}
    upper = jnp.concatenate([s_k[1:], zero])  # dR_i/du_{i+1}
    return r, scale, (lower, diag, upper), f_poly


def residual(u, history, bonds, tables, config: ChainConfig, width=None):
    """R_i for the free blocks i = 1..n-1 (pN), and the force scale it is judged against."""
    r, scale, _, _ = _evaluate(u, history, bonds, tables, config, width)
    return r, scale


class Equilibrium(eqx.Module):
    """What `newton_equilibrium` found."""

    u: jax.Array  # [n] nm
    converged: jax.Array  # bool
    iterations: jax.Array
    finite: jax.Array  # [n] bool: displacement and residual finite (block 0: the edge)
    polymer_force: jax.Array  # [w, n] pN, the force of every polymer of the evaluated columns at u
    tangent: tuple  # (lower, diag, upper) of dR/du at u, [n-1] each


def newton_equilibrium(
    u_guess, history, bonds, tables, config: ChainConfig, width=None
) -> Equilibrium:
    """Solve R(u) = 0 for u_1..u_{n-1} with u_0 = u_guess[0] (Newton, tridiagonal tangent).

    Each iteration evaluates residual and tangent once; the last evaluation's polymer
    forces and tangent come back with the answer (the step's kinetics and energy use them).
    `width`: only the first `width` columns of polymers are evaluated (the caller
    guarantees that every polymer past them is detached).
    """
    fib, sol = config.fibril, config.solver

    def err_of(r, scale):
        return jnp.max(jnp.abs(r)) / scale

    def cond(c):
        _, r, scale, _, _, it = c
        err = err_of(r, scale)
        return (err > sol.newton_rtol) & (it < sol.newton_max_iter) & jnp.isfinite(err)

    def body(c):
        u, r, _, (lower, diag, upper), _, it = c
        delta = jax.lax.linalg.tridiagonal_solve(lower, diag, upper, -r[:, None])[:, 0]
        # trust region: no update moves a spring strain by more than a quarter
        # tooth, so Newton cannot leap across the softening branches of the law
        d_full = jnp.concatenate([jnp.zeros((1,), delta.dtype), delta])
        d_eps = jnp.max(jnp.abs(d_full[:-1] - d_full[1:])) / fib.block_length
        shrink = jnp.minimum(1.0, 0.25 * fib.tooth / jnp.maximum(d_eps, 1e-300))
        u = u.at[1:].add(shrink * delta)
        r, scale, tangent, f_poly = _evaluate(u, history, bonds, tables, config, width)
        return u, r, scale, tangent, f_poly, it + 1

    init = _evaluate(u_guess, history, bonds, tables, config, width)
    u, r, scale, tangent, f_poly, it = jax.lax.while_loop(
        cond, body, (u_guess, *init, jnp.asarray(0))
    )
    finite = jnp.isfinite(u) & jnp.concatenate([jnp.ones((1,), bool), jnp.isfinite(r)])
    converged = (err_of(r, scale) <= sol.newton_rtol) & jnp.all(finite)
    return Equilibrium(u, converged, it, finite, f_poly, tangent)


class Energy(eqx.Module):
    """Energy account (pN·nm), SPEC 6."""

    external_work: jax.Array
    stored_springs: jax.Array
    stored_polymers: jax.Array
    kinetic: jax.Array
    dissipated_polymers: jax.Array
    dissipated_fibril: jax.Array
    # the chain's elastic energy given up as it settles into equilibrium after a step's
    # ruptures (quasistatic steps; the dynamic phase carries it as kinetic energy instead)
    dissipated_relaxation: jax.Array

    @property
    def stored(self):
        return self.stored_springs + self.stored_polymers + self.kinetic

    @property
    def dissipated(self):
        return self.dissipated_polymers + self.dissipated_fibril + self.dissipated_relaxation

    @property
    def balance_error(self):
        """W - (stored + dissipated): the time-discretisation error."""
        return self.external_work - self.stored - self.dissipated


def energy_account(
    u,
    history,
    bonds,
    tables,
    config: ChainConfig,
    external_work,
    dissipated_polymers,
    kinetic=0.0,
    dissipated_relaxation=0.0,
    width=None,
):
    fib = config.fibril
    volume = fib.area * fib.block_length
    eps = strains(u, fib)
    return Energy(
        external_work=external_work,
        stored_springs=volume * jnp.sum(stored_energy(eps, history, fib)),
        stored_polymers=block_polymer_energy(u, bonds, tables, config.polymer, width),
        kinetic=jnp.asarray(kinetic, u.dtype),
        dissipated_polymers=dissipated_polymers,
        dissipated_fibril=volume * jnp.sum(dissipated_energy(history, fib)),
        dissipated_relaxation=jnp.asarray(dissipated_relaxation, u.dtype),
    )


def reaction_force(u, history, bonds, tables, config: ChainConfig, width=None):
    """R = s_0 + F_p,0 (pN): what holds the edge block where the loading puts it."""
    s = spring_forces(u[:2], jax.tree.map(lambda a: a[:1], history), config.fibril)
    la = _columns(bonds.available_length, tables, width)[:, 0]
    att = _columns(bonds.attached, tables, width)[:, 0]
    f0 = jnp.sum(jnp.where(att, wlc_force(u[0], la, config.polymer), 0.0))
    return s[0] + f0
