"""Differentiable losses of one AFM sawtooth curve under the polymer model (paper Eq. 1, A1).

One curve is one molecule pulled at speed v. Between ruptures k-1 and k it is a
worm-like chain (Eq. 1) of available length L_k; rupture k < K opens a hidden
loop (sacrificial bond, Eq. A1.1, hazard N_b k_break with N_b = K - k bonds
still intact), rupture K is the end bond (Eq. A1.3), whose integral runs over
the whole curve (Eq. A1.8). Formation (β0) is off: its term makes the
integrand of Eq. (A1.7) negative at low force, so that it is no hazard and no
likelihood exists; see MODEL.md, "AFM fitting".

Rate integrals are done in force, not extension: dt = dF (1/k_p + 1/k_c)/v
with k_p = dF/dx of Eq. (1) and k_c the cantilever in series (inf: none), and
the Bell factor is absorbed by the substitution ω = exp(a (F - F_b)),
a = Δx/kT, so that the Gauss-Legendre nodes see only the smooth 1/k_p:
  H = ∫ r0 e^{aF} g(F) dF = (r0/a) e^{a F_b} ∫_{ω_a}^1 g(F_b + ln(ω)/a) dω.
Under the DHS law (`PolymerParams(kinetics="dhs")`) the nodes see g times the law's
ratio to Bell's, k/(r0 e^{aF}) = exp(`kinetics.log_rate_factor` - aF) <= 1, as smooth
below the force that removes the barrier.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..params import PolymerParams
from ..polymer.kinetics import log_rate_factor
from ..polymer.wlc import wlc_extension, wlc_force, wlc_tangent

#: Cap of the Bell exponent F Δx/kT (and of log H) in the losses: e^200 = 7e86. The
#: simulator's cap (kinetics.MAX_BELL_EXPONENT = 700) keeps a rate finite, but not its
#: second derivatives, e^E E² (d ln F)², which overflowed the fit's Hessians wherever a
#: segment was stretched near its pole (z -> z_reg); a rupture at E = 200 has likelihood
#: e^(-1e86), and real ones lie below E ~ 30 (400 pN at 0.3 nm).
MAX_LOSS_EXPONENT = 200.0

#: The force range of a segment is cut into _PIECES equal parts, each with
#: _NODES Gauss-Legendre nodes in ω: the ω map squeezes the low-force end of a
#: long segment, where 1/k_p is largest, into a sliver of width e^{-a ΔF};
#: pieces resolve it (relative error < 1e-6 against scipy.quad in the tests,
#: 2e-4 with one 64-node piece).
_PIECES = 4
_T, _W = np.polynomial.legendre.leggauss(16)
GL_NODES = 0.5 * (_T + 1.0)
GL_WEIGHTS = 0.5 * _W


#: Newton steps of `_z_of_reduced_force`: 6 reach rounding for f up to 1e5.
_N_NEWTON = 8


@jax.custom_jvp
def _z_of_reduced_force(f):
    """z in [0, z_reg] with F(z) b/kT = f, f in [0, f(z_reg)], by Newton's method.

    f(z) is convex and increasing on [0, 1), and z0 = 1 - 1/(2 sqrt(f + 3/4)) has
    f(z0) = f + 1/2 + z0 > f, so Newton from z0 falls monotonically onto the root.
    Differentiated implicitly (dz = df / f'(z), the custom JVP): derivatives never
    pass through the loop, which made the fit's per-curve Hessians 25x slower and
    their compilation 10x longer.
    """
    z = 1.0 - 0.5 / jnp.sqrt(f + 0.75)

    def newton(_, z):
        g = 0.25 / (1.0 - z) ** 2 - 0.25 + z - f
        return z - g / (0.5 / (1.0 - z) ** 3 + 1.0)

    return jax.lax.fori_loop(0, _N_NEWTON, newton, z)  # a loop, not unrolled: compile time


@_z_of_reduced_force.defjvp
def _z_of_reduced_force_jvp(primals, tangents):
    (f,), (df,) = primals, tangents
    z = _z_of_reduced_force(f)
    return z, df / (0.5 / (1.0 - z) ** 3 + 1.0)


def _z_of_force(force, params: PolymerParams):
    """z = x/La with F(z) = force (pN >= 0), Eq. (1) inverted (`_z_of_reduced_force`).

    Newton's 8 steps cost a sixth of the 64 halvings of `wlc_extension` inside the
    fit's loss. Past z_reg the tangent continuation of Eq. (1) is inverted exactly.
    """
    f = force * params.persistence_length / params.kT
    zr = params.z_reg
    f_reg = 0.25 / (1.0 - zr) ** 2 - 0.25 + zr
    k_reg = 0.5 / (1.0 - zr) ** 3 + 1.0
    f_in = jnp.where(
        f < 0.0, 0.0, jnp.where(f > f_reg, f_reg, f)
    )  # where, not clip: slope 1 at f = 0
    z = _z_of_reduced_force(f_in)
    return jnp.where(f > f_reg, zr + (f - f_reg) / k_reg, z)


def _log_bell(rate0, force, distance, params: PolymerParams):
    return jnp.log(rate0) + jnp.minimum(force * distance / params.kT, MAX_LOSS_EXPONENT)


def _log_rate(rate0, force, distance, barrier, params: PolymerParams):
    """log k(F) (1/s) of a bond: Bell's, or the DHS law of `barrier` (kT) where
    params.kinetics is "dhs" (`kinetics.log_rate_factor`); the exponent capped at
    `MAX_LOSS_EXPONENT`."""
    y = log_rate_factor(force * distance / params.kT, params, barrier)
    return jnp.log(rate0) + jnp.minimum(y, MAX_LOSS_EXPONENT)


def _compliance(force, available_length, params: PolymerParams):
    """1/k_p (nm/pN) of Eq. (1) at tension `force` >= 0: `wlc_tangent` at z(F), in fewer operations.

    The integrand of every hazard integral; its second derivatives are most of the
    fit's compiled graph.
    """
    zr = params.z_reg
    z = _z_of_force(force, params)
    k_reduced = jnp.where(
        z > zr, 0.5 / (1.0 - zr) ** 3 + 1.0, 0.5 / (1.0 - jnp.minimum(z, zr)) ** 3 + 1.0
    )
    return params.persistence_length * available_length / (params.kT * k_reduced)


def bond_hazards(f_start, f_end, available_length, params: PolymerParams, speed, k_c):
    """(sacrificial bond, end bond) `hazard_integral`s over the same force ranges.

    One integral vmapped over the two (rate, distance) pairs: half the graph of two calls.
    """
    rates = jnp.stack([jnp.asarray(params.alpha0), jnp.asarray(params.alpha_end)])
    distances = jnp.stack([jnp.asarray(params.dx_break), jnp.asarray(params.dx_end)])
    barriers = jnp.stack([jnp.asarray(params.barrier_break), jnp.asarray(params.barrier_end)])
    h = jax.vmap(
        lambda r, d, g: hazard_integral(
            f_start, f_end, r, d, available_length, params, speed, k_c, barrier=g
        )
    )(rates, distances, barriers)
    return h[0], h[1]


def hazard_integral(
    f_start, f_end, rate0, distance, available_length, params, speed, k_c, barrier=None
):
    """∫ k(F) dt (dimensionless) while F rises from f_start to f_end (pN), k = r0 exp(F Δx/kT)
    (Bell), or the DHS law of `barrier` (kT; default `params.barrier_break`) where
    params.kinetics is "dhs".

    Along one worm-like-chain segment of available length La (nm) pulled at
    `speed` (nm/s) through a cantilever of stiffness k_c (pN/nm; inf: none):
    the cumulative hazard of Eqs. (A1.7-A1.8) with formation off.
    """
    barrier = params.barrier_break if barrier is None else barrier
    a = jnp.asarray(distance / params.kT)[..., None]
    span = jnp.maximum(f_end - f_start, 0.0)[..., None]
    # piece p covers [f_end - (P - p) ΔF/P, f_end - (P - p - 1) ΔF/P]
    top = f_end[..., None] - span * (_PIECES - 1 - jnp.arange(_PIECES)) / _PIECES
    w_a = jnp.exp(-a * span / _PIECES)
    omega = w_a[..., None] + (1.0 - w_a)[..., None] * GL_NODES
    force = top[..., None] + jnp.log(omega) / a[..., None]
    la = jnp.asarray(available_length)[..., None, None]
    k_c = jnp.asarray(k_c, dtype=float)[..., None, None]
    g = (_compliance(force, la, params) + 1.0 / k_c) / jnp.asarray(speed, dtype=float)[
        ..., None, None
    ]
    if params.kinetics == "dhs":  # static: Bell's program carries none of it
        y = force * distance / params.kT
        g = g * jnp.exp(log_rate_factor(y, params, barrier) - y)  # the law over Bell's, <= 1
    inner = (1.0 - w_a) * jnp.sum(GL_WEIGHTS * g, axis=-1)  # [..., pieces]
    log_h = _log_bell(rate0, top, distance, params) - jnp.log(a)
    return jnp.sum(jnp.exp(jnp.minimum(log_h, MAX_LOSS_EXPONENT)) * inner, axis=-1)


def segment_starts(rupture_extension):
    """Where each segment starts (nm): segment 1 at x = 0, segment k at rupture k - 1."""
    return jnp.concatenate([jnp.zeros_like(rupture_extension[:1]), rupture_extension[:-1]])


def segment_forces(rupture_extension, available_length, params):
    """Force (pN) at the start and the end of each segment; segment 1 starts at x = 0."""
    f_a = wlc_force(segment_starts(rupture_extension), available_length, params)
    f_b = wlc_force(rupture_extension, available_length, params)
    return f_a, f_b


def rupture_nll(
    params: PolymerParams,
    available_length,
    rupture_extension,
    peak_mask,
    speed,
    spring_constant=jnp.inf,
    end_after_loops=True,
):
    """Negative log-likelihood of one curve's rupture extensions under Bell kinetics (A1),
    or the DHS law where params.kinetics is "dhs".

    available_length [K] nm: L_k of each segment; rupture_extension [K] nm: where
    the k-th peak breaks (the last valid one is the end bond); peak_mask [K]:
    valid peaks first. Each rupture is a first passage of the non-homogeneous
    Poisson process with the curve's own loading history (stochastic thresholds
    θ ~ Exp(1)): -log p = Σ_k H_k - log h(F_k*) - log(dt/dx) at each rupture, plus the end
    bond's survival. end_after_loops (static): the curve is known to show every loop
    before its detachment (the fit's assumption, and how curves are selected), so the
    end bond's survival through the loop segments is given, not evidence: its hazard
    counts over the last segment only, the conditional density of the detachment given
    the history up to the last loop (Eq. A1.8 from there). False: over the whole curve,
    the joint density of the ruptures and of that order, which such curves make biased
    (α_e low: docs/model/afm.md, "AFM fitting").
    """
    x_start, n_intact, is_loop, is_end = segment_roles(rupture_extension, peak_mask)
    survival, log_density = segment_terms(
        params,
        available_length,
        x_start,
        rupture_extension,
        n_intact,
        is_loop,
        is_end,
        peak_mask,
        speed,
        spring_constant,
        end_after_loops,
    )
    return jnp.sum(survival) - jnp.sum(log_density)


def segment_roles(rupture_extension, peak_mask):
    """What `rupture_nll` needs of each segment k besides the parameters (data only):
    its start x_{k-1} (0 for the first), N_b (bonds intact during it: K_valid - 1 - k),
    whether it ends in a loop's release and whether in the detachment."""
    n = jnp.sum(peak_mask)
    k = jnp.arange(rupture_extension.shape[0])
    n_intact = jnp.where(peak_mask, n - 1 - k, 0).astype(float)
    return (
        segment_starts(rupture_extension),
        n_intact,
        peak_mask & (k < n - 1),
        peak_mask & (k == n - 1),
    )


def segment_terms(
    params,
    available_length,
    x_start,
    x_end,
    n_intact,
    is_loop,
    is_end,
    valid,
    speed,
    spring_constant=jnp.inf,
    end_after_loops=True,
):
    """(survival hazard, log density of the rupture at its end) of segments, elementwise:
    the terms of `rupture_nll`, each a function of the parameters and its own L_k only
    (which the fit's Hessians use: `problem.curve_derivatives`)."""
    speed = jnp.asarray(speed, dtype=float)
    k_c = jnp.asarray(spring_constant, dtype=float)
    la = available_length
    f_a = wlc_force(x_start, la, params)
    f_b = wlc_force(x_end, la, params)
    h_s, h_e = bond_hazards(f_a, f_b, la, params, speed, k_c)
    end_hazard = jnp.where(is_end, h_e, 0.0) if end_after_loops else h_e
    survival = jnp.where(valid, n_intact * h_s + end_hazard, 0.0)
    k_p = wlc_tangent(x_end, la, params)
    log_dtdx = jnp.log1p(k_p / k_c) - jnp.log(speed)
    log_rate_s = jnp.log(jnp.maximum(n_intact, 1.0)) + _log_rate(
        params.alpha0, f_b, params.dx_break, params.barrier_break, params
    )
    log_rate_e = _log_rate(params.alpha_end, f_b, params.dx_end, params.barrier_end, params)
    log_density = jnp.where(is_loop, log_rate_s, 0.0) + jnp.where(is_end, log_rate_e, 0.0)
    return survival, log_density + jnp.where(valid, log_dtdx, 0.0)


def segment_index(extension, rupture_extension, peak_mask):
    """Which segment (0-based) each point lies in; n_peaks: past the last rupture (detached)."""
    past = (extension[..., None] > rupture_extension) & peak_mask
    return jnp.sum(past, axis=-1)


def model_force(extension, available_length, rupture_extension, peak_mask, params):
    """Model force (pN) at `extension` (nm) with ruptures at the given extensions."""
    j = segment_index(extension, rupture_extension, peak_mask)
    n = jnp.sum(peak_mask)
    la = jnp.take(available_length, jnp.minimum(j, available_length.shape[0] - 1))
    f = wlc_force(extension, la, params)
    return jnp.where(j < n, f, 0.0)


def force_curve_loss(
    params: PolymerParams,
    available_length,
    rupture_extension,
    peak_mask,
    extension,
    force,
    point_mask,
    noise,
):
    """½ Σ_j ((F_model(x_j) - F_j)/σ)², ruptures at the observed extensions (dimensionless).

    Differentiable in b and the L_k; the Bell parameters enter through `rupture_nll`.
    """
    j = segment_index(extension, rupture_extension, peak_mask)
    la = jnp.take(available_length, jnp.minimum(j, available_length.shape[0] - 1))
    r = point_residuals(params, la, j < jnp.sum(peak_mask), extension, force, point_mask, noise)
    return 0.5 * jnp.sum(r**2)


def point_residuals(params, available_length, attached, extension, force, point_mask, noise):
    """(F_model - F)/σ of samples, elementwise (0 outside the loss): each a function of b and
    its own segment's L_k only (`attached`: before the detachment; after it F_model = 0)."""
    f = jnp.where(attached, wlc_force(extension, available_length, params), 0.0)
    return jnp.where(point_mask, (f - force) / noise, 0.0)


# --- ruptures predicted by the threshold condition ------------------------------


def _bisect(fn, lo, hi, n_iter=96):
    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        up = fn(mid) < 0.0
        return jnp.where(up, mid, lo), jnp.where(up, hi, mid)

    lo, hi = jax.lax.fori_loop(0, n_iter, body, (lo, hi))
    return 0.5 * (lo + hi)


def predicted_ruptures(
    params: PolymerParams,
    available_length,
    theta_s,
    theta_e,
    speed,
    spring_constant=jnp.inf,
    f_max=5000.0,
):
    """Rupture forces (pN) and extensions (nm) where the threshold condition is met.

    Segment k < K ends where N_b ∫ k_break dt = θ_s[k] (Eq. A1.7, N_b = K - k),
    the last where ∫_0 k_end dt = θ_e (Eq. A1.8). Each root F* is found by
    bisection and differentiated implicitly (`jax.lax.custom_root`):
    dF*/dθ = -(∂G/∂θ)/(∂G/∂F*), G = hazard - threshold.
    """
    speed = jnp.asarray(speed, dtype=float)
    k_c = jnp.asarray(spring_constant, dtype=float)
    n = available_length.shape[0]

    def seg(carry, inp):
        x_start, h_e_before = carry
        k, la, th = inp
        f_a = wlc_force(x_start, la, params)
        n_b = (n - 1 - k).astype(float)
        last = k == n - 1

        def hazards(f):
            return bond_hazards(f_a, f, la, params, speed, k_c)

        def g(f):
            h_s, h_e = hazards(f)
            return jnp.where(last, h_e_before + h_e - theta_e, n_b * h_s - th)

        def solve(g, guess):
            return _bisect(g, f_a, f_a + f_max)

        f_star = jax.lax.custom_root(g, f_a, solve, lambda g, y: y / g(1.0))
        x_star = wlc_extension(f_star, la, params)
        _, h_e = hazards(f_star)
        return (x_star, h_e_before + h_e), (f_star, x_star)

    th = jnp.concatenate([jnp.asarray(theta_s, dtype=float), jnp.zeros((1,))])[:n]
    init = (jnp.zeros(()), jnp.zeros(()))
    _, (f_star, x_star) = jax.lax.scan(seg, init, (jnp.arange(n), available_length, th))
    return f_star, x_star


def predicted_force_curve_loss(
    params: PolymerParams,
    available_length,
    theta_s,
    theta_e,
    speed,
    extension,
    force,
    noise,
    temperature=0.5,
    spring_constant=jnp.inf,
):
    """½ Σ ((F_model - F)/σ)² with the ruptures the model predicts.

    Ruptures from `predicted_ruptures` (implicit differentiation); on a sampled
    grid the loss is piecewise constant in a rupture extension, so each point
    belongs to segment k with the smooth weight σ((x - x*_{k-1})/τ) - σ((x - x*_k)/τ),
    τ = `temperature` (nm), of the order of the grid spacing.
    """
    _, x_star = predicted_ruptures(
        params, available_length, theta_s, theta_e, speed, spring_constant
    )
    lo = jnp.concatenate([jnp.full((1,), -jnp.inf), x_star[:-1]])
    w = jax.nn.sigmoid((extension[:, None] - lo) / temperature) - jax.nn.sigmoid(
        (extension[:, None] - x_star) / temperature
    )
    f_seg = wlc_force(extension[:, None], available_length, params)
    f = jnp.sum(w * f_seg, axis=-1)
    return 0.5 * jnp.sum(((f - force) / noise) ** 2)
