"""Damped Newton (Levenberg-Marquardt) for block-arrow problems: shared θ_g, per-block θ_l.

The fit's loss is Σ_c f_c(θ_g, θ_l,c): a few global parameters coupled to C
independent blocks of nuisance parameters (one block per AFM curve). Its
Hessian is block-arrow shaped,

    [ Σ_c H_gg,c   B_1  ...  B_C ]        B_c = H_gl,c (n_g x K)
    [ B_1^T        A_1           ]        A_c = H_ll,c (K x K)
    [ ...               ...      ]
    [ B_C^T                 A_C  ],

so a Newton step costs C Cholesky factorisations of K x K blocks and one of
the n_g x n_g Schur complement S = Σ_c (H_gg,c - B_c A_c^{-1} B_c^T), then a
back-substitution per block (the "reduced camera system" of bundle adjustment:
Triggs, McLauchlan, Hartley & Fitzgibbon 2000, Bundle adjustment - a modern
synthesis, §6.1). Damping: the system H + λ D with D = max(|diag H|, 1)
(Marquardt's scaling), λ adapted by the gain ratio ρ = actual / predicted
decrease (Nielsen 1999, Damping parameter in Marquardt's method, IMM-REP-1999-05:
λ ← λ max(1/3, 1 - (2ρ - 1)^3) on success, λ ← νλ, ν ← 2ν on failure). A step is accepted
only where the loss is finite and lower, so the iterates never leave the region
where the loss is finite. Bounds: the step is projected onto the box, and
variables at a bound whose gradient points out of the box are held (an active set).

The derivatives are evaluated once per accepted step: on a rejection only the
damped system is solved again. One `lax.while_loop`: the derivatives and the
loss appear once each in its graph (they dominate the compile time).
"""

from __future__ import annotations

import enum

import equinox as eqx
import jax
import jax.numpy as jnp

#: λ bounds: below, the step is Newton's to rounding; above, no decrease exists.
LAMBDA_MIN = 1e-9
LAMBDA_MAX = 1e12


class RESULTS(enum.IntEnum):
    """Outcome of `arrow_newton`."""

    successful = 0
    max_iter_reached = 1
    stalled = 2

    @property
    def message(self) -> str:
        return {
            0: "converged: scaled gradient below gtol",
            1: "max_iter reached before the scaled gradient fell below gtol",
            2: "no step lowers the loss (damping exhausted) above gtol",
        }[int(self)]


class NewtonState(eqx.Module):
    """Iterate, its derivatives and the counters; the derivatives are those at the iterate."""

    theta_g: jax.Array  # [n_g]
    theta_l: jax.Array  # [C, K]
    value: jax.Array  # [C] loss of each block
    grad: jax.Array  # [C, n_g + K]
    hess: jax.Array  # [C, n_g + K, n_g + K]
    fresh: jax.Array  # bool: the derivatives must be evaluated at the iterate
    lam: jax.Array  # damping λ
    nu: jax.Array  # λ growth factor on rejection
    n_iter: jax.Array  # trial steps (accepted and rejected)
    n_accepted: jax.Array  # accepted steps = derivative evaluations - 1
    grad_norm: jax.Array  # |D^{-1/2} g| over the free variables
    done: jax.Array  # bool
    result: jax.Array  # RESULTS code


def _damping(diagonal):
    return jnp.maximum(jnp.abs(diagonal), 1.0)


def _cho_solve(chol, rhs):
    return jax.scipy.linalg.cho_solve((chol, True), rhs)


