"""Dynamic solver: Newmark-beta on the chain's equations of motion (paper A2; SPEC 7).

    m ü_i = s_{i-1} - s_i - F_p,i(u_i),  i = 1..n-1,  u_0 = v_0 t     (A2.1)

Newmark (A2.2-A2.3), γ = 1/2, β = 1/4 (average acceleration: second order,
unconditionally stable, no numerical damping):

    u_{t+Δt} = u_t + Δt v_t + Δt² [(1/2 - β) a_t + β a_{t+Δt}]
    v_{t+Δt} = v_t + Δt [(1 - γ) a_t + γ a_{t+Δt}]

The implicit a_{t+Δt} is found either by the paper's predictor-corrector
(fixed-point) iteration, a ← F(u(a))/m, to a relative change of
`corrector_rtol` in displacements and velocities, which converges only while
β Δt² ω_max² < 1 (Δt below about sqrt(m/k) ≈ 1e-11 s), or by Newton on the
tridiagonal tangent of  m (u - u_pred)/(β Δt²) - F(u) = 0, which takes any
step. Newton is the default: the approach to yield after a switch spans
~1e-5 s of nearly static motion, which the fixed-point iteration would have to
cross in 1e-11 s steps.

Step control: as in the quasistatic solver (events, double events, deferred
events, rate-integral error), plus the motion itself: no spring whose step
touches |ε| >= (1 - δ) ε_y (yield, the teeth, buckling) may change its strain
by more than `strain_step`, and no free block move by more than
`displacement_step` in one step. This resolves the fast motions (a yielding
spring's recoil, a fibril breaking: Δt ≈ 1e-12 s) and lets the step grow to
`dt_max` while the motion is slow. A step that ends more than `jump_tol` past a
jump of a spring's law (a slip, failure, buckling: `fibril.law_jumps`) is retried
to end just past it, as a bond rupture is located, and a buckled spring's lost
force leaves the acceleration the next step starts from. The next step is sized from the largest
fraction of an allowance the last one used (motion, and the rate integrals'
trapezoid correction, which grows as Δt²: `step_control.predictive_dt`). The Zienkiewicz-Xie local error estimate,
e = |β - 1/6| Δt² |a_{t+Δt} - a_t|, is available (`local_error_tol`) but off by
default: the model has no damping, every bond rupture sets the chain ringing
at ω ≈ 2 sqrt(k/m) with amplitudes of 1e-5 nm, and the estimate would then
hold Δt near 1/ω for good, although the unresolved ringing (bounded, since
average acceleration neither damps nor amplifies) changes no force by more
than 1e-4 of its value. A step that fails to converge is halved down to
`dt_min`; there the run stops with an error naming time and block.

Equilibrium steps (`relax_transits`): once a spring has yielded, the chain between its
slips is followed as a sequence of equilibria (the same Newton without the inertia),
`relax_transits` elastic transit times after each jump of a spring's law; the first
such step books the ringing it drops (K + ½ r·(-J)⁻¹ r) as relaxation, and one that
would pass the next jump hands the chain back to Newmark steps, which cross it.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from ..outcome import RESULTS
from ..params import DynamicParams
from ..polymer.kinetics import BondState, BondTables, after_reads, commit
from ..polymer.step_control import predictive_dt
from .equilibrium import (
    assemble,
    block_polymer_energy,
    energy_account,
    evaluate,
    reaction_force,
    spring_forces,
    strains,
)
from .fibril import SpringHistory, law_jumps, spring_tangent, update_history
from .held import (
    DEGREE,
    REFIT_BLOCKS,
    BlockFit,
    block_hold,
    end_forces,
    fit_blocks,
    fit_force,
    fit_work,
    off_bracket,
    refit,
    resize,
    update,
)
from .layout import attached_per_block
from .quasistatic import QSState, dt_cap, relaxation, released_energy
from .stepping import (
    MODE_DYNAMIC,
    ChainState,
    Outputs,
    accept,
    account_step,
    conclude,
    detach_times,
    empty_outputs,
    fresh_tally,
    kinetics_trial,
    record_if_due,
    settled_block_force,
    tally,
)

# --------------------------------------------------------------------------
# the Newmark step on free degrees of freedom (generic: tests drive it directly)


class NewmarkSolution(NamedTuple):
    """What `newmark_step` found for the free dofs at t + Δt."""

    u: jax.Array
    velocity: jax.Array
    acceleration: jax.Array
    converged: jax.Array
    iterations: jax.Array
    worst: jax.Array  # the dof of the largest residual
    # Newton's: (lower, diag, upper) of m u/(β Δt²) - F(u) at u; None for the corrector
    tangent: tuple | None
    # Newton's: the items `evaluate` gave beyond its first three, at u; () for the corrector
    extra: tuple


def newmark_step(
    evaluate, u, v, a, dt, mass, p: DynamicParams, *, trust=None, guess=None, refine=None
):
    """One Newmark step of  m ü = F(u)  for the free dofs (a `NewmarkSolution`).

    evaluate(u) -> (F [d], scale, (lower, diag, upper) of dF/du, *extra), the extra items
    anything evaluated with F (the polymers' forces). `trust(u, du)` optionally shrinks a
    Newton update (a factor in (0, 1]); `guess` is Newton's starting u_{t+Δt} (default:
    the constant-acceleration predictor), `refine(u_pred, c, u_start)` optionally a
    better one (`_guide`). With `mass` 0 Newton solves the equilibrium F(u) = 0 (the
    velocity and acceleration then mean nothing).
    """
    beta, gamma = p.beta, p.gamma
    u_pred = u + dt * v + dt**2 * (0.5 - beta) * a
    v_pred = v + dt * (1.0 - gamma) * a
    c = beta * dt**2
    if p.scheme == "predictor_corrector":
        u1, a1, converged, it, worst = _corrector(evaluate, u_pred, v_pred, a, dt, mass, p)
        tang, extra = None, ()
    else:
        u_start = u_pred + c * a if guess is None else guess
        if refine is not None:
            u_start = refine(u_pred, c, u_start)
        u1, a1, converged, it, worst, tang, extra = _newton(
            evaluate, u_pred, u_start, c, mass, p, trust
        )
    v1 = v_pred + gamma * dt * a1
    return NewmarkSolution(u1, v1, a1, converged, it, worst, tang, tuple(extra))


def _corrector(evaluate, u_pred, v_pred, a, dt, mass, p: DynamicParams):
    """The paper's iteration for a_{t+Δt}: assume a, correct u and v, recompute a, until
    u and v change by less than `corrector_rtol`. (u1, a1, converged, iterations, worst)."""
    gamma, c = p.gamma, p.beta * dt**2

    def cond(s):
        _, _, done, it = s
        return ~done & (it < p.max_corrector_iter)

    def body(s):
        a_k, _, _, it = s
        u_k = u_pred + c * a_k
        f, *_ = evaluate(u_k)
        a_new = f / mass
        du = c * jnp.abs(a_new - a_k)
        dv = gamma * dt * jnp.abs(a_new - a_k)
        u_new = u_pred + c * a_new
        v_new = v_pred + gamma * dt * a_new
        tiny = 1e-300
        done = (jnp.max(du) <= p.corrector_rtol * jnp.maximum(jnp.max(jnp.abs(u_new)), tiny)) & (
            jnp.max(dv) <= p.corrector_rtol * jnp.maximum(jnp.max(jnp.abs(v_new)), tiny)
        )
        done = done | (jnp.max(du) == 0.0)
        return a_new, du, done, it + 1

    a1, du, converged, it = jax.lax.while_loop(
        cond, body, (a, jnp.zeros_like(a), jnp.asarray(False), jnp.asarray(0))
    )
    converged = converged & jnp.all(jnp.isfinite(a1))
    worst = jnp.argmax(jnp.where(jnp.isfinite(du), du, jnp.inf))
    return u_pred + c * a1, a1, converged, it, worst


def _newton(evaluate, u_pred, u_start, c, mass, p: DynamicParams, trust, share=1.0):
    """Newton on the correction w = u_{t+Δt} - u_start from a starting point:

        g(w) = m (u_start - u_pred)/(β Δt²) + m w/(β Δt²) - F(u_start + w) = 0.

    The unknown is a small displacement, so neither a tiny Δt (m/(β Δt²) huge) nor the
    aliased accelerations of ringing at Δt above 1/ω (|β Δt² a| huge) costs digits of u,
    as Newton on u or on a would. `share`: of the tolerances (`newton_rtol`, `newton_utol`).
    (u1, a1, converged, iterations, worst, the tangent of g at u1, the extra items
    `evaluate` gave there)."""
    m_eff = mass / c
    g_start = m_eff * (u_start - u_pred)

    def resid(w):
        f, scale, (lo, di, up), *extra = evaluate(u_start + w)
        inertia = g_start + m_eff * w
        g = inertia - f
        tang = (-lo, m_eff - di, -up)
        return g, jnp.maximum(scale, jnp.max(jnp.abs(inertia))), tang, extra

    def err(g, scale):
        return jnp.max(jnp.abs(g)) / jnp.maximum(scale, 1e-300)

    def done(g, scale, dw):
        # force residual small, or the last update below `newton_utol`
        return (err(g, scale) <= share * p.newton_rtol) | (dw <= share * p.newton_utol)

    def cond(s):
        _, g, scale, _, _, dw, it = s
        return ~done(g, scale, dw) & (it < p.newton_max_iter) & jnp.isfinite(err(g, scale))

    def body(s):
        w, g, _, (lo, di, up), _, _, it = s
        dw = jax.lax.linalg.tridiagonal_solve(lo, di, up, -g[:, None])[:, 0]
        if trust is not None:
            dw = dw * trust(u_start + w, dw)
        w = w + dw
        g, scale, tang, extra = resid(w)
        return w, g, scale, tang, extra, jnp.max(jnp.abs(dw)), it + 1

    w0 = jnp.zeros_like(u_start)
    g0, s0, t0, x0 = resid(w0)
    w, g, scale, tang, extra, dw, it = jax.lax.while_loop(
        cond, body, (w0, g0, s0, t0, x0, jnp.asarray(jnp.inf, u_start.dtype), jnp.asarray(0))
    )
    converged = done(g, scale, dw) & jnp.all(jnp.isfinite(w)) & jnp.all(jnp.isfinite(g))
    worst = jnp.argmax(jnp.where(jnp.isfinite(g), jnp.abs(g), jnp.inf))
    return u_start + w, ((u_start - u_pred) + w) / c, converged, it, worst, tang, extra


def local_error(a0, a1, dt, p: DynamicParams):
    """Zienkiewicz-Xie estimate of Newmark's local displacement error (nm), per dof."""
    return jnp.abs(p.beta - 1.0 / 6.0) * dt**2 * jnp.abs(a1 - a0)


