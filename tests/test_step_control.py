"""Step control on its own (polymer/step_control.py): the kinetics verdicts on a trial
step, and the next step's size, for the quasistatic/pull and the Newmark solvers."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sbhl_jax as sb
from sbhl_jax.polymer.step_control import judge, next_dt, predictive_dt

SOL = sb.SolverParams(dt_min=1e-9, growth=1.5, safety=0.9)
CAP = 1e-3


def nxt(dt, used, accept, sol=SOL, cap=CAP):
    return float(next_dt(jnp.asarray(dt), jnp.asarray(used), jnp.asarray(accept), cap, sol))


def test_accepted_step_grows_to_fit_at_most_by_growth_and_cap():
    assert nxt(1e-5, 0.0, True) == pytest.approx(1.5e-5, rel=1e-15)  # nothing used: growth
    assert nxt(1e-5, 0.45, True) == pytest.approx(1.5e-5, rel=1e-15)  # fit 2: growth caps it
    assert nxt(1e-5, 0.75, True) == pytest.approx(1.2e-5, rel=1e-15)  # fit 0.9/0.75
    assert nxt(1e-5, 0.9, True) == pytest.approx(1e-5, rel=1e-15)  # used its safety: same step
    assert nxt(1e-5, 1.8, True) == pytest.approx(0.5e-5, rel=1e-15)  # forced: the step that fits
    assert nxt(9e-4, 0.0, True) == CAP


def test_rejected_step_shrinks_between_a_tenth_and_a_half_above_dt_min():
    assert nxt(1e-5, 0.5, False) == pytest.approx(0.5e-5, rel=1e-15)  # used says nothing: half
    assert nxt(1e-5, 1.2, False) == pytest.approx(0.5e-5, rel=1e-15)  # fit 0.75: at most half
    assert nxt(1e-5, 3.0, False) == pytest.approx(0.3e-5, rel=1e-15)  # fit 0.3
    assert nxt(1e-5, 1e6, False) == pytest.approx(1e-6, rel=1e-15)  # at least a tenth
    assert nxt(1.5e-9, 3.0, False) == SOL.dt_min
    assert nxt(1e-5, jnp.inf, False) == pytest.approx(1e-6, rel=1e-15)


def test_halving_grows_by_growth_and_halves():
    halving = sb.SolverParams(dt_min=1e-9, step_control="halving")
    for used in (0.0, 0.95, 5.0):  # the used fraction plays no part
        assert nxt(1e-5, used, True, halving) == pytest.approx(1.5e-5, rel=1e-15)
        assert nxt(1e-5, used, False, halving) == pytest.approx(0.5e-5, rel=1e-15)
    assert nxt(1.2e-9, 1.0, False, halving) == halving.dt_min


def test_next_dt_is_predictive_dt_with_the_solver_params():
    rng = np.random.default_rng(0)
    dt = jnp.asarray(10.0 ** rng.uniform(-10, -3, 200))
    used = jnp.asarray(np.where(rng.random(200) < 0.1, 0.0, 10.0 ** rng.uniform(-3, 3, 200)))
    accept = jnp.asarray(rng.random(200) < 0.5)
    np.testing.assert_array_equal(
        next_dt(dt, used, accept, CAP, SOL),
        predictive_dt(
            dt, used, accept, CAP, growth=SOL.growth, safety=SOL.safety, dt_min=SOL.dt_min
        ),
    )


def test_dynamic_parameterisation_keeps_an_accepted_step_at_the_floor():
    """The Newmark solver's rule: the predictive rule with the accepted step's successor
    also held at dt_min or above (`floor_accepted`), bit for bit the clipped formula it
    is written as in the solver's docstring."""
    p = sb.DynamicParams()
    rng = np.random.default_rng(1)
    dt = jnp.asarray(10.0 ** rng.uniform(-18, -6, 500))
    used = jnp.asarray(10.0 ** rng.uniform(-3, 6, 500))
    converged = jnp.asarray(rng.random(500) < 0.7)
    accept = converged & jnp.asarray(rng.random(500) < 0.5)  # only a converged step is accepted

    @jax.jit
    def by_step_control(dt, used, accept, converged):
        return predictive_dt(
            dt,
            jnp.where(converged, used, 0.0),
            accept,
            p.dt_max,
            growth=p.growth,
            safety=0.9,
            dt_min=p.dt_min,
            floor_accepted=True,
        )

    @jax.jit
    def written_out(dt, used, accept, converged):
        fit = 0.9 / jnp.maximum(used, 1e-300)
        grow = jnp.clip(dt * jnp.minimum(p.growth, fit), p.dt_min, p.dt_max)
        shrink_by = jnp.where((used > 1.0) & converged, jnp.clip(fit, 0.1, 0.5), 0.5)
        return jnp.where(accept, grow, jnp.maximum(dt * shrink_by, p.dt_min))

    new = by_step_control(dt, used, accept, converged)
    np.testing.assert_array_equal(new, written_out(dt, used, accept, converged))
    assert float(jnp.min(new)) >= p.dt_min and float(jnp.max(new)) <= p.dt_max
    # a step forced at the floor (used 1e6) proposes the floor again, not less
    forced = predictive_dt(1e-18, 1e6, True, 1e-6, growth=1.5, safety=0.9, dt_min=1e-18)
    assert float(forced) < 1e-18
    floored = predictive_dt(
        1e-18, 1e6, True, 1e-6, growth=1.5, safety=0.9, dt_min=1e-18, floor_accepted=True
    )
    assert float(floored) == 1e-18


def trial(**kw):
    """The fields of a kinetics.Trial that `judge` reads, of an uneventful step."""
    base = dict(
        max_overshoot=-jnp.inf,
        released_force=0.0,
        force_before=100.0,
        integration_error=0.0,
        double_event=False,
        deferred=False,
        n_event_blocks=0,
    )
    base.update(kw)
    return types.SimpleNamespace(**{k: jnp.asarray(v) for k, v in base.items()})


def test_event_verdicts():
    sol = sb.SolverParams(event_tol=1e-3, release_tol=1e-3, integration_tol=1e-3)

    def verdicts(**kw):
        v = judge(trial(**kw), 8, sol)
        return bool(v.bad_event), bool(v.coarse_integral), bool(v.too_coarse), float(v.used)

    assert verdicts() == (False, False, False, 0.0)
    # an overshoot matters only with a large release (the 1 + ε rule), judged on the
    # total force: 0.2 pN of 100 is twice release_tol
    assert verdicts(max_overshoot=2e-3, released_force=0.2) == (True, False, True, 2.0)
    assert verdicts(max_overshoot=2e-3, released_force=0.05)[:3] == (False, False, False)
    assert verdicts(max_overshoot=5e-4, released_force=0.2) == (False, False, False, 0.0)
    # the trapezoid correction grows as Δt²: its used fraction is the square root
    assert verdicts(integration_error=4e-3) == (False, True, True, 2.0)
    assert verdicts(n_event_blocks=4)[3] == 0.5
    assert verdicts(double_event=True)[:3] == (False, False, True)
    assert verdicts(deferred=True)[:3] == (False, False, True)
    assert verdicts(integration_error=jnp.nan)[3] == np.inf  # nothing finite: too coarse