def arrow_solve(grad_g, grad_l, h_gg, h_gl, h_ll, free_g, free_l, lam):
    """Step δ of (H + λD) δ = -g for the arrow Hessian, held variables fixed (δ = 0).

    grad_g [n_g], grad_l [C, K]; h_gg [n_g, n_g] (summed over blocks), h_gl
    [C, n_g, K], h_ll [C, K, K]; free_g [n_g], free_l [C, K] bool. A block
    that is not positive definite gives NaN (its Cholesky factor does): the
    caller rejects the step and raises λ.
    """
    fg = free_g.astype(grad_g.dtype)
    fl = free_l.astype(grad_l.dtype)
    d_g = _damping(jnp.diagonal(h_gg))
    d_l = _damping(jnp.diagonal(h_ll, axis1=-2, axis2=-1))
    # held variables: identity rows and columns, no coupling, no gradient
    a = h_ll * fl[:, :, None] * fl[:, None, :]
    a = a + jax.vmap(jnp.diag)(lam * d_l * fl + (1.0 - fl))
    b = h_gl * fg[None, :, None] * fl[:, None, :]
    s = h_gg * fg[:, None] * fg[None, :] + jnp.diag(lam * d_g * fg + (1.0 - fg))
    gg = grad_g * fg
    gl = grad_l * fl
    chol = jnp.linalg.cholesky(a)
    a_inv_bt = jax.vmap(_cho_solve)(chol, jnp.swapaxes(b, 1, 2))  # [C, K, n_g]
    a_inv_gl = jax.vmap(_cho_solve)(chol, gl)  # [C, K]
    s = s - jnp.einsum("cgk,ckh->gh", b, a_inv_bt)
    r = -gg + jnp.einsum("cgk,ck->g", b, a_inv_gl)
    delta_g = _cho_solve(jnp.linalg.cholesky(s), r)
    delta_l = -(a_inv_gl + jnp.einsum("ckg,g->ck", a_inv_bt, delta_g))
    return delta_g * fg, delta_l * fl


def _split(grad, hess, n_g):
    grad_g = jnp.sum(grad[:, :n_g], axis=0)
    grad_l = grad[:, n_g:]
    h_gg = jnp.sum(hess[:, :n_g, :n_g], axis=0)
    return grad_g, grad_l, h_gg, hess[:, :n_g, n_g:], hess[:, n_g:, n_g:]


def _held_at_bound(theta, grad, lo, hi):
    """At a bound with the descent direction pointing out of the box."""
    return ((theta <= lo) & (grad > 0.0)) | ((theta >= hi) & (grad < 0.0))


def no_derivatives(n_blocks: int, n_vars: int, dtype=float):
    """(value [C], grad [C, n], hess [C, n, n]) of zeros: the place of derivatives still to
    evaluate (`arrow_newton`'s derivatives0 with fresh True, one compiled program with
    and without a warm start)."""
    c, n = n_blocks, n_vars
    return jnp.zeros((c,), dtype), jnp.zeros((c, n), dtype), jnp.zeros((c, n, n), dtype)


def _initial_state(theta_g, theta_l, lam0, derivatives0=None, fresh=True) -> NewtonState:
    """The state at the start, damping λ = lam0: with derivatives0 = (value, grad, hess) at
    (theta_g, theta_l) and fresh False, those; else the derivatives still to evaluate."""
    if derivatives0 is None:
        derivatives0 = no_derivatives(
            theta_l.shape[0], theta_g.shape[0] + theta_l.shape[1], theta_g.dtype
        )
    value, grad, hess = derivatives0
    dtype = theta_g.dtype
    return NewtonState(
        theta_g=theta_g,
        theta_l=theta_l,
        value=value,
        grad=grad,
        hess=hess,
        fresh=jnp.asarray(fresh),
        lam=jnp.asarray(lam0, dtype),
        nu=jnp.asarray(2.0, dtype),
        n_iter=jnp.asarray(0),
        n_accepted=jnp.asarray(0),
        grad_norm=jnp.asarray(jnp.inf, dtype),
        done=jnp.asarray(False),
        result=jnp.asarray(int(RESULTS.successful)),
    )