# --------------------------------------------------------------------------
# the chain


class DynState(ChainState):
    """The Newmark stepper's state (the fields of `ChainState` and its own)."""

    t: jax.Array
    u: jax.Array  # [n] nm
    velocity: jax.Array  # [n] nm/s
    acceleration: jax.Array  # [n] nm/s² (block 0: 0)
    u_peak: jax.Array  # [n] nm, largest displacement of each block so far
    dt: jax.Array
    bonds: BondState
    history: SpringHistory
    external_work: jax.Array
    reaction: jax.Array
    dissipated_polymers: jax.Array
    dissipated_relaxation: jax.Array  # pN·nm, the quasistatic phase's (constant here)
    n_attached: jax.Array
    block_detach_time: jax.Array
    t_switch: jax.Array  # s, start of the dynamic phase
    t_break: jax.Array  # s, first spring failure (NaN: none)
    t_end: jax.Array  # s, the phase ends here (moves to t_break + settle_time)
    n_trials: jax.Array
    n_accepted: jax.Array
    n_iter: jax.Array
    rejections: jax.Array  # [6] convergence, overshoot, double, deferred, integration, local error
    result: jax.Array
    fail_time: jax.Array
    fail_block: jax.Array
    n_out: jax.Array
    t_out: jax.Array  # s, time of the last output row
    dt_out: jax.Array  # s, the output interval now (doubled each time the buffer fills)
    out: Outputs
    # appended last: a checkpoint saved without them loads, with these from its template
    # (`Checkpoint.restore`, `appended_leaves`)
    relaxed: jax.Array  # bool: the next trial step is an equilibrium step (`relax_transits`)
    in_equilibrium: jax.Array  # bool: the last accepted step was one (the state is at rest)
    t_jump: jax.Array  # s, the last accepted step that passed a jump of a spring's law
    n_equilibrium: jax.Array  # accepted equilibrium steps
    # the held segments (`DynamicParams.held_rtol`): each block's bracket half-width (nm)
    # for the next fit; full steps to take before the next try; accepted held steps;
    # segments; events their catch-ups found (none, by the hold's bound)
    held_halfwidth: jax.Array
    held_skip: jax.Array
    n_held: jax.Array
    n_segments: jax.Array
    held_events: jax.Array
    # the guide fits (`_guide`): each block's polymer force as a polynomial on a bracket,
    # for its bonds as they are; each block's half-width for its next fit (nm); the blocks
    # whose fit is out of date (a kink entered its bracket, or the block left it); trial
    # steps before every block may be fitted at once again (`GUIDE_WAIT`); blocks fitted
    guide: BlockFit
    guide_halfwidth: jax.Array
    guide_stale: jax.Array
    guide_wait: jax.Array
    n_guide_fits: jax.Array
    # brackets a held segment renewed (`_renew`)
    n_renewals: jax.Array

    #: leaves at the end of the state that a checkpoint of an earlier layout lacks
    appended_leaves: ClassVar[int] = 17


def _chain_dofs(u0_next, history, bonds, tables, config, forces=False, fit=None):
    """evaluate(u_free) for newmark_step, with the edge block at u0_next; `forces`
    (static): and every polymer's force [w, n] (pN) as its fourth item. With a `fit`
    (`held.BlockFit`) the blocks' polymer forces are the fit's (bonds held)."""

    def evaluate_free(u_free):
        u = jnp.concatenate([u0_next[None], u_free])
        if fit is not None:
            return assemble(u, history, *fit_force(fit, u), config.fibril)
        return evaluate(u, history, bonds, tables, config)[: 4 if forces else 3]

    fib = config.fibril

    def trust(u_free, du):
        # as in the quasistatic Newton, no update moves a strain by more than a quarter
        # tooth, but only for springs near or past yield, where the law softens: an
        # elastic chain ringing at steps far above 1/ω needs full Newton updates
        d_full = jnp.concatenate([jnp.zeros((1,), du.dtype), du])
        u = jnp.concatenate([u0_next[None], u_free])
        eps = strains(u, fib)
        d_eps = jnp.abs(d_full[:-1] - d_full[1:]) / fib.block_length
        near = (jnp.abs(eps) + d_eps >= 0.9 * fib.yield_strain) | (
            history.max_strain >= fib.yield_strain
        )
        d_eps = jnp.max(jnp.where(near, d_eps, 0.0))
        return jnp.minimum(1.0, 0.25 * fib.tooth / jnp.maximum(d_eps, 1e-300))

    return evaluate_free, trust


def kinetic_energy(v, config):
    """Σ_{i>=1} m v_i² / 2 (pN·nm); the edge block's is imposed and constant."""
    return 0.5 * config.fibril.block_mass * jnp.sum(v[1:] ** 2)


