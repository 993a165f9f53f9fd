"""Equilibrium of the fibril chain on its polymer layer (paper 2.1, 2.3, A2; SPEC 5-6).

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

from ..polymer.kinetics import BondState, BondTables, moving_boundary
from ..polymer.wlc import wlc_energy, wlc_force, wlc_force_tangent
from .config import ChainConfig
from .fibril import (
    FibrilParams,
    SpringHistory,
    dissipated_energy,
    spring_stress,
    spring_tangent,
    stored_energy,
)
from .layout import columns


def polymer_force_tangent(u, bonds: BondState, tables: BondTables, params, width=None):
    """Force (pN) and tangent (pN/nm) of the polymers of the first `width` columns,
    [w, n], at block displacements u [n]."""
    la = columns(bonds.available_length, tables, width)
    att = columns(bonds.attached, tables, width)
    f, k = wlc_force_tangent(u[None, :], la, params)
    return jnp.where(att, f, 0.0), jnp.where(att, k, 0.0)


def block_polymer_force(u, bonds: BondState, tables: BondTables, params, width=None):
    """F_p,i (pN) and dF_p,i/du_i (pN/nm) of every block at displacements u [n]."""
    f, k = polymer_force_tangent(u, bonds, tables, params, width)
    return jnp.sum(f, axis=0), jnp.sum(k, axis=0)


def block_polymer_energy(u, bonds: BondState, tables: BondTables, params, width=None, axis=None):
    """The polymers' stored energy (pN·nm) at displacements u [n]: in all (`axis` None) or
    each block's [n] (`axis` 0)."""
    la = columns(bonds.available_length, tables, width)
    att = columns(bonds.attached, tables, width)
    return jnp.sum(jnp.where(att, wlc_energy(u[None, :], la, params), 0.0), axis=axis)


def strains(u, fibril: FibrilParams):
    return (u[:-1] - u[1:]) / fibril.block_length


def spring_forces(u, history: SpringHistory, fibril: FibrilParams):
    """s_j = A σ(ε_j) (pN), j = 0..n-2."""
    return fibril.area * spring_stress(strains(u, fibril), history, fibril)


def spring_stiffness(u, history, fibril):
    """ds_j/du_j = A σ'(ε_j)/a (pN/nm)."""
    return fibril.area * spring_tangent(strains(u, fibril), history, fibril) / fibril.block_length


def evaluate(u, history, bonds, tables, config: ChainConfig, width=None, stiffness=False):
    """Residual R_i (i = 1..n-1), its force scale, the tridiagonal tangent, and the
    force [w, n] of every polymer of the first `width` columns (for the kinetics of the
    step; all polymers past them must be detached), in one pass; `stiffness` (static):
    and each polymer's tangent [w, n] (pN/nm) too."""
    f_poly, k_poly = polymer_force_tangent(u, bonds, tables, config.polymer, width)
    r, scale, tangent = assemble(
        u, history, jnp.sum(f_poly, axis=0), jnp.sum(k_poly, axis=0), config.fibril
    )
    if stiffness:
        return r, scale, tangent, f_poly, k_poly
    return r, scale, tangent, f_poly


def assemble(u, history, f, f_k, fibril: FibrilParams):
    """Residual R_i (i = 1..n-1), its force scale and the tridiagonal tangent, from the
    springs at u [n] and each block's polymer force f [n] (pN) and its derivative f_k [n]
    (pN/nm), however they were found (every polymer evaluated, or a fit: `held`)."""
    s = spring_forces(u, history, fibril)
    s_k = spring_stiffness(u, history, fibril)
    zero = jnp.zeros((1,), s.dtype)
    s_ext = jnp.concatenate([s, zero])
    r = s_ext[:-1] - s_ext[1:] - f[1:]
    scale = jnp.maximum(jnp.maximum(jnp.max(jnp.abs(s)), jnp.max(jnp.abs(f))), 1.0)
    k_ext = jnp.concatenate([s_k, zero])  # K_{n-1} = 0
    # a whisper of stiffness keeps the tangent regular when a broken spring
    # leaves blocks without any support; it never enters the residual
    diag = -k_ext[:-1] - k_ext[1:] - f_k[1:] - 1e-12 * fibril.stiffness
    lower = jnp.concatenate([zero, s_k[1:]])  # dR_i/du_{i-1}
    upper = jnp.concatenate([s_k[1:], zero])  # dR_i/du_{i+1}
    return r, scale, (lower, diag, upper)