def arrow_newton(
    derivatives,
    loss,
    theta_g,
    theta_l,
    *,
    lo_g,
    hi_g,
    lo_l,
    hi_l,
    free_g,
    free_l,
    max_iter,
    gtol,
    lam0=1e-3,
    derivatives0=None,
    fresh=True,
) -> NewtonState:
    """Minimise Σ_c f_c(θ_g, θ_l,c) within the box [lo, hi] by damped Newton steps.

    derivatives(θ_g, θ_l) -> (value [C], grad [C, n_g + K], hess [C, n_g + K, n_g + K]):
    each block's loss and its derivatives in (θ_g, θ_l,c); loss(θ_g, θ_l) -> Σ_c f_c.
    free_g / free_l: the variables that move (the others, and padding, are held).
    Stops when |D^{-1/2} g| < gtol over the free variables (D = max(|diag H|, 1):
    each component in units of its standard error, as the fit's L-BFGS did), after
    max_iter trial steps, or when no step lowers the loss. Traceable: call it under jit.
    derivatives0 = (value, grad, hess) of `derivatives` at the start, with fresh a (traced)
    False, spare their first evaluation (a warm start: a refit from an optimum whose
    derivatives are known); they are evaluated anyway where the box moves the start.
    """
    n_g = theta_g.shape[0]
    g0, l0 = jnp.clip(theta_g, lo_g, hi_g), jnp.clip(theta_l, lo_l, hi_l)
    moved = jnp.any(g0 != theta_g) | jnp.any(l0 != theta_l)
    init = _initial_state(g0, l0, lam0, derivatives0, jnp.asarray(fresh) | moved)

    def body(s: NewtonState) -> NewtonState:
        value, grad, hess = jax.lax.cond(
            s.fresh,
            lambda: derivatives(s.theta_g, s.theta_l),
            lambda: (s.value, s.grad, s.hess),
        )
        f = jnp.sum(value)
        grad_g, grad_l, h_gg, h_gl, h_ll = _split(grad, hess, n_g)
        fg = free_g & ~_held_at_bound(s.theta_g, grad_g, lo_g, hi_g)
        fl = free_l & ~_held_at_bound(s.theta_l, grad_l, lo_l, hi_l)
        d_g = _damping(jnp.diagonal(h_gg))
        d_l = _damping(jnp.diagonal(h_ll, axis1=-2, axis2=-1))
        grad_norm = jnp.sqrt(
            jnp.sum(jnp.where(fg, grad_g**2 / d_g, 0.0))
            + jnp.sum(jnp.where(fl, grad_l**2 / d_l, 0.0))
        )
        converged = grad_norm < gtol
        stop = converged | (s.n_iter >= max_iter) | (s.lam > LAMBDA_MAX) | ~jnp.isfinite(f)

        step_g, step_l = arrow_solve(grad_g, grad_l, h_gg, h_gl, h_ll, fg, fl, s.lam)
        finite = jnp.all(jnp.isfinite(step_g)) & jnp.all(jnp.isfinite(step_l))
        new_g = jnp.clip(s.theta_g + jnp.where(finite, step_g, 0.0), lo_g, hi_g)
        new_l = jnp.clip(s.theta_l + jnp.where(finite, step_l, 0.0), lo_l, hi_l)
        dg, dl = new_g - s.theta_g, new_l - s.theta_l
        quad = (
            dg @ h_gg @ dg
            + 2.0 * jnp.einsum("g,cgk,ck->", dg, h_gl, dl)
            + jnp.einsum("ck,ckj,cj->", dl, h_ll, dl)
        )
        predicted = -(grad_g @ dg + jnp.sum(grad_l * dl) + 0.5 * quad)
        f_new = jax.lax.cond(finite & ~stop, lambda: loss(new_g, new_l), lambda: jnp.inf)
        accepted = finite & ~stop & jnp.isfinite(f_new) & (f_new < f)
        rho = jnp.where(predicted > 0.0, (f - f_new) / predicted, 0.0)
        lam_ok = s.lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * jnp.minimum(rho, 1.0) - 1.0) ** 3)
        lam = jnp.where(accepted, jnp.maximum(lam_ok, LAMBDA_MIN), s.lam * s.nu)
        nu = jnp.where(accepted, 2.0, 2.0 * s.nu)
        result = jnp.where(
            converged,
            int(RESULTS.successful),
            jnp.where(s.n_iter >= max_iter, int(RESULTS.max_iter_reached), int(RESULTS.stalled)),
        )
        return NewtonState(
            theta_g=jnp.where(accepted, new_g, s.theta_g),
            theta_l=jnp.where(accepted, new_l, s.theta_l),
            value=value,
            grad=grad,
            hess=hess,
            fresh=accepted,
            lam=jnp.where(stop, s.lam, lam),
            nu=jnp.where(stop, s.nu, nu),
            n_iter=s.n_iter + jnp.where(stop, 0, 1),
            n_accepted=s.n_accepted + accepted.astype(int),
            grad_norm=grad_norm,
            done=stop,
            result=jnp.where(stop, result, s.result),
        )

    return jax.lax.while_loop(lambda s: ~s.done, body, init)