def init_from_quasistatic(qs: QSState, tables: BondTables, config) -> DynState:
    """Continue dynamically from a quasistatic state: displacements, bonds and spring
    history as they are, velocities from the last accepted quasistatic step, and the
    accelerations of the residual forces there (zero up to the Newton tolerance)."""
    n = config.fibril.n_blocks
    dtype = qs.u.dtype
    p = config.dynamic
    r, _, (lower, diag, upper), _ = evaluate(qs.u, qs.history, qs.bonds, tables, config)
    acc = jnp.concatenate([jnp.zeros((1,), dtype), r / config.fibril.block_mass])
    velocity = qs.velocity.at[0].set(config.loading.speed)
    if p.mode == "dynamic":
        # a run that starts dynamic starts smoothly: the free blocks get the velocities
        # of the quasistatic response to the edge's motion, J v = -(∂R/∂u_0) v_0,
        # instead of a jerk that would leave the whole chain ringing
        fib = config.fibril
        first = jax.tree.map(lambda a: a[:1], qs.history)
        k0 = fib.area * spring_tangent(strains(qs.u, fib)[:1], first, fib) / fib.block_length
        rhs = jnp.zeros((n - 1,), dtype).at[0].set(-k0[0] * config.loading.speed)
        v_free = jax.lax.linalg.tridiagonal_solve(lower, diag, upper, rhs[:, None])[:, 0]
        velocity = velocity.at[1:].set(v_free)
    return DynState(
        t=qs.t,
        u=qs.u,
        velocity=velocity,
        acceleration=acc,
        u_peak=qs.u,
        dt=jnp.asarray(p.dt_initial, dtype),
        bonds=qs.bonds,
        history=qs.history,
        external_work=qs.external_work,
        reaction=qs.reaction,
        dissipated_polymers=qs.dissipated_polymers,
        dissipated_relaxation=qs.dissipated_relaxation,
        n_attached=qs.n_attached,
        block_detach_time=qs.block_detach_time,
        t_switch=qs.t,
        t_break=jnp.asarray(jnp.nan, dtype),
        # a runaway crack is followed to full detachment (or the end of loading)
        t_end=jnp.where(
            qs.result == RESULTS.runaway,
            config.loading.duration,
            config.loading.duration
            if p.max_duration is None
            else jnp.minimum(qs.t + p.max_duration, config.loading.duration),
        ),
        relaxed=jnp.asarray(False),
        in_equilibrium=jnp.asarray(False),
        t_jump=qs.t,
        n_equilibrium=jnp.asarray(0, jnp.int32),
        held_halfwidth=jnp.full((n,), 10.0 * p.displacement_step, dtype),
        held_skip=jnp.asarray(0, jnp.int32),
        n_held=jnp.asarray(0, jnp.int32),
        n_segments=jnp.asarray(0, jnp.int32),
        held_events=jnp.asarray(0, jnp.int32),
        guide=BlockFit(qs.u, qs.u, jnp.zeros((DEGREE + 1, n), dtype)),
        guide_halfwidth=jnp.full((n,), 10.0 * p.displacement_step, dtype),
        guide_stale=jnp.ones((n,), bool),
        guide_wait=jnp.asarray(0, jnp.int32),
        n_guide_fits=jnp.asarray(0, jnp.int32),
        n_renewals=jnp.asarray(0, jnp.int32),
        n_iter=jnp.asarray(0, jnp.int32),
        **fresh_tally(6, dtype),
        n_out=jnp.asarray(0, jnp.int32),
        t_out=qs.t - 2 * p.output_interval,  # the first accepted step is recorded
        dt_out=jnp.asarray(p.output_interval, dtype),
        out=empty_outputs(p.output_rows, n, dtype),
    )


def running(state: DynState, config):
    return (state.t < state.t_end) & (state.n_attached > 0) & (state.result == RESULTS.successful)


#: the fraction of its tightest allowance the next step aims at (`step_control.predictive_dt`)
SAFETY = 0.9


class NewmarkTrial(eqx.Module):
    """A Newmark trial step of the chain to t1, edge block included."""

    u: jax.Array  # [n] nm
    velocity: jax.Array  # [n] nm/s
    acceleration: jax.Array  # [n] nm/s² (block 0: 0)
    converged: jax.Array
    iterations: jax.Array
    worst: jax.Array  # the free dof of the largest residual (block worst + 1)
    # of an equilibrium step, -dR/du at u (the Newton scheme's; None for the other)
    tangent: tuple | None
    # [w, n] pN, every polymer's force at u from Newton's last evaluation, for the
    # step's kinetics (the Newton scheme's; None for the other)
    polymer_force: jax.Array | None
    # the state's guide fields after the trial's refits (`_guide`; {} without guide)
    guide: dict


def relaxing(config) -> bool:
    """Whether the dynamic phase may follow the chain by equilibrium steps
    (`DynamicParams.relax_transits`; the Newton scheme only: the predictor-corrector
    iteration divides by the mass)."""
    p = config.dynamic
    return p.relax_transits is not None and p.scheme == "newton"


def _newmark_trial(
    state: DynState, tables: BondTables, config, t1, fit=None, guided=False
) -> NewmarkTrial:
    """The Newmark step (A2.2-A2.3) of the free blocks to t1, the edge at u_0 = v_0 t1;
    where `state.relaxed`, the equilibrium there instead (Newton with no inertia): the
    velocities are then the step's mean ones (zero for a step from a moving state, whose
    motion the step's account books as relaxation), the accelerations zero. With a `fit`
    (a held segment's), the polymer forces are the fit's and none comes back. `guided`
    (static): Newton starts from the guide fits' solution (`_guide`)."""
    p, load, fib = config.dynamic, config.loading, config.fibril
    u0_next = load.speed * t1
    newton = p.scheme == "newton" and fit is None
    evaluate_free, trust = _chain_dofs(
        u0_next, state.history, state.bonds, tables, config, forces=newton, fit=fit
    )
    # Newton starts from the chain translated with the edge: near the answer for slow
    # motion, and not thrown off by the aliased accelerations of ringing at steps above
    # 1/ω (the constant-acceleration predictor can land Newton on a spurious, buckled
    # branch of the spring law there); at steps that resolve the chain's fastest mode,
    # Δt ω_max < 0.2 with ω_max = 2 sqrt(k/m) (a fibril's recoil), it starts from that
    # predictor, which is then within O(Δt³) of the answer (1.2 iterations a step after
    # the paper-scale failure instead of 2)
    dt = t1 - state.t
    translated = state.u[1:] + (u0_next - state.u[0])
    predicted = state.u[1:] + dt * state.velocity[1:] + 0.5 * dt**2 * state.acceleration[1:]
    resolved = dt * 2.0 * jnp.sqrt(fib.stiffness / fib.block_mass) < 0.2
    guess = jnp.where(resolved, predicted, translated)
    relax = relaxing(config)
    if relax:
        # an equilibrium step from an equilibrium goes on with the last one's motion
        at_rest = state.relaxed & state.in_equilibrium
        guess = jnp.where(state.relaxed, jnp.where(at_rest, predicted, translated), guess)
    mass = jnp.where(state.relaxed, 0.0, fib.block_mass) if relax else fib.block_mass
    refine, guide = None, {}
    if guided and newton and guide_on(config):
        refine, guide = _guide(state, tables, config, u0_next, guess, dt, mass, trust)
    sol = newmark_step(
        evaluate_free,
        state.u[1:],
        state.velocity[1:],
        state.acceleration[1:],
        t1 - state.t,
        mass,
        p,
        trust=trust,
        guess=guess,
        refine=refine,
    )
    uf, vf, af = sol.u, sol.velocity, sol.acceleration
    if relax:
        mean = jnp.where(state.in_equilibrium, (uf - state.u[1:]) / dt, 0.0)
        vf = jnp.where(state.relaxed, mean, vf)
        af = jnp.where(state.relaxed, 0.0, af)
    return NewmarkTrial(
        u=jnp.concatenate([u0_next[None], uf]),
        velocity=jnp.concatenate([jnp.full((1,), load.speed, uf.dtype), vf]),
        acceleration=jnp.concatenate([jnp.zeros((1,), uf.dtype), af]),
        converged=sol.converged,
        iterations=sol.iterations,
        worst=sol.worst,
        tangent=sol.tangent if relax else None,
        polymer_force=sol.extra[0] if newton else None,
        guide=guide,
    )