def residual(u, history, bonds, tables, config: ChainConfig, width=None):
    """R_i for the free blocks i = 1..n-1 (pN), and the force scale it is judged against."""
    r, scale, _, _ = evaluate(u, history, bonds, tables, config, width)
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
    u_guess, history, bonds, tables, config: ChainConfig, width=None, implicit=False
) -> Equilibrium:
    """Solve R(u) = 0 for u_1..u_{n-1} with u_0 = u_guess[0] (Newton, tridiagonal tangent).

    Each iteration evaluates residual and tangent once; the last evaluation's polymer
    forces and tangent come back with the answer (the step's kinetics and energy use them).
    `width`: only the first `width` columns of polymers are evaluated (the caller
    guarantees that every polymer past them is detached). `implicit` (static): give u the
    derivative of the implicit function theorem, du = -J⁻¹ ∂R, whatever the iterations
    did (a solve that converged in no iteration would otherwise pass on its guess's);
    the value is unchanged bit for bit.
    """
    if implicit:
        return _implicit_equilibrium(u_guess, history, bonds, tables, config, width)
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
        r, scale, tangent, f_poly = evaluate(u, history, bonds, tables, config, width)
        return u, r, scale, tangent, f_poly, it + 1

    init = evaluate(u_guess, history, bonds, tables, config, width)
    u, r, scale, tangent, f_poly, it = jax.lax.while_loop(
        cond, body, (u_guess, *init, jnp.asarray(0))
    )
    finite = jnp.isfinite(u) & jnp.concatenate([jnp.ones((1,), bool), jnp.isfinite(r)])
    converged = (err_of(r, scale) <= sol.newton_rtol) & jnp.all(finite)
    return Equilibrium(u, converged, it, finite, f_poly, tangent)


def _implicit_equilibrium(u_guess, history, bonds, tables, config: ChainConfig, width=None):
    """`newton_equilibrium`'s answer, its values bit for bit, with the derivatives of the
    implicit function theorem: du = -J⁻¹ ∂R, and the polymer forces' by the chain rule.

    The iterations carry no tangent (a solve that converged in no iteration would pass on
    its guess's, and each carried iteration costs a pass over every polymer per tangent);
    one evaluation at the answer gives ∂R (the parameters', the bonds' and the history's
    part) and the polymer forces' partial derivatives, and a correction of value exactly
    zero (`moving_boundary`) gives u the tangent -J⁻¹ ∂R and the forces k du."""
    sg = jax.lax.stop_gradient
    eq = newton_equilibrium(*jax.tree.map(sg, (u_guess, history, bonds, tables, config)), width)
    # eq was solved from stopped inputs: its values carry no tangent
    u = eq.u.at[0].set(u_guess[0])  # the edge's tangent (v_0 t) is the loading's
    r, _, _, f_poly, k_poly = evaluate(u, history, bonds, tables, config, width, stiffness=True)
    delta = jax.lax.linalg.tridiagonal_solve(*eq.tangent, -r[:, None])[:, 0]
    du = jnp.concatenate([jnp.zeros((1,), u.dtype), moving_boundary(delta)])
    force = eq.polymer_force + moving_boundary(f_poly) + moving_boundary(sg(k_poly) * du)
    return dataclasses.replace(eq, u=u + du, polymer_force=force)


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
    stored_polymers=None,
):
    """The energy account (`Energy`, pN·nm) at u [n]; `stored_polymers`, if given, is
    the polymers' stored energy already known to the caller (a held segment's), else it
    is summed over every polymer here."""
    fib = config.fibril
    volume = fib.area * fib.block_length
    eps = strains(u, fib)
    if stored_polymers is None:
        stored_polymers = block_polymer_energy(u, bonds, tables, config.polymer, width)
    return Energy(
        external_work=external_work,
        stored_springs=volume * jnp.sum(stored_energy(eps, history, fib)),
        stored_polymers=stored_polymers,
        kinetic=jnp.asarray(kinetic, u.dtype),
        dissipated_polymers=dissipated_polymers,
        dissipated_fibril=volume * jnp.sum(dissipated_energy(history, fib)),
        dissipated_relaxation=jnp.asarray(dissipated_relaxation, u.dtype),
    )


def reaction_force(u, history, bonds, tables, config: ChainConfig, width=None):
    """R = s_0 + F_p,0 (pN): what holds the edge block where the loading puts it."""
    s = spring_forces(u[:2], jax.tree.map(lambda a: a[:1], history), config.fibril)
    la = columns(bonds.available_length, tables, width)[:, 0]
    att = columns(bonds.attached, tables, width)[:, 0]
    f0 = jnp.sum(jnp.where(att, wlc_force(u[0], la, config.polymer), 0.0))
    return s[0] + f0
