"""The result rule shared by every solver (outcome.step_result): the first failure sticks."""

import jax
import jax.numpy as jnp
import numpy as np

from sbhl_jax.outcome import RESULTS, budget_hint, step_result

S = int(RESULTS.successful)
TRUE, FALSE = jnp.asarray(True), jnp.asarray(False)


def test_no_outcome_leaves_a_successful_step_successful():
    r = step_result(jnp.asarray(S, jnp.int32), [(FALSE, RESULTS.nonfinite)])
    assert r.dtype == jnp.int32 and int(r) == S
    assert int(step_result(jnp.asarray(S, jnp.int32), [])) == S


def test_the_first_outcome_that_holds_wins():
    outcomes = [
        (FALSE, RESULTS.nonfinite),
        (TRUE, RESULTS.qs_instability),
        (TRUE, RESULTS.switched),
        (TRUE, RESULTS.max_trials_reached),
    ]
    assert int(step_result(jnp.asarray(S, jnp.int32), outcomes)) == RESULTS.qs_instability
    # priority is the order of the list, not of the codes
    swapped = [outcomes[2], outcomes[1]]
    assert int(step_result(jnp.asarray(S, jnp.int32), swapped)) == RESULTS.switched


def test_a_result_already_set_sticks():
    for previous in (RESULTS.nonfinite, RESULTS.switched, RESULTS.max_trials_reached):
        r = step_result(
            jnp.asarray(int(previous), jnp.int32),
            [(TRUE, RESULTS.qs_instability), (TRUE, RESULTS.not_converged)],
        )
        assert int(r) == previous


def test_conditions_broadcast_over_a_batch_and_trace():
    # a batch of four runs: one already failed, one hit by both outcomes, one by the
    # lower one alone, one by neither
    previous = jnp.asarray([int(RESULTS.not_converged), S, S, S], jnp.int32)
    high = jnp.asarray([True, True, False, False])
    low = jnp.asarray([True, True, True, False])

    def rule(prev, a, b):
        return step_result(prev, [(a, RESULTS.nonfinite), (b, RESULTS.output_full)])

    want = [RESULTS.not_converged, RESULTS.nonfinite, RESULTS.output_full, S]
    np.testing.assert_array_equal(rule(previous, high, low), want)
    np.testing.assert_array_equal(jax.jit(jax.vmap(rule))(previous, high, low), want)


def test_the_budget_hint_scales_the_limit_by_the_time_left_to_cover():
    """300 trial steps covered 0.1 of 0.3 s: 3x the limit, a quarter over, two digits."""
    hint = budget_hint("SolverParams.max_trials", 300, 0.1, 0.0, 0.3)
    assert hint.endswith("raise SolverParams.max_trials to about 1,200"), hint
    assert "300 trial steps reached t = 0.1 s of 0.3 s" in hint
    # from a start time other than 0 (a pull's protocol), and rounded up, never down
    assert budget_hint("k", 1000, 1.5, 1.0, 2.0).endswith("to about 2,500")
    assert budget_hint("k", 7, 0.3, 0.0, 1.0).endswith("to about 30")
    # no time covered: the knob alone, no number made up
    assert budget_hint("k", 50, 0.0, 0.0, 1.0) == "50 trial steps ran out at t = 0 s: raise k"