def _motion_used(state: DynState, nm: NewmarkTrial, trial, dt, config):
    """(the largest fraction of a motion allowance the step used, scaled to ~ Δt, and
    with the rate integrals' trapezoid correction; whether the motion was too coarse).
    An equilibrium step from a moving state is not held to the motion allowances: the
    distance from the ringing chain to its equilibrium does not shrink with the step."""
    p, fib = config.dynamic, config.fibril
    # a step that touches the non-smooth part of a spring's law, |ε| >= (1 - δ) ε_y
    # (yield, the saw-tooth with teeth of 0.02 above it, the reloading point ε_max
    # of a yielded spring, buckling at -ε_y), moves that spring's strain by at most
    # `strain_step`; below it the law is smooth (the elastic line) and the spring is
    # resolved through the block motion; a broken spring carries nothing
    eps0, eps1 = strains(state.u, fib), strains(nm.u, fib)
    eps_near = (1.0 - p.switch_margin) * fib.yield_strain
    near_yield = (jnp.maximum(eps0, eps1) >= eps_near) | (
        (jnp.minimum(eps0, eps1) <= -eps_near) & ~state.history.buckled
    )
    d_eps = jnp.max(jnp.where(near_yield & ~state.history.broken, jnp.abs(eps1 - eps0), 0.0))
    d_u = jnp.max(jnp.abs(nm.u[1:] - state.u[1:]))
    # motion scales with Δt, so the next step is sized from it rather than by halving
    used = jnp.maximum(d_eps / p.strain_step, d_u / p.displacement_step)
    a0, a1 = state.acceleration[1:], nm.acceleration[1:]
    error = jnp.max(local_error(a0, a1, dt, p)) / p.local_error_tol
    if relaxing(config):
        used = jnp.where(state.relaxed & ~state.in_equilibrium, 0.0, used)
        error = jnp.where(state.relaxed, 0.0, error)
    used = jnp.maximum(used, error)
    used = jnp.where(jnp.isfinite(used), used, jnp.inf)
    coarse_motion = used > 1.0
    # the rate integrals' trapezoid correction grows as Δt²: the next step is sized from
    # it too, so that it lands near `integration_tol` instead of cycling through halvings
    # (a step over it is rejected by the kinetics rules, as `coarse_integral`)
    if trial is not None:  # a held step has none: its segment's catch-up is bounded
        used = jnp.maximum(
            used,
            jnp.sqrt(jnp.maximum(trial.integration_error, 0.0) / config.solver.integration_tol),
        )
    return jnp.where(jnp.isfinite(used), used, jnp.inf), coarse_motion


def _buckling_release(u1, before: SpringHistory, after: SpringHistory, config):
    """The change of acceleration (nm/s²) as the history's update takes a buckled
    spring's compressive force away at u1: the next Newmark step must start from the
    acceleration of the forces that act, or it books the force lost as work done over
    half a step (at paper scale 1e4 pN·nm a buckling)."""
    fib = config.fibril
    ds = spring_forces(u1, after, fib) - spring_forces(u1, before, fib)
    zero = jnp.zeros((1,), ds.dtype)
    net = jnp.concatenate([zero, ds]) - jnp.concatenate([ds, zero])  # Δs_{i-1} - Δs_i
    return (net / fib.block_mass).at[0].set(0.0)


def _landing(state: DynState, u1, dt, config):
    """(the step (s) that ends `jump_tol`/2 past the earliest jump of a spring's law that
    the trial step from `state` to `u1` passed by more than `jump_tol`, inf where none
    did; whether it passed one at all; the step that ends `jump_tol`/2 short of the
    earliest such jump that it began more than `jump_tol` from, 0 where none). Strain
    moves about linearly within a step, so the retried step lands near there; one that
    stops short of the jump is accepted, and its successor crosses it by less."""
    tol, fib = config.dynamic.jump_tol, config.fibril
    past, travelled = law_jumps(strains(state.u, fib), strains(u1, fib), state.history, fib)
    reach = travelled - past  # the strain to the jump
    scale = jnp.maximum(travelled, 1e-300)
    land = dt * jnp.min(jnp.where(past > tol, (reach + 0.5 * tol) / scale, jnp.inf))
    far = (past > tol) & (reach > tol)
    short = dt * jnp.min(jnp.where(far, (reach - 0.5 * tol) / scale, jnp.inf))
    return land, jnp.any(past > 0.0), jnp.where(jnp.isfinite(short), short, 0.0)


def _next_dt(dt, used, converged, accepted, land, p: DynamicParams, dt_max):
    """The next trial step (s): sized from the allowance the step used
    (`step_control.predictive_dt`), at most `dt_max`, and no longer than `land` after a
    step rejected for passing a jump of a spring's law (nor than `dt_max`: an equilibrium
    step handed back lands with a Newmark step)."""
    sized = predictive_dt(
        dt,
        jnp.where(converged, used, 0.0),  # an unconverged step says nothing: halve
        accepted,
        dt_max,
        growth=p.growth,
        safety=SAFETY,
        dt_min=p.dt_min,
        floor_accepted=True,
    )
    # a rejection for the jump alone (`used` <= 1) would only halve: go to the jump
    landed = jnp.maximum(jnp.minimum(land, jnp.where(used > 1.0, sized, jnp.inf)), p.dt_min)
    return jnp.minimum(jnp.where(~accepted & (land < dt), landed, sized), dt_max)


def _phase_end(state: DynState, accepted, history, att_block, t1, p: DynamicParams):
    """(t_break, t_end): the first spring failure, and where the phase ends (s)."""
    broke_now = (
        accepted & jnp.any(history.broken & ~state.history.broken) & jnp.isnan(state.t_break)
    )
    t_break = jnp.where(broke_now, t1, state.t_break)
    t_end = jnp.where(broke_now, jnp.minimum(state.t_end, t1 + p.settle_time), state.t_end)
    # the interface has started to fail: the failure mode is decided (failure maps)
    detached_now = accepted & jnp.any((att_block == 0) & jnp.isnan(state.block_detach_time))
    t_end = jnp.where(p.stop_at_detachment & detached_now, jnp.minimum(t_end, t1), t_end)
    return t_break, t_end


def _loading(u, u_peak, config):
    """[n] bool: the blocks at displacements u [n] that load their polymers. A block loads
    unless it has retreated by more than `unload_hysteresis` from its largest
    displacement `u_peak` [n]: the ringing that every rupture sets off (1e-5 nm) must not
    freeze the rate integrals every other step. Unloading, its rate integrals stand still."""
    return u > u_peak - config.dynamic.unload_hysteresis


def _kinetics(state: DynState, nm: NewmarkTrial, tables, config, dt, boundaries):
    """The bond kinetics of the trial step to `nm.u` (`stepping.kinetics_trial`)."""
    u1 = nm.u
    loading = _loading(u1, state.u_peak, config)
    if relaxing(config):  # between equilibria, as in the quasistatic solver: moving forward
        loading = jnp.where(state.relaxed & state.in_equilibrium, u1 > state.u, loading)
    # Newton's last evaluation was at u1: its polymer forces spare the kinetics a WLC pass
    return kinetics_trial(
        state.bonds,
        tables,
        config,
        u1,
        dt,
        loading,
        polymer_force=nm.polymer_force,
        boundaries=boundaries,
    )


def _row(
    state: DynState,
    write,
    t1,
    u1,
    velocity,
    bonds,
    history,
    tables,
    config,
    force,
    attached,
    **account,
):
    """The output fields after a trial step to t1 (s), u1 [n]: the row written where
    `write`, its energy account (evaluated only then) from the step's work and
    dissipation (`account`: `energy_account`'s keywords), the buffer thinned when full,
    and the time of the last row. Shared by the full and the held steps, which give each
    block's polymer force at u1 (`force() -> [n]` pN, evaluated only then; None: summed
    over every polymer) and its attached polymers (`attached` [n], `bonds`')."""
    p = config.dynamic

    def energy():
        return energy_account(
            u1, history, bonds, tables, config, kinetic=kinetic_energy(velocity, config), **account
        )

    recorded = record_if_due(
        state,
        write,
        energy,
        t1,
        u1,
        bonds,
        history,
        tables,
        config,
        MODE_DYNAMIC,
        force=force,
        attached=attached,
    )
    return {
        **_thin_when_full(recorded["out"], recorded["n_out"], state.dt_out, p.output_rows),
        "t_out": jnp.where(write, t1, state.t_out),
    }


