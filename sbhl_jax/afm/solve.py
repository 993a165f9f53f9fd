"""The solvers of `fit_afm`: damped Newton stages, the spreads' Laplace-EM, L-BFGS.

The loss (`problem.total_loss`) is vmapped over padded curves and minimised by
damped Newton steps on the block-arrow Hessian (`newton.arrow_newton`: exact
per-curve (5 + K')² Hessians, the θ_l eliminated by a Schur complement per
curve), or by L-BFGS (optax, shared b only). Every curve's loss carries a weight
(1 by default): a bootstrap resample or a cross-validation fold is the same
problem with other weights, solved from the full fit's optimum in the same
compilation (`sbhl_jax.afm.uncertainty`).
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import optax.tree_utils as otu

from .newton import RESULTS, arrow_newton, no_derivatives
from .problem import (
    SHARED,
    Layout,
    Problem,
    curve_derivatives,
    curve_loss,
    prior_derivatives,
    spread_array,
    total_loss,
)

#: Floor of the hierarchical spread s (log units): at s -> 0 the prior's curvature 1/s² diverges.
SPREAD_MIN = 1e-3


#: Laplace-EM of the spread: at most EM_MAX_ITER updates, stopped at |Δ log s| < EM_TOL.
EM_MAX_ITER = 40


EM_TOL = 1e-3


def _curve_hessians(log_g, theta_l, batch, model, nll_weight=1.0, spread=1.0, layout=SHARED):
    """Per curve, the Hessian of its loss in (log θ_g, θ_l): [C, 5 + K', 5 + K']."""
    return _curve_derivatives(log_g, theta_l, batch, model, nll_weight, spread, layout)[2]


def _curve_derivatives(
    log_g, theta_l, batch, model, nll_weight=1.0, spread=1.0, layout=SHARED, weights=None
):
    """Per curve: loss [C], gradient [C, 5 + K'] and Hessian [C, 5 + K', 5 + K'] in (log θ_g, θ_l),
    each times the curve's weight (`problem.curve_derivatives`, vmapped)."""
    v, g, h = jax.vmap(
        lambda theta_l_c, batch_c: curve_derivatives(
            log_g, theta_l_c, batch_c, model, nll_weight, spread, layout
        )
    )(theta_l, batch)
    if weights is None:
        return v, g, h
    return weights * v, weights[:, None] * g, weights[:, None, None] * h


@functools.partial(jax.jit, static_argnames=("layout",))
def _newton_stage(
    log_g0,
    theta_l0,
    lo,
    hi,
    lo_l,
    hi_l,
    free_g,
    free_l,
    batch,
    model,
    nll_weight,
    max_iter,
    gtol,
    weights=None,
    spread=1.0,
    derivatives0=None,
    fresh=True,
    *,
    layout=SHARED,
):
    """One stage of the fit by `arrow_newton`; every stage shares this one compilation.

    weights [C] (default 1): the curves' weights (a bootstrap resample, a fold);
    a curve of weight 0 has its θ_l held. derivatives0, fresh: `arrow_newton`'s warm
    start (weighted derivatives at the start; fresh False to use them).
    """
    if weights is not None:
        free_l = free_l & (weights > 0.0)[:, None]
    return arrow_newton(
        lambda g, la: _curve_derivatives(g, la, batch, model, nll_weight, spread, layout, weights),
        lambda g, la: total_loss(g, la, batch, model, nll_weight, spread, layout, weights),
        log_g0,
        theta_l0,
        lo_g=lo,
        hi_g=hi,
        lo_l=lo_l,
        hi_l=hi_l,
        free_g=free_g,
        free_l=free_l,
        max_iter=max_iter,
        gtol=gtol,
        derivatives0=derivatives0,
        fresh=fresh,
    )


@functools.partial(jax.jit, static_argnames=("kinetics", "layout"))
def _prior_shift(log_g, theta_l, weights, spread_old, spread_new, *, kinetics, layout):
    """The change of each curve's weighted (loss, gradient, Hessian) in (log θ_g, θ_l) when
    the spreads of its per-curve globals go from spread_old to spread_new: only their
    prior (`problem.curve_globals`) depends on them, so a stage after an EM update starts
    from the last stage's derivatives plus this, not from a new evaluation."""
    k = theta_l.shape[1] - layout.n_extra

    def per_curve(theta_l_c):
        new = prior_derivatives(log_g, theta_l_c, k, kinetics, spread_new, layout)
        old = prior_derivatives(log_g, theta_l_c, k, kinetics, spread_old, layout)
        return tuple(a - b for a, b in zip(new, old, strict=True))

    v, g, h = jax.vmap(per_curve)(theta_l)
    return weights * v, weights[:, None] * g, weights[:, None, None] * h


_hessians_jit = jax.jit(_curve_hessians, static_argnames=("layout",))


def run_stage(
    problem: Problem,
    log_g,
    theta_l,
    weights,
    nll_weight,
    free_g,
    spread,
    free_l=None,
    derivatives0=None,
):
    """One Newton stage of `problem` from (log_g, theta_l): the final `newton.NewtonState`.

    free_g [n_g] bool: the globals that move; free_l (default: `problem.free_l`) the θ_l;
    derivatives0: None, or the weighted per-curve (loss, gradient, Hessian) at the start
    for these weights, nll_weight and spreads (they spare the stage's first evaluation).
    """
    fresh = derivatives0 is None
    if fresh:  # placeholders of the same shapes: one compilation with and without
        derivatives0 = no_derivatives(theta_l.shape[0], log_g.shape[0] + theta_l.shape[1])
    st = _newton_stage(
        log_g,
        theta_l,
        problem.lo,
        problem.hi,
        problem.lo_l,
        problem.hi_l,
        jnp.asarray(free_g),
        problem.free_l if free_l is None else free_l,
        problem.batch,
        problem.model,
        jnp.asarray(float(nll_weight)),
        jnp.asarray(problem.max_iter),
        jnp.asarray(problem.gtol),
        jnp.asarray(weights, dtype=float),
        spread_array(problem.layout, spread),
        tuple(jnp.asarray(d, dtype=float) for d in derivatives0),
        jnp.asarray(fresh),
        layout=problem.layout,
    )
    jax.block_until_ready(st)  # dispatch is asynchronous: time the work, not the call
    return st


def _check_finite(stage, log_g, theta_l):
    """FloatingPointError where a stage of the fit ended with non-finite parameters."""
    if not (np.all(np.isfinite(np.asarray(log_g))) and np.all(np.isfinite(np.asarray(theta_l)))):
        raise FloatingPointError(
            f"fit_afm: stage {stage} of the fit ended with non-finite parameters "
            f"(log θ_g = {np.asarray(log_g).tolist()}); check the peaks and the start values"
        )


def free_locals(problem: Problem, theta_l, weights=None):
    """bool [C, K']: valid θ_l entries not held at a bound (of curves with weight > 0)."""
    t = np.asarray(theta_l)
    at = (t <= np.asarray(problem.lo_l) + 1e-9) | (t >= np.asarray(problem.hi_l) - 1e-9)
    free = np.asarray(problem.free_l) & ~at
    if weights is not None:
        free &= np.asarray(weights)[:, None] > 0
    return free


def _em_spread(problem: Problem, st, weights):
    """Laplace-EM update of the spreads: for each per-curve global g (`Layout.per_curve`),
    s_g² = Σ w_c [(u_c - μ_g)² + v_c] / Σ w_c, v_c = Var(u_c | data) from the curve's local
    Hessian (the priors' 1/s² included). Returns [n] (NaN: a local Hessian not positive
    definite)."""
    k, n_g = problem.batch.peak_mask.shape[1], len(problem.names)
    layout = problem.layout
    w = np.asarray(weights, dtype=float)
    h = np.asarray(st.hess)[:, n_g:, n_g:]
    free = free_locals(problem, st.theta_l, w)
    theta_l, theta_g = np.asarray(st.theta_l), np.asarray(st.theta_g)
    out = []
    for name in layout.per_curve:
        iu = layout.column(name, k)
        u = theta_l[:, iu]
        mu = float(theta_g[problem.names.index(name)])
        num, den = 0.0, 0.0
        for c in np.nonzero(w > 0)[0]:
            f = free[c]
            if not f[iu]:
                v = 0.0
            else:
                a = h[c][np.ix_(f, f)] / w[c]
                v = float(np.linalg.inv(a)[int(np.sum(f[:iu])), int(np.sum(f[:iu]))])
            num += w[c] * ((u[c] - mu) ** 2 + v)
            den += w[c]
        if not num / den >= 0.0:  # a local Hessian that is not positive definite: no optimum
            return np.full(len(layout.per_curve), np.nan)
        out.append(max(float(np.sqrt(num / den)), SPREAD_MIN))
    return np.asarray(out)


def _locals_name(layout: Layout) -> str:
    """The per-curve parameters of a variant, in words (progress messages)."""
    return (
        "the L_k"
        + (", offsets f_c" if layout.offset else "")
        + (", b_c" if layout.hierarchical else "")
        + "".join(f", {name}_c" for name in layout.heterogeneity)
    )


def _spreads_text(spread) -> str:
    """The spreads for a progress message: "0.3", or "0.3, 0.5"."""
    return ", ".join(f"{float(x):.4g}" for x in np.ravel(spread))


def _say_stage(say, what, st, gtol, seconds):
    """One progress message of a finished Newton stage: loss, scaled gradient norm, outcome."""
    say(
        f"{what}: loss {float(jnp.sum(st.value)):.6g}, |scaled gradient| "
        f"{float(st.grad_norm):.3g} (gtol {gtol}), {int(st.n_iter)} iterations, "
        f"{RESULTS(int(st.result)).message.split(':')[0]} ({seconds:.1f} s)"
    )


def solve(
    problem: Problem,
    log_g,
    theta_l,
    weights=None,
    spread=0.3,
    *,
    stage1=True,
    say=None,
    derivatives0=None,
):
    """The fit of `problem` from (log_g, theta_l) with curve weights (default 1).

    stage 1 (stage1=True): b and the θ_l from the force curves alone; stage 2:
    everything; layouts with per-curve globals (`Layout.per_curve`) then alternate stage 2
    with the Laplace-EM update of their spreads s (`spread`: their start, one per global
    or one for all). say: None, or a function of one progress message per stage (and EM
    update). Returns (state, spreads [max(1, n)] (numpy), iterations of stage 1, of the
    rest, seconds of stage 1, EM updates, whether the EM met its tolerance: False where
    it stopped at EM_MAX_ITER updates or at a point that is no optimum).
    derivatives0 (stage1=False only): None, or the unweighted per-curve (loss, gradient,
    Hessian) of the full loss at (log_g, theta_l) with these spreads, e.g. those of the
    optimum a bootstrap or cross-validation refit starts from; each stage after an EM
    update likewise starts from the last one's derivatives, its prior shifted
    (`_prior_shift`).
    """
    c, n_g = problem.batch.peak_mask.shape[0], len(problem.names)
    weights = np.ones(c) if weights is None else np.asarray(weights, dtype=float)
    spread = np.asarray(spread_array(problem.layout, spread))
    t0 = time.perf_counter()
    n1 = 0
    locals_ = _locals_name(problem.layout)
    if stage1:
        s1 = run_stage(problem, log_g, theta_l, weights, 0.0, [True] + [False] * (n_g - 1), spread)
        _check_finite(1, s1.theta_g, s1.theta_l)
        log_g, theta_l, n1 = s1.theta_g, s1.theta_l, int(s1.n_iter)
        if say is not None:
            _say_stage(
                say,
                f"stage 1 (b and {locals_}, force curves only; compilation included)",
                s1,
                problem.gtol,
                time.perf_counter() - t0,
            )
    t1 = time.perf_counter() - t0
    if derivatives0 is not None:
        if stage1:
            raise ValueError("solve: derivatives0 is the start of stage 2: give stage1=False")
        v, g, h = (np.asarray(d, dtype=float) for d in derivatives0)
        derivatives0 = (weights * v, weights[:, None] * g, weights[:, None, None] * h)
    st = run_stage(
        problem, log_g, theta_l, weights, 1.0, [True] * n_g, spread, derivatives0=derivatives0
    )
    _check_finite(2, st.theta_g, st.theta_l)
    n2, n_em, em_converged = int(st.n_iter), 0, True
    if say is not None:
        _say_stage(
            say,
            f"stage 2 (all parameters: the {n_g} globals and {locals_}; force curves and ruptures"
            f"{f', spread s = {_spreads_text(spread)} held' if problem.layout.per_curve else ''})",
            st,
            problem.gtol,
            time.perf_counter() - t0 - t1,
        )
    if problem.layout.per_curve:
        em_converged = False
        for n_em in range(1, EM_MAX_ITER + 1):
            t_em = time.perf_counter()
            new = _em_spread(problem, st, weights)
            if not np.all(np.isfinite(new)):
                # the θ_l are not at a local optimum (e.g. an unconverged stage 2): s stays
                if say is not None:
                    say(
                        f"spread EM update {n_em}: no update (the per-curve Hessians are not "
                        f"positive definite: not at an optimum); s = {_spreads_text(spread)} kept"
                    )
                n_em -= 1
                break
            done = np.max(np.abs(np.log(new / spread))) < EM_TOL
            shift = _prior_shift(
                st.theta_g,
                st.theta_l,
                jnp.asarray(weights),
                spread_array(problem.layout, spread),
                spread_array(problem.layout, new),
                kinetics=problem.model.kinetics,
                layout=problem.layout,
            )
            start = tuple(a + b for a, b in zip((st.value, st.grad, st.hess), shift, strict=True))
            spread = new
            st = run_stage(
                problem, st.theta_g, st.theta_l, weights, 1.0, [True] * n_g, spread,
                derivatives0=start,
            )  # fmt: skip
            _check_finite(2, st.theta_g, st.theta_l)
            n2 += int(st.n_iter)
            if say is not None:
                _say_stage(
                    say,
                    f"spread EM update {n_em} (s = {_spreads_text(spread)}, then stage 2 again"
                    f"{', |Δ log s| below tolerance' if done else ''})",
                    st,
                    problem.gtol,
                    time.perf_counter() - t_em,
                )
            if done:
                em_converged = True
                break
    return st, spread, n1, n2, t1, n_em, em_converged


@jax.jit
def _minimise(
    log_g0, log_la0, d_g, d_l, lo, hi, lo_l, hi_l, batch, model, max_iter, gtol, nll_weight, la_free
):
    """L-BFGS (optax) in log space, diagonally preconditioned; log θ_g clipped to [lo, hi].

    The variables are scaled by d = sqrt|diag H| at the start (d_g, d_l), so that a unit step
    is about one standard error for every parameter: the L_k (hundreds of points
    each) and the Bell parameters (a few events each) differ in curvature by
    ~1e4, which plain L-BFGS crosses slowly. gtol applies to the scaled gradient.
    la_free = 0 keeps the L_k fixed (only θ_g moves); 1 frees them; log L_k clipped to
    [lo_l, hi_l].
    """

    def loss(u):
        u_g, u_l = u
        u_l = la_free * u_l + (1.0 - la_free) * jax.lax.stop_gradient(u_l)
        return total_loss(
            jnp.clip(u_g / d_g, lo, hi), jnp.clip(u_l / d_l, lo_l, hi_l), batch, model, nll_weight
        )

    opt = optax.lbfgs()  # zoom line search: a backtracking one stalled in stage 3
    value_and_grad = optax.value_and_grad_from_state(loss)
    u0 = (log_g0 * d_g, log_la0 * d_l)

    def step(carry):
        u, state = carry
        value, grad = value_and_grad(u, state=state)
        updates, state = opt.update(grad, state, u, value=value, grad=grad, value_fn=loss)
        return optax.apply_updates(u, updates), state

    def cond(carry):
        _, state = carry
        n = otu.tree_get(state, "count")
        g = otu.tree_get(state, "grad")
        return (n == 0) | ((n < max_iter) & (otu.tree_norm(g) > gtol))

    u, state = jax.lax.while_loop(cond, step, (u0, opt.init(u0)))
    u_g, u_l = u
    return (
        jnp.clip(u_g / d_g, lo, hi),
        jnp.clip(u_l / d_l, lo_l, hi_l),
        otu.tree_get(state, "value"),
        otu.tree_get(state, "count"),
    )


def solve_lbfgs(problem: Problem, log_g0, say):
    """The fit of a shared-variant `problem` by L-BFGS in three stages (`_minimise`).

    Returns (log θ_g, log L_k, loss, iterations of stages 1 and 2, of stage 3,
    per-curve Hessians, per-curve gradients at the optimum).
    """
    batch, model, n_g = problem.batch, problem.model, len(problem.names)
    lo, hi, lo_l, hi_l = problem.lo, problem.hi, problem.lo_l, problem.hi_l

    def run(log_g, log_la, nll_weight, la_free):
        w = jnp.asarray(nll_weight)
        h = _hessians_jit(log_g, log_la, batch, model, w)
        diag = jnp.abs(jnp.diagonal(h, axis1=-2, axis2=-1))
        d_g = jnp.sqrt(jnp.maximum(jnp.sum(diag[:, :n_g], axis=0), 1.0))
        d_l = jnp.sqrt(jnp.maximum(diag[:, n_g:], 1.0))
        return _minimise(
            log_g,
            log_la,
            d_g,
            d_l,
            lo,
            hi,
            lo_l,
            hi_l,
            batch,
            model,
            jnp.asarray(problem.max_iter),
            jnp.asarray(problem.gtol),
            w,
            jnp.asarray(la_free),
        )

    t_prev = [time.perf_counter()]

    def said(stage, what, loss_s, n):
        now = time.perf_counter()
        say(
            f"stage {stage} ({what}): loss {float(loss_s):.6g}, {int(n)} iterations "
            f"({now - t_prev[0]:.1f} s)"
        )
        t_prev[0] = now

    log_g1, log_la, loss1, n_iter1 = run(log_g0, problem.theta_l0, 0.0, 1.0)
    _check_finite(1, log_g1, log_la)
    said(1, "b and the L_k, force curves only", loss1, n_iter1)
    log_g1 = log_g0.at[0].set(log_g1[0])
    # stage 2: the global parameters with the L_k held (a well-conditioned 5-d
    # problem: all L_k free from a far start, L-BFGS ran its Bell parameters
    # onto the bounds); stage 3: everything, from there (the optimum the
    # Hessian needs).
    log_g2, _, loss2, n_iter2 = run(log_g1, log_la, 1.0, 0.0)
    _check_finite(2, log_g2, log_la)
    said(2, "the global parameters, the L_k held; force curves and ruptures", loss2, n_iter2)
    log_g, log_la, loss, n_iter = run(log_g2, log_la, 1.0, 1.0)
    _check_finite(3, log_g, log_la)
    said(3, "all parameters, force curves and ruptures", loss, n_iter)
    grad_fn = jax.jit(
        jax.vmap(jax.grad(lambda t, bc: curve_loss(t[:n_g], t[n_g:], bc, model)), in_axes=(0, 0))
    )
    hess = _hessians_jit(log_g, log_la, batch, model, jnp.asarray(1.0))
    n_c = log_la.shape[0]
    grad = grad_fn(jnp.concatenate([jnp.tile(log_g, (n_c, 1)), log_la], axis=1), batch)
    return log_g, log_la, float(loss), int(n_iter1 + n_iter2), int(n_iter), hess, grad
