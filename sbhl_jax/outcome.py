"""How a run came out: one code for every solver (pull, quasistatic, dynamic) and one for
how a chain run ended.

`RESULTS` says whether the solver did its job (the first failure sticks); `ENDINGS`
says what the physics did by the end of a successful chain run.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence

import jax.numpy as jnp


class RESULTS(enum.IntEnum):
    """Solver outcome of a pull, or of one phase of a chain run; the first failure sticks.

    `message` gives each code's wording; `failed` is True for the solver failures
    (`nonfinite`, `max_trials_reached`, `not_converged`), whose numbers past the
    failure are not to be used.

    Attributes:
        successful: 0, completed.
        qs_instability: 1, quasistatic: equilibrium lost at the minimum step (a
            result, not an error).
        nonfinite: 2, a displacement, force or rate integral became NaN or inf.
        max_trials_reached: 3, too many trial steps (`SolverParams.max_trials`
            for quasistatic runs and pulls, `DynamicParams.max_steps` for dynamic).
        switched: 4, quasistatic: handed over to the dynamic solver near yield
            (`DynamicParams.mode = "auto"`).
        runaway: 5, quasistatic: handed over at a crack runaway
            (`DynamicParams.follow_runaway`).
        not_converged: 6, dynamic: the Newmark step failed at `dt_min`.
        output_full: 7, pull: the output buffer (`SolverParams.max_steps`) filled
            before the end.
    """

    successful = 0
    qs_instability = 1  # quasistatic: equilibrium lost at the minimum step (a result, not an error)
    nonfinite = 2
    max_trials_reached = 3
    switched = 4  # quasistatic: handed over to the dynamic solver (DynamicParams.mode = "auto")
    runaway = 5  # quasistatic: handed over at a crack runaway (DynamicParams.follow_runaway)
    not_converged = 6  # dynamic: the Newmark step failed at dt_min
    output_full = 7  # pull: the output buffer filled before the end

    @property
    def message(self) -> str:
        return {
            0: "completed",
            1: "quasistatic instability: equilibrium lost at the minimum step",
            2: "a displacement, force or rate integral became NaN or inf",
            3: "too many trial steps: raise SolverParams.max_trials (quasistatic, pull) or "
            "DynamicParams.max_steps (dynamic), or loosen tolerances",
            4: "switched to the dynamic solver near yield",
            5: "switched to the dynamic solver at a crack runaway",
            6: "the Newmark step did not converge at the minimum time step",
            7: "output buffer full: raise SolverParams.max_steps",
        }[int(self)]

    @property
    def failed(self) -> bool:
        """A solver failure (the run's numbers past it are not to be used)."""
        return int(self) in FAILURES


#: the RESULTS codes that are solver failures (the others are outcomes)
FAILURES = (int(RESULTS.nonfinite), int(RESULTS.max_trials_reached), int(RESULTS.not_converged))


def step_result(previous, outcomes: Sequence):
    """The result code (int32) after a solver step: the first failure sticks.

    `previous`: the code before the step; where it is not `successful` it stays.
    `outcomes`: (condition, RESULTS code) pairs, highest priority first; the code of
    the first whose condition holds, `successful` where none does. Conditions are
    bools broadcasting against `previous`.
    """
    code = jnp.asarray(int(RESULTS.successful), jnp.int32)
    for happened, result in reversed(outcomes):
        code = jnp.where(happened, jnp.int32(int(result)), code)
    return jnp.where(previous == RESULTS.successful, code, previous).astype(jnp.int32)


class ENDINGS(enum.IntEnum):
    """How a chain run ended (`SimulationResult.ending`).

    `message` gives each code's wording.

    Attributes:
        detached: 0, every polymer let go: the interface failed along the whole fibril.
        fibril_failed: 1, a spring broke, and the chain was followed `settle_time`
            beyond.
        loading_ended: 2, `LoadingParams.duration` reached before either.
        time_limit: 3, `DynamicParams.max_duration` reached before either.
        first_detachment: 4, `DynamicParams.stop_at_detachment`: the first block let go.
        solver_failed: 5, the solver failed (see `result` / `dynamic_result`).
        instability: 6, `DynamicParams.mode = "quasistatic"`: stopped at a
            quasistatic instability.
    """

    detached = 0  # every polymer let go: the interface failed along the whole fibril
    fibril_failed = 1  # a spring broke, and the chain was followed settle_time beyond
    loading_ended = 2  # LoadingParams.duration reached before either
    time_limit = 3  # DynamicParams.max_duration reached before either
    first_detachment = 4  # DynamicParams.stop_at_detachment: the first block let go
    solver_failed = 5  # see `result` / `dynamic_result`
    instability = 6  # DynamicParams.mode = "quasistatic": stopped at a quasistatic instability

    @property
    def message(self) -> str:
        return {
            0: "interface detached: every polymer let go",
            1: "fibril failed: a spring broke, and the chain settled after it",
            2: "loading ended (LoadingParams.duration) before the interface or the fibril failed",
            3: "dynamic phase stopped at DynamicParams.max_duration before the interface or the "
            "fibril failed",
            4: "stopped at the first detached block (DynamicParams.stop_at_detachment)",
            5: "the solver failed (see result and dynamic_result)",
            6: "stopped at a quasistatic instability (DynamicParams.mode = 'quasistatic')",
        }[int(self)]


def budget_hint(knob: str, limit: int, t_reached: float, t_start: float, t_end: float) -> str:
    """What to raise when a trial-step budget ran out: "raise KNOB to about N", with N the
    budget scaled by the time the run still had to cover (at the pace it kept), a quarter
    over that and rounded up to two significant digits.

    knob: the field to raise ("SolverParams.max_trials"); limit: its value; t_reached,
    t_start, t_end: s, where the run stopped, began, and would have ended.
    """
    covered = float(t_reached) - float(t_start)
    span = float(t_end) - float(t_start)
    if not (covered > 0.0 and span > covered):
        return f"{limit:,} trial steps ran out at t = {t_reached:.6g} s: raise {knob}"
    need = 1.25 * limit * span / covered
    digits = 10 ** max(int(math.floor(math.log10(need))) - 1, 0)
    need = int(math.ceil(need / digits) * digits)
    return (
        f"{limit:,} trial steps reached t = {t_reached:.6g} s of {t_end:.6g} s: "
        f"raise {knob} to about {need:,}"
    )