def _result(state: DynState, nm: NewmarkTrial, converged, finite, at_floor, t1, config):
    """`result`, `fail_time`, `fail_block` after a trial step (`stepping.conclude`): a
    diverging corrector ends in inf, a failure to converge, not a NaN; an equilibrium step
    that fails hands the chain back to Newmark steps instead."""
    u1 = nm.u
    outcomes = [
        (converged & ~finite & at_floor & ~state.relaxed, RESULTS.nonfinite),
        (~converged & at_floor & ~state.relaxed, RESULTS.not_converged),
        (state.n_trials + 1 >= config.dynamic.max_steps, RESULTS.max_trials_reached),
    ]
    bad_block = jnp.where(
        jnp.all(jnp.isfinite(u1)), (nm.worst + 1).astype(jnp.int32), jnp.argmax(~jnp.isfinite(u1))
    ).astype(jnp.int32)
    return conclude(state, outcomes, t1, bad_block)


def step(state: DynState, tables: BondTables, config, boundaries=False) -> DynState:
    """One Newmark trial step with the quasistatic solver's event rules. `boundaries`
    (static): the events carry the derivatives' moving-boundary terms."""
    p = config.dynamic
    # the steps are the controller's: they carry no derivative (MODEL.md, "Derivatives")
    t1 = jax.lax.stop_gradient(jnp.minimum(state.t + state.dt, state.t_end))
    dt = t1 - state.t
    # the tangent runs start Newton as it always starts: a fit's solution would carry the
    # fit's derivatives into the start point (its brackets are the controller's choice)
    nm = _newmark_trial(state, tables, config, t1, guided=not boundaries)
    u1, converged = nm.u, nm.converged
    kt = _kinetics(state, nm, tables, config, dt, boundaries)
    trial = kt.trial
    used, coarse_motion = _motion_used(state, nm, trial, dt, config)
    at_floor = dt <= p.dt_min * (1 + 1e-9)
    finite = jnp.all(jnp.isfinite(u1)) & trial.finite
    # a step that passed a jump of a spring's law by more than `jump_tol` is retried
    land, crossed, short = _landing(state, u1, dt, config)
    land = jnp.where(converged & finite, land, jnp.inf)
    passed = land < dt
    coarse_motion = coarse_motion | passed
    ok = converged & finite & (~(kt.verdicts.too_coarse | coarse_motion) | at_floor)
    # an equilibrium step that would pass a jump of a spring's law it began more than
    # `jump_tol` from is retried, still an equilibrium, to end `jump_tol`/2 short of it:
    # the chain approaches a jump at rest, and an equilibrium can snap far past it (a
    # spring reaching yield), so that Newmark steps handed the chain there would march
    # in steps of `dt_max` for milliseconds. One that fails, or began within `jump_tol`
    # of the jump, hands the chain back to Newmark steps, which cross it
    landing = state.relaxed & passed & (short > p.dt_min)
    leave = state.relaxed & (~converged | ~finite | (passed & ~landing))
    ok = ok & ~leave

    acc = account_step(state, kt, tables, config, u1, t1, ok, boundaries=boundaries)
    n_att = jnp.sum(acc.attached_per_block, dtype=jnp.int32)
    t_break, t_end = _phase_end(state, ok, acc.history, acc.attached_per_block, t1, p)
    relax = _relaxation(state, nm, trial, tables, config, ok)

    # one row per output_interval at most, and one per step where steps are longer
    t_next = state.t_out + state.dt_out
    ended = (t1 >= t_end) | (n_att == 0)
    write = ok & ((t1 >= t_next * (1 - 1e-15)) | ended)
    # the row's polymer forces: Newton's last evaluation, at u1, with the events applied
    force = None
    if nm.polymer_force is not None:

        def force():
            return settled_block_force(
                nm.polymer_force, state.bonds, trial, u1, tables, config.polymer
            )

    row = _row(
        state,
        write,
        t1,
        u1,
        nm.velocity,
        acc.bonds,
        acc.history,
        tables,
        config,
        force,
        acc.attached_per_block,
        external_work=acc.external_work,
        dissipated_polymers=acc.dissipated_polymers,
        dissipated_relaxation=relax["dissipated_relaxation"],
    )
    new = accept(
        state,
        ok,
        t=t1,
        u=u1,
        velocity=nm.velocity,
        acceleration=nm.acceleration + _buckling_release(u1, state.history, acc.history, config),
        # at rest, the loading flag compares with the last equilibrium (above)
        u_peak=jnp.where(relax["in_equilibrium"], u1, jnp.maximum(state.u_peak, u1)),
        history=acc.history,
        external_work=acc.external_work,
        reaction=acc.reaction,
        dissipated_polymers=acc.dissipated_polymers,
        n_attached=n_att,
    )
    causes = [~converged, kt.verdicts.bad_event, trial.double_event, trial.deferred]
    hand = _hand_over(state, ok, leave, passed, crossed, acc.history, t_break, t1, config)
    guide = nm.guide and _update_guide(nm.guide, state.bonds, acc.bonds, trial, ok, tables, config)
    # the next step's cap is its own mode's: the quasistatic solver's between equilibria
    dt_max = jnp.where(hand["relaxed"], dt_cap(config), p.dt_max) if hand else p.dt_max
    return dataclasses.replace(
        new,
        dt=_next_dt(dt, used, converged, ok, jnp.where(landing, short, land), p, dt_max),
        **relax,
        **hand,
        bonds=acc.bonds,
        block_detach_time=detach_times(state, ok, acc.attached_per_block, t1),
        t_break=t_break,
        t_end=t_end,
        n_iter=state.n_iter + nm.iterations,
        **tally(state, ok, causes + [kt.verdicts.coarse_integral, coarse_motion]),
        **_result(state, nm, converged, finite, at_floor, t1, config),
        **row,
        **guide,
    )


def _relaxation(state: DynState, nm: NewmarkTrial, trial, tables, config, accepted) -> dict:
    """What an accepted equilibrium step books and leaves: `dissipated_relaxation` gains,
    from a moving state, its kinetic energy and, to second order, its elastic energy
    above the equilibrium, K + ½ r·(-J)⁻¹ r with r = m a the unbalanced forces (what the
    undamped chain would have kept ringing with), and at every such step the energy its
    ruptures give up as the chain settles (`quasistatic.relaxation`); `in_equilibrium`
    (the state is an equilibrium)."""
    fib = config.fibril
    if not relaxing(config):
        return {
            "dissipated_relaxation": state.dissipated_relaxation,
            "in_equilibrium": jnp.asarray(False),
        }

    def booked():
        jacobian = tuple(-t for t in nm.tangent)  # J, the tangent of the step's equilibrium
        ringing, _ = released_energy(fib.block_mass * state.acceleration[1:], jacobian)
        entry = kinetic_energy(state.velocity, config) + ringing
        settling, _ = relaxation(trial, tables, jacobian, fib.n_blocks)
        return jnp.where(state.in_equilibrium, 0.0, entry) + settling

    step_relaxed = accepted & state.relaxed
    # evaluated at the equilibrium steps alone (two tridiagonal solves and the event
    # slots' sums: a few percent of a Newmark step otherwise)
    gained = jax.lax.cond(step_relaxed, booked, lambda: jnp.zeros_like(state.dissipated_relaxation))
    return {
        "dissipated_relaxation": state.dissipated_relaxation + gained,
        "in_equilibrium": jnp.where(accepted, state.relaxed, state.in_equilibrium),
    }


