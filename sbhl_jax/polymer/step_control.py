"""Adaptive step control shared by the pulling and chain solvers (paper A2; SPEC 7).

A trial step is judged by the bond-kinetics rules of `SolverParams` (threshold
overshoot with a large force release, a double event, events in more blocks
than the event rows hold, a coarse rate integral); the next step is sized from
how much of each allowance the last one used. A controller that predicts the
step rather than halving after the fact needs few rejections: each allowance
grows with the step in a known way (released force and event rows ~ Δt,
trapezoid correction ~ Δt²), so the used fraction says which step would have
just fitted.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..params import SolverParams
from .kinetics import Trial


class EventVerdicts(eqx.Module):
    """What the kinetics rules say of a trial step."""

    bad_event: jax.Array  # overshoot with a large force release (the 1 + ε rule)
    coarse_integral: jax.Array  # trapezoid correction of a rate integral too large
    too_coarse: jax.Array  # any rule asks for a shorter step
    used: jax.Array  # the tightest allowance's used fraction, scaled to ~ Δt (> 1: too coarse)


def judge(trial: Trial, max_event_blocks: int, sol: SolverParams) -> EventVerdicts:
    """Apply the kinetics rules to a trial step."""
    # release judged against the total polymer force: events matter through equilibrium
    overshot = trial.max_overshoot > sol.event_tol
    release = trial.released_force / (sol.release_tol * jnp.abs(trial.force_before))
    bad_event = overshot & (release > 1.0)
    coarse_integral = trial.integration_error > sol.integration_tol
    too_coarse = bad_event | trial.double_event | trial.deferred | coarse_integral
    used = jnp.maximum(
        jnp.where(overshot, release, 0.0),
        jnp.maximum(
            jnp.sqrt(jnp.maximum(trial.integration_error, 0.0) / sol.integration_tol),
            trial.n_event_blocks / max_event_blocks,
        ),
    )
    used = jnp.where(jnp.isfinite(used), used, jnp.inf)
    return EventVerdicts(bad_event, coarse_integral, too_coarse, used)


def next_dt(dt, used, accept, cap, sol: SolverParams):
    """The next trial step (s), at most `cap`.

    "predictive": `predictive_dt` with `SolverParams`' growth, safety and dt_min;
    "halving": the paper's rule, grow by `growth` and halve on rejection.
    """
    if sol.step_control == "halving":
        grown, shrunk = dt * sol.growth, 0.5 * dt
        return jnp.where(accept, jnp.minimum(grown, cap), jnp.maximum(shrunk, sol.dt_min))
    return predictive_dt(
        dt, used, accept, cap, growth=sol.growth, safety=sol.safety, dt_min=sol.dt_min
    )


def predictive_dt(dt, used, accept, cap, *, growth, safety, dt_min, floor_accepted=False):
    """The next trial step (s) after a step of `dt` that used the fraction `used` of its
    tightest allowance (scaled to ~ Δt; > 1: too coarse).

    Accepted: the step that would have used `safety` of it, at most `growth` times
    longer and at most `cap`. Rejected: 0.1-0.5 times shorter as `used` says (half
    where `used` <= 1 says nothing, e.g. a failed solve), at least `dt_min`.
    `floor_accepted`: an accepted step's successor is at least `dt_min` too (the Newmark
    solver; the quasistatic one lets a step forced at the floor propose less, and takes
    any step at or below `dt_min` as one at the floor).
    """
    fit = safety / jnp.maximum(used, 1e-300)
    grown = dt * jnp.minimum(growth, fit)
    if floor_accepted:
        grown = jnp.maximum(grown, dt_min)
    shrunk = dt * jnp.where(used > 1.0, jnp.clip(fit, 0.1, 0.5), 0.5)
    return jnp.where(accept, jnp.minimum(grown, cap), jnp.maximum(shrunk, dt_min))
