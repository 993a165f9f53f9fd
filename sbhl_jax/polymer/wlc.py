"""Worm-like chain force law of one polymer (paper Eq. 1; Bustamante et al. 1994).

F(x) = (kT/b) [1/4 (1 - z)^-2 - 1/4 + z],  z = x / La,
U(x) = (kT La/b) [1/4 (1/(1 - z) - 1) - z/4 + z^2/2],  F = dU/dx.

F is odd and U even in x. Past |z| = z_reg the force is continued by its
tangent (C^1) and the energy by the matching quadratic, so no solver ever meets
the pole at z = 1; `wlc_regularised` flags those evaluations for diagnostics.
All functions broadcast over their array arguments and are safe under `grad`
(the double-`where` trick keeps the masked branch finite).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..params import PolymerParams


def _odd(fn, x):
    """fn(x) for x >= 0 extended as an odd function, with one evaluation of fn.

    F(x) = s·fn(s·x) with s = ±1 held constant: differentiable at 0 (dF/dx = fn'(|x|),
    where sign() would give 0), and half the work of evaluating both branches.
    """
    s = jnp.where(x >= 0, 1.0, -1.0).astype(jnp.result_type(x, float))
    return s * fn(s * x)


def _even(fn, x):
    s = jnp.where(x >= 0, 1.0, -1.0).astype(jnp.result_type(x, float))
    return fn(s * x)


def _reduced(x, available_length, params: PolymerParams):
    """z = x/La (x >= 0 on the branch used), the regularisation switch, and a safe z."""
    z = x / available_length
    beyond = z > params.z_reg
    # double where: the pole branch only ever sees z <= z_reg
    z_safe = jnp.where(beyond, params.z_reg, z)
    return z, beyond, z_safe


def _force_reduced(z, params):
    """F·b/kT as a function of z < 1."""
    return 0.25 / (1.0 - z) ** 2 - 0.25 + z


def _tangent_reduced(z, params):
    """d(F·b/kT)/dz."""
    return 0.5 / (1.0 - z) ** 3 + 1.0


def _energy_reduced(z, params):
    """U·b/(kT La)."""
    return 0.25 * (1.0 / (1.0 - z) - 1.0) - 0.25 * z + 0.5 * z**2


def wlc_force(x, available_length, params: PolymerParams):
    """Polymer tension F (pN) at end-to-end extension x (nm), Eq. (1).

    Args:
        x: End-to-end extension (nm); any shape, broadcast against
            `available_length`. Negative extensions give the odd/even continuation.
        available_length: Available length La (nm) of the polymer: contour length
            minus the hidden loops not yet released; broadcasts against `x`.
        params: Polymer parameters; `kT`, `persistence_length` (b) and `z_reg` are read.

    Returns:
        The force F (pN), odd in `x`, of the broadcast shape of `x` and
        `available_length`; past |x|/La = `z_reg` the tangent continuation.
    """

    def f(x):
        z, beyond, z_safe = _reduced(x, available_length, params)
        zr = params.z_reg
        f_out = _force_reduced(zr, params) + _tangent_reduced(zr, params) * (z - zr)
        return jnp.where(beyond, f_out, _force_reduced(z_safe, params))

    return params.kT / params.persistence_length * _odd(f, x)


def wlc_tangent(x, available_length, params: PolymerParams):
    """Tangent stiffness dF/dx (pN/nm) of Eq. (1), even in x.

    Args:
        x: End-to-end extension (nm); any shape, broadcast against
            `available_length`. Negative extensions give the odd/even continuation.
        available_length: Available length La (nm) of the polymer: contour length
            minus the hidden loops not yet released; broadcasts against `x`.
        params: Polymer parameters; `kT`, `persistence_length` (b) and `z_reg` are read.

    Returns:
        The stiffness dF/dx (pN/nm), of the broadcast shape of `x` and
        `available_length`; constant past |x|/La = `z_reg`.
    """

    def k(x):
        _, beyond, z_safe = _reduced(x, available_length, params)
        k_out = _tangent_reduced(params.z_reg, params)
        return jnp.where(beyond, k_out, _tangent_reduced(z_safe, params))

    return params.kT / (params.persistence_length * available_length) * _even(k, x)


def wlc_energy(x, available_length, params: PolymerParams):
    """Stored entropic energy U (pN·nm) at extension x (nm); F = dU/dx.

    Args:
        x: End-to-end extension (nm); any shape, broadcast against
            `available_length`. Negative extensions give the odd/even continuation.
        available_length: Available length La (nm) of the polymer: contour length
            minus the hidden loops not yet released; broadcasts against `x`.
        params: Polymer parameters; `kT`, `persistence_length` (b) and `z_reg` are read.

    Returns:
        The energy U (pN·nm), even in `x`, of the broadcast shape of `x` and
        `available_length`; past |x|/La = `z_reg` the matching quadratic.
    """

    def u(x):
        z, beyond, z_safe = _reduced(x, available_length, params)
        zr = params.z_reg
        dz = z - zr
        u_out = (
            _energy_reduced(zr, params)
            + _force_reduced(zr, params) * dz
            + 0.5 * _tangent_reduced(zr, params) * dz**2
        )
        return jnp.where(beyond, u_out, _energy_reduced(z_safe, params))

    return params.kT * available_length / params.persistence_length * _even(u, x)


def wlc_force_tangent(x, available_length, params: PolymerParams):
    """(F, dF/dx) of Eq. (1) in one pass over (x, La): what Newton needs per polymer."""
    s = jnp.where(x >= 0, 1.0, -1.0).astype(jnp.result_type(x, float))
    z, beyond, z_safe = _reduced(s * x, available_length, params)
    zr = params.z_reg
    k_reg = _tangent_reduced(zr, params)
    f = jnp.where(
        beyond, _force_reduced(zr, params) + k_reg * (z - zr), _force_reduced(z_safe, params)
    )
    k = jnp.where(beyond, k_reg, _tangent_reduced(z_safe, params))
    scale = params.kT / params.persistence_length
    return scale * s * f, scale / available_length * k


def wlc_regularised(x, available_length, params: PolymerParams):
    """True where an evaluation at (x, La) lies on the tangent continuation.

    Args:
        x: End-to-end extension (nm); any shape, broadcast against
            `available_length`. Negative extensions give the odd/even continuation.
        available_length: Available length La (nm) of the polymer: contour length
            minus the hidden loops not yet released; broadcasts against `x`.
        params: Polymer parameters; `kT`, `persistence_length` (b) and `z_reg` are read.

    Returns:
        A bool array, of the broadcast shape of `x` and `available_length`:
        True where |x|/La > `params.z_reg`.
    """
    return jnp.abs(x) / available_length > params.z_reg


@jax.custom_jvp
def _extension_reduced(f_reduced, z_reg):
    """z with F·b/kT = f_reduced, by bisection on [0, z_reg] (64 halvings: 1e-19)."""
    f_reg = _force_reduced(z_reg, None)
    k_reg = _tangent_reduced(z_reg, None)

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        up = _force_reduced(mid, None) < f_reduced
        return jnp.where(up, mid, lo), jnp.where(up, hi, mid)

    lo = jnp.zeros_like(f_reduced)
    lo, hi = jax.lax.fori_loop(0, 64, body, (lo, jnp.full_like(lo, z_reg)))
    z_in = 0.5 * (lo + hi)
    z_out = z_reg + (f_reduced - f_reg) / k_reg
    return jnp.where(f_reduced > f_reg, z_out, z_in)


@_extension_reduced.defjvp
def _extension_reduced_jvp(primals, tangents):
    # implicit function theorem: dz = df / f'(z)
    f_reduced, z_reg = primals
    df, _ = tangents
    z = _extension_reduced(f_reduced, z_reg)
    z_safe = jnp.minimum(z, z_reg)
    slope = jnp.where(z > z_reg, _tangent_reduced(z_reg, None), _tangent_reduced(z_safe, None))
    return z, df / slope


def wlc_extension(force, available_length, params: PolymerParams):
    """Inverse of Eq. (1): the extension x (nm) at which the tension is `force` (pN).

    Odd in force; differentiable (implicitly) in force and available length.

    Args:
        force: Tension (pN); any shape, broadcast against `available_length`.
        available_length: Available length La (nm) of the polymer; broadcasts
            against `force`.
        params: Polymer parameters; `kT`, `persistence_length` (b) and `z_reg` are read.

    Returns:
        The extension x (nm) with `wlc_force(x, available_length, params) == force`,
        of the broadcast shape of `force` and `available_length` (found by 64
        bisection halvings on [0, z_reg], then the tangent continuation past it).
    """
    scale = params.persistence_length / params.kT
    force = jnp.asarray(force, dtype=float)
    z_reg = jnp.asarray(params.z_reg, dtype=force.dtype)

    def z_of(f):  # f >= 0 on the branch that is used; negative f gives z = 0 there
        return _extension_reduced(f * scale, z_reg)

    return _odd(z_of, force) * available_length