def _hand_over(
    state: DynState, accepted, leave, passed, crossed, history, t_break, t1, config
) -> dict:
    """Whether the next trial is an equilibrium step (`relax_transits`), and the time of
    the last jump of a spring's law. Newmark steps hand over once a spring has yielded
    (the approach to yield and the recoil after a failure stay dynamic, as the paper's
    switch has it) and `relax_transits` transit times have passed since the last jump; an
    equilibrium step hands back when it fails or began within `jump_tol` of a jump it
    would pass (`leave`; farther, it is retried short of the jump: `landing`), or when it
    crossed one. Handed back at a jump it would pass (`passed`), the window counts from
    the end of that trial step, by which the jump was due, or from the crossing if that
    comes first: Newmark steps that stop short of the jump do not hand over again."""
    if not relaxing(config):
        return {}
    p, fib = config.dynamic, config.fibril
    # handed back, the chain is followed dynamically across the jump ahead and beyond
    due = jnp.where(passed, t1, state.t)
    t_jump = jnp.where(leave, due, jnp.where(accepted & crossed, t1, state.t_jump))
    yielded = jnp.any((history.max_strain > fib.yield_strain) & ~history.broken)
    settled = t1 - t_jump >= p.relax_transits * fib.transit_time
    start = accepted & ~crossed & yielded & jnp.isnan(t_break) & settled
    # an equilibrium step rejected by the kinetics' rules alone tries again, shorter
    stay = ~leave & ~(accepted & crossed)
    return {
        "relaxed": jnp.where(state.relaxed, stay, start),
        "t_jump": t_jump,
        "n_equilibrium": state.n_equilibrium + (accepted & state.relaxed),
    }


def _thin_when_full(out, n_out, dt_out, rows: int) -> dict:
    """A full output buffer keeps its first row and every other later one, ending at the
    newest, and the output interval doubles: a long dynamic phase (the fibril's failure
    comes milliseconds after the switch) keeps its whole history, its end included, at a
    coarser spacing, instead of losing its last rows."""
    newest = rows - 1 - 2 * jnp.arange(rows // 2 - 1)[::-1]  # ..., rows - 3, rows - 1
    keep = jnp.concatenate([jnp.zeros((1,), newest.dtype), newest])

    def thin(o):
        return jax.tree.map(lambda a: jnp.zeros_like(a).at[: keep.size].set(a[keep]), o)

    full = n_out >= rows
    return {
        "out": jax.lax.cond(full, thin, lambda o: o, out),
        "n_out": jnp.where(full, keep.size, n_out).astype(n_out.dtype),
        "dt_out": jnp.where(full, 2 * dt_out, dt_out),
    }


# --------------------------------------------------------------------------
# held segments: Newmark steps with the bonds held (`DynamicParams.held_rtol`, `held.py`)

#: a held segment starts only where the bonds can be held for this many of its steps,
#: and one that took fewer leaves the next `HELD_SKIP` trials to full steps
HELD_MIN_STEPS = 8
HELD_SKIP = 16
#: fits of a segment at most (each block's half-width shrunk to meet its tolerance)
FIT_TRIES = 4


def held_on(config) -> bool:
    """Whether Newmark steps may run in held segments (`DynamicParams.held_rtol`; the
    Newton scheme's, whose equations the fit enters)."""
    p = config.dynamic
    return p.held_rtol is not None and p.scheme == "newton"


def _fit_held(state: DynState, tables, config):
    """(the segment's `BlockFit`, whether every block's error is within `held_rtol` of the
    force scale (the springs' largest force), the half-widths for the next segment, the
    polymers' forces at the brackets' ends [2, M] (`held.fit_blocks`)). A block over it
    is fitted again on a shrunk bracket, `FIT_TRIES` fits at most (`held.refit`: its
    polymers alone are evaluated again)."""
    p = config.dynamic
    scale = jnp.max(jnp.abs(spring_forces(state.u, state.history, config.fibril)))
    tol = p.held_rtol * jnp.maximum(scale, 1.0)
    u, v, first = state.u, state.velocity, state.held_halfwidth
    fit, err, ends = fit_blocks(u, v, first, state.bonds, tables, config.polymer)
    miss = err > tol
    again = refit(
        fit,
        miss,
        u,
        v,
        jnp.where(miss, first * resize(err, tol, 0.1, 0.9), first),
        state.bonds,
        tables,
        config.polymer,
        tol,
        FIT_TRIES - 1,
        u.shape[0],
        err=err,
        ends=ends.reshape((2,) + tables.shape),
    )
    # the blocks fitted once get their next half-width here, those fitted again in `refit`
    halfwidth = jnp.where(miss, again.halfwidth, first * resize(err, tol, 0.5, 2.0))
    return again.fit, jnp.all(again.err <= tol), halfwidth, again.ends.reshape(2, -1)


def _held_step(state: DynState, fit: BlockFit, energy, t_stop, att_block, tables, config):
    """One Newmark trial step with the bonds held: `step` with the blocks' polymer forces
    from `fit` and no kinetics (the segment's catch-up does them), ending at `t_stop` at
    the latest; `energy` [n] (pN·nm) is each block's polymers' stored energy at
    `state.u`. (the state; whether the step stayed on the fit's brackets: one that left
    them is dropped, uncounted; the blocks it took off them [n]; `energy` after it.)"""
    p, fib = config.dynamic, config.fibril
    t1 = jax.lax.stop_gradient(jnp.minimum(jnp.minimum(state.t + state.dt, state.t_end), t_stop))
    dt = t1 - state.t
    nm = _newmark_trial(state, None, config, t1, fit)
    u1, converged = nm.u, nm.converged
    off = off_bracket(fit, u1)
    on = ~jnp.any(off)
    used, coarse_motion = _motion_used(state, nm, None, dt, config)
    at_floor = dt <= p.dt_min * (1 + 1e-9)
    finite = jnp.all(jnp.isfinite(u1))
    land, crossed, _ = _landing(state, u1, dt, config)
    land = jnp.where(converged & finite, land, jnp.inf)
    coarse_motion = coarse_motion | (land < dt)
    ok = converged & finite & (~coarse_motion | at_floor) & on

    history = update_history(strains(u1, fib), state.history, fib)
    force = fit_force(fit, u1)[0]
    f0 = force[0]  # the edge block's polymers, held
    # the bonds held, the polymers' stored energy changes by the fit's work alone (within
    # `held_rtol` of the force scale times the motion): a row costs no pass over them
    energy1 = energy + fit_work(fit, state.u, u1)

    def reaction(h):  # R = s_0 + F_p,0
        return spring_forces(u1[:2], jax.tree.map(lambda a: a[:1], h), fib)[0] + f0

    work = state.external_work + 0.5 * (state.reaction + reaction(state.history)) * (
        u1[0] - state.u[0]
    )
    t_break, t_end = _phase_end(state, ok, history, att_block, t1, p)
    # a row reads no rate integral: the held bonds give its counts and crack exactly, the
    # fit its forces and energy
    write = ok & ((t1 >= (state.t_out + state.dt_out) * (1 - 1e-15)) | (t1 >= t_end))
    row = _row(
        state,
        write,
        t1,
        u1,
        nm.velocity,
        state.bonds,
        history,
        tables,
        config,
        lambda: force,
        att_block,  # the bonds held
        external_work=work,
        dissipated_polymers=state.dissipated_polymers,
        dissipated_relaxation=state.dissipated_relaxation,
        stored_polymers=jnp.sum(energy1),
    )
    new = accept(
        state,
        ok,
        t=t1,
        u=u1,
        velocity=nm.velocity,
        acceleration=nm.acceleration + _buckling_release(u1, state.history, history, config),
        u_peak=jnp.maximum(state.u_peak, u1),
        history=history,
        external_work=work,
        reaction=reaction(history),
        in_equilibrium=jnp.asarray(False),
    )
    no = jnp.asarray(False)
    hand = _hand_over(state, ok, no, land < dt, crossed, history, t_break, t1, config)
    dt_max = jnp.where(hand["relaxed"], dt_cap(config), p.dt_max) if hand else p.dt_max
    counted = {
        **tally(state, ok, [~converged, no, no, no, no, coarse_motion]),
        **_result(state, nm, converged, finite, at_floor, t1, config),  # never relaxed here
        "n_iter": state.n_iter + nm.iterations,
        "n_held": state.n_held + ok,
    }
    # a step off the brackets is the fit's limit, not a trial: the segment ends before it
    counted = {k: jnp.where(on, v, getattr(state, k)) for k, v in counted.items()}
    return (
        dataclasses.replace(
            new,
            dt=jnp.where(on, _next_dt(dt, used, converged, ok, land, p, dt_max), state.dt),
            **hand,
            t_break=t_break,
            t_end=t_end,
            **counted,
            **row,
        ),
        on,
        off,
        jnp.where(ok, energy1, energy),
    )


def _catch_up(start: DynState, end: DynState, tables, config, boundaries) -> DynState:
    """`end`, a held segment's last state, with the bonds advanced from `start`'s over the
    whole segment by one trapezoid (`kinetics_trial`, the loading flags of one step from
    `start`); its events (none, by the hold's bound, `held_events` counts any) committed,
    and the reaction after them (the segment's steps wrote its output rows)."""
    dt = end.t - start.t
    moved = dt > 0.0
    loading = _loading(end.u, start.u_peak, config)
    kt = kinetics_trial(
        start.bonds, tables, config, end.u, dt, loading, u0=start.u, boundaries=boundaries
    )
    ok = after_reads(moved, kt.trial)
    bonds = commit(start.bonds, kt.trial, tables, end.t, ok, dt, boundaries)
    att = attached_per_block(bonds, tables)
    n_att = jnp.sum(att, dtype=jnp.int32)
    dissipated = end.dissipated_polymers + jnp.where(ok, kt.trial.dissipated, 0.0)
    return dataclasses.replace(
        end,
        bonds=bonds,
        reaction=jnp.where(
            moved, reaction_force(end.u, end.history, bonds, tables, config), end.reaction
        ),
        dissipated_polymers=dissipated,
        n_attached=n_att,
        block_detach_time=detach_times(end, ok, att, end.t),
        held_events=end.held_events + jnp.where(ok, kt.trial.n_events, 0),
        **_update_guide(_guide_fields(end), start.bonds, bonds, kt.trial, ok, tables, config),
    )


class _Brackets(eqx.Module):
    """A held segment's fits and what bounds its length: the fit, each block's half-width
    for a new bracket (nm), the range each block's brackets have covered since the
    segment began [n] (nm) with its polymers' forces at the range's ends [2, w, n] (pN),
    each block's hold over that range from the segment's start [n] (s), and each block's
    polymers' stored energy at the segment's last state [n] (pN·nm)."""

    fit: BlockFit
    halfwidth: jax.Array
    lo: jax.Array
    hi: jax.Array
    ends: jax.Array
    hold: jax.Array
    energy: jax.Array


def _renew(seg: _Brackets, state: DynState, off, u_peak, tables, config) -> tuple:
    """(`seg` with new brackets for the blocks a held step took off theirs (`off` [n]), at
    most `REFIT_BLOCKS`, around their displacements in `state`; whether their fits meet
    `held_rtol`). Each such block's covered range grows to hold its new bracket, and its
    hold is bounded anew over that range from the segment's start: the rates are
    monotonic in the force, so a bound at the range's ends covers any path in it, and the
    catch-up's one trapezoid over the whole segment stays within `integration_tol`; a
    range where the block unloads from the segment start's `u_peak` [n] on (`_loading`)
    bounds nothing (`held.block_hold`)."""
    p, n = config.dynamic, state.u.shape[0]
    pick = off & (jnp.cumsum(off) <= REFIT_BLOCKS)
    (idx,) = jnp.nonzero(pick, size=REFIT_BLOCKS, fill_value=-1)
    idx = jnp.where(idx < 0, idx[0], idx)
    scale = jnp.max(jnp.abs(spring_forces(state.u, state.history, config.fibril)))
    tol = p.held_rtol * jnp.maximum(scale, 1.0)
    r = refit(
        seg.fit,
        pick,
        state.u,
        state.velocity,
        seg.halfwidth,
        state.bonds,
        tables,
        config.polymer,
        tol,
        FIT_TRIES,
        FIT_TRIES,
        err=jnp.zeros((n,), state.u.dtype),
    )
    # the renewed blocks' polymers' forces at their new brackets' ends, their columns
    # alone (a select over every block's [2, w, n] cost a quarter of a renewal)
    new = end_forces(r.fit, idx, state.bonds, tables, config.polymer)
    grown = jnp.stack([r.fit.lo[idx] < seg.lo[idx], r.fit.hi[idx] > seg.hi[idx]])  # at a refit
    ends = jnp.where(grown[:, None, :], new, seg.ends[:, :, idx])  # [2, w, K]
    tol_i = config.solver.integration_tol
    hi = jnp.maximum(seg.hi, r.fit.hi)
    frozen = ~_loading(hi[idx], u_peak[idx], config)
    hold = block_hold(ends, state.bonds, tables, config.polymer, tol_i, blocks=idx, frozen=frozen)
    seg = _Brackets(
        r.fit,
        r.halfwidth,
        jnp.minimum(seg.lo, r.fit.lo),
        hi,
        seg.ends.at[:, :, idx].set(ends),
        seg.hold.at[idx].set(hold),
        seg.energy,
    )
    return seg, jnp.all(r.err <= tol) & ~jnp.any(r.stale)


def _held_segment(state: DynState, tables, config, boundaries) -> DynState:
    """Newmark steps with the bonds held, from `state` for as long as the bonds can be
    held (half the least `held.block_hold`), the steps stay Newmark steps and the phase
    runs; a block that leaves its bracket gets a new one (`_renew`), and the segment ends
    where that fails or the next step leaves a bracket again at once; then the catch-up.
    Not cut at a chunk's end: where a segment ends must not depend on the chunking (the
    run is the same whatever its chunks). A segment that cannot start (its fit misses
    the tolerance, or the bonds cannot be held for `HELD_MIN_STEPS` steps) or ends
    within them leaves the next `HELD_SKIP` trials to full steps."""
    fit, good, halfwidth, ends = _fit_held(state, tables, config)
    tol = config.solver.integration_tol
    # a block that unloads even at its bracket's upper end unloads throughout, in the
    # steps and in the catch-up (`_loading`): its integrals stand still, and its bonds
    # bound no hold (the recoil after a failure, where the loaded bonds of the unloading
    # blocks would otherwise stop every segment from starting)
    frozen = ~_loading(fit.hi, state.u_peak, config)
    hold = block_hold(ends, state.bonds, tables, config.polymer, tol, frozen=frozen)
    energy = block_polymer_energy(state.u, state.bonds, tables, config.polymer, axis=0)
    seg = _Brackets(fit, halfwidth, fit.lo, fit.hi, ends.reshape((2,) + tables.shape), hold, energy)
    att = attached_per_block(state.bonds, tables)
    none = jnp.zeros(state.u.shape, bool)

    def t_stop(seg):
        return state.t + 0.5 * jnp.min(seg.hold)

    def going(s, seg):
        return running(s, config) & (s.t < t_stop(seg)) & ~s.relaxed

    def held_steps(c):
        s, _, _, seg = c
        s, on, off, energy = _held_step(s, seg.fit, seg.energy, t_stop(seg), att, tables, config)
        return s, on, off, eqx.tree_at(lambda b: b.energy, seg, energy)

    def brackets(c):
        s0, seg, _, k = c
        s, on, off, seg = jax.lax.while_loop(
            lambda c: c[1] & going(c[0], c[3]), held_steps, (s0, True, none, seg)
        )
        # renewed where the steps since the last renewal went somewhere
        left = ~on & going(s, seg) & (s.n_held > s0.n_held)
        seg, ok = _renew(seg, s, off & left, state.u_peak, tables, config)
        return s, seg, left & ok, k + (left & ok)

    go = good & (0.5 * jnp.min(hold) >= HELD_MIN_STEPS * state.dt)
    end, seg, _, renewed = jax.lax.while_loop(
        lambda c: c[2] & going(c[0], c[1]), brackets, (state, seg, go, jnp.asarray(0, jnp.int32))
    )
    steps = end.n_held - state.n_held
    # a segment cut short by the phase's end says nothing of the next
    short = (steps < HELD_MIN_STEPS) & running(end, config)
    caught = _catch_up(state, end, tables, config, boundaries)
    return dataclasses.replace(
        caught,
        held_halfwidth=halfwidth,
        held_skip=jnp.where(short, HELD_SKIP, 0).astype(jnp.int32),
        n_segments=state.n_segments + (steps > 0),
        n_renewals=state.n_renewals + renewed,
    )


# --------------------------------------------------------------------------
# Guide fits: Newton's start point from the blocks' fits
# --------------------------------------------------------------------------

#: of Newton's tolerances (`newton_rtol`, `newton_utol`), the share the guide fits' error
#: and their Newton take each, so that the start point they give passes Newton's test
#: with its first evaluation
GUIDE_SHARE = 0.25
#: passes of `held.refit` in a step at most (`held.REFIT_BLOCKS` blocks each): a step
#: starts from the fits only when none is stale, and one that moved many blocks off their
#: brackets (a slip's recoil) has them refitted over the next steps, not at once
GUIDE_PASSES = 2
#: where more blocks are stale than those passes fit, all blocks are fitted at once (the
#: chain settling after a slip), then not again for this many trial steps: a step that
#: moves many blocks off their brackets every time spends no more than a fraction of an
#: evaluation a step on fits it cannot use
GUIDE_WAIT = 16


def guide_on(config) -> bool:
    """Whether Newmark and equilibrium steps of at least `held_dt` start Newton from the
    guide fits (`DynamicParams.guide`; the Newton scheme's)."""
    p = config.dynamic
    return p.guide and p.scheme == "newton"


def _guide(state: DynState, tables, config, u0_next, guess, dt, mass, trust):
    """(refine, the guide fields): Newton's start point from the guide fits, for a step
    of at least `held_dt` (s). Each block's polymer force is kept as a polynomial on a
    bracket (`held.refit`, within `GUIDE_SHARE` of `newton_rtol` of the force scale), made
    anew where the block's bonds changed (`_restale`) or its start point or displacement
    left the bracket; Newton on the fits (the chain's arithmetic, no polymer evaluated)
    solves the step to `GUIDE_SHARE` of the tolerances, and its solution, where it
    converged on the brackets, is the start of Newton on every polymer. That Newton then
    needs no update where the fits are within their tolerance (one evaluation of every
    polymer, at the start point, for the test, the tangent and the kinetics, instead of
    three): the step is solved to the same test, from another start."""
    p, fib = config.dynamic, config.fibril
    use = dt >= p.held_dt
    start = jnp.concatenate([u0_next[None], guess])
    stale = state.guide_stale | off_bracket(state.guide, start) | off_bracket(state.guide, state.u)
    scale = jnp.maximum(jnp.max(jnp.abs(spring_forces(state.u, state.history, fib))), 1.0)
    tol = GUIDE_SHARE * p.newton_rtol * scale
    many = jnp.sum(stale) > GUIDE_PASSES * REFIT_BLOCKS
    every = use & many & (state.guide_wait == 0)
    # (passes, not a `lax.cond` on a fit of every block: a conditional copies the bonds
    # it reads, every step, whether it runs or not)
    passes = jnp.where(every, -(-state.u.shape[0] // REFIT_BLOCKS), GUIDE_PASSES)
    again = refit(
        state.guide,
        stale & use,
        start,
        state.velocity,
        state.guide_halfwidth,
        state.bonds,
        tables,
        config.polymer,
        tol,
        FIT_TRIES,
        passes,
    )
    fit, halfwidth = again.fit, again.halfwidth
    stale = jnp.where(use, again.stale, stale)
    use = use & ~jnp.any(stale)
    evaluate_fit, _ = _chain_dofs(u0_next, state.history, None, None, config, fit=fit)

    def refine(u_pred, c, u_start):
        def solve(_):
            u, _, converged, *_ = _newton(
                evaluate_fit, u_pred, u_start, c, mass, p, trust, GUIDE_SHARE
            )
            on = ~jnp.any(off_bracket(fit, jnp.concatenate([u0_next[None], u])))
            return jnp.where(converged & on, u, u_start)

        return jax.lax.cond(use, solve, lambda _: u_start, None)

    fields = {
        "guide": fit,
        "guide_halfwidth": halfwidth,
        "guide_stale": stale,
        "guide_wait": jnp.where(every, GUIDE_WAIT, jnp.maximum(state.guide_wait - 1, 0)),
        "n_guide_fits": state.n_guide_fits + again.count,
    }
    return refine, fields


def _guide_fields(state: DynState) -> dict:
    return {
        "guide": state.guide,
        "guide_halfwidth": state.guide_halfwidth,
        "guide_stale": state.guide_stale,
        "guide_wait": state.guide_wait,
        "n_guide_fits": state.n_guide_fits,
    }


def _update_guide(
    guide: dict, before: BondState, after: BondState, trial, accepted, tables, config
):
    """The guide fields with the fits made for the bonds `after` instead of `before`, the
    bonds that `trial`'s events changed where `accepted` (`held.update`)."""
    slots = jnp.where(accepted, trial.slots, before.attached.shape[0])
    fit, stale = update(
        guide["guide"], guide["guide_stale"], before, after, slots, tables, config.polymer
    )
    return {**guide, "guide": fit, "guide_stale": stale}


def run_chunk(
    state: DynState, tables: BondTables, config, n_trials, boundaries: bool = False
) -> DynState:
    """Advance at most `n_trials` (an int or a traced integer) dynamic trial steps, or to
    the end of the phase. `boundaries` (static): the derivatives' terms (`step`)."""
    stop_at = state.n_trials + jnp.asarray(n_trials, state.n_trials.dtype)

    def cond(s):
        return running(s, config) & (s.n_trials < stop_at)

    if not held_on(config) or boundaries:
        # the tangent runs (`boundaries`) step every polymer: a segment's brackets and
        # bound are discrete choices of the controller, its forces a fit, and through a
        # yielded fibril's slips the metrics have no derivative anyway (MODEL.md)
        return jax.lax.while_loop(cond, lambda s: step(s, tables, config, boundaries), state)
    p = config.dynamic

    yield_strain = config.fibril.yield_strain

    def held(s):
        # short Newmark steps run held once a spring has yielded or failed: the fast
        # motion of its slips, its failure and the recoil. Before, the chain creeps
        # towards yield in steps of `dt_max` and its few short steps (the first after
        # the switch) gain nothing, while the approach to yield is ill-conditioned: it
        # amplifies any change (the failure instant moves by 0.1-0.4 ms, MODEL.md)
        yielded = jnp.any(s.history.max_strain > yield_strain) | jnp.any(s.history.broken)
        return yielded & ~s.relaxed & (s.dt < p.held_dt) & (s.held_skip == 0)

    def full(c):
        s = step(c[0], tables, config, boundaries)
        return dataclasses.replace(s, held_skip=jnp.maximum(s.held_skip - 1, 0)), False

    def segment(c):
        return _held_segment(c[0], tables, config, boundaries), False

    def once(s, run, when):
        # at most one: a while loop, not a `lax.cond`, whose branches would copy the
        # state's buffers (twice a step's time)
        out, _ = jax.lax.while_loop(lambda c: c[1] & cond(c[0]) & when(c[0]), run, (s, True))
        return out

    def body(s):
        # a full step unless a segment may start, then a segment if one may: one of each
        # at most, so that the runs of a vmapped batch each advance every iteration (a
        # loop of full steps would hold a run that waits to start a segment until every
        # run of the batch did); a segment that takes no step leaves the next trials to
        # full steps
        return once(once(s, full, lambda s: ~held(s)), segment, held)

    return jax.lax.while_loop(cond, body, state)
