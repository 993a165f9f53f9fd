"""Parameter objects: frozen pytrees with the defaults of SPEC.md, checked when built.

Units throughout: nm, pN, s (energy pN·nm, rates 1/s).

Every numeric field is a pytree leaf, so a parameter object can be vmapped
over, differentiated and saved. Fields that change array shapes or code paths
(counts, modes) are static.
"""

from __future__ import annotations

import equinox as eqx
import numpy as np

from ._validation import (
    check_choice,
    check_count,
    check_int,
    check_nonnegative,
    check_number,
    check_open_interval,
    check_positive,
    is_concrete,
    show,
)

#: Boltzmann constant in pN·nm/K.
BOLTZMANN_PN_NM = 1.380649e-2

THRESHOLD_MODES = ("deterministic", "stochastic")
STEP_CONTROLS = ("predictive", "halving")
KINETICS = ("bell", "dhs")  # the rate law of the sacrificial and end bonds (PolymerParams)
PRECISIONS = ("float64", "mixed")  # the kinetics kernel's Bell factors (SolverParams.precision)


class PolymerParams(eqx.Module):
    """Worm-like chain and Bell-kinetics parameters of one polymer (paper Eq. 1, A1).

    Defaults are the paper's (appendix A1, after Lieou et al. 2013) at 298 K.

    Attributes:
        kT: Thermal energy, pN·nm (4.114: 298 K).
        persistence_length: b, nm.
        alpha0: α0, sacrificial-bond breaking rate at zero force, 1/s (A1.1).
        beta0: β0, sacrificial-bond forming rate at zero force, 1/s (A1.2).
        alpha_end: α_e, end-bond breaking rate at zero force, 1/s (A1.3).
        dx_break: Δx_f, transition-state distance of breaking, nm.
        dx_form: Δx_b, transition-state distance of forming, nm.
        dx_end: Δx_e, end-bond transition-state distance, nm.
        z_reg: Past x/La = z_reg, Eq. (1) is continued by its tangent; in (0, 1).
        formation: Static: keep the forming term k_form N_f in I_s (A1.7).
        kinetics: Static: the rate law of the sacrificial and end bonds: "bell"
            (A1.1, A1.3; the paper's) or "dhs" (Dudko, Hummer & Szabo 2006, PRL 96,
            108101: a barrier of height ΔG and shape `nu`; `kinetics.k_break`).
            Forming (A1.2) stays Bell's.
        nu: DHS barrier shape, in (0, 1]: 1/2 a cusp, 2/3 linear-cubic, 1 Bell's
            rate exactly (used with kinetics="dhs").
        barrier_break: ΔG of the sacrificial bond, kT (kinetics="dhs").
        barrier_end: ΔG of the end bond, kT (kinetics="dhs").

    Raises:
        ValueError: a rate, distance, barrier, `kT` or `persistence_length` is not
            finite and positive, `z_reg` is not in (0, 1), `nu` is not in (0, 1], or
            `kinetics` is none of `KINETICS`.
        TypeError: a numeric field is not a number.
    """

    kT: float = 4.114  # thermal energy, pN·nm (298 K)
    persistence_length: float = 0.1  # b, nm
    alpha0: float = 0.3  # sacrificial-bond breaking rate at zero force, 1/s (A1.1)
    beta0: float = 0.003  # sacrificial-bond forming rate at zero force, 1/s (A1.2)
    alpha_end: float = 0.1  # end-bond breaking rate at zero force, 1/s (A1.3)
    dx_break: float = 0.25  # Δx_f, transition-state distance of breaking, nm
    dx_form: float = 0.1  # Δx_b, transition-state distance of forming, nm
    dx_end: float = 0.15  # Δx_e, end-bond transition-state distance, nm
    z_reg: float = 0.99  # past x/La = z_reg, Eq. (1) is continued by its tangent
    formation: bool = eqx.field(default=True, static=True)  # keep k_form in I_s
    # the DHS rate law; a run file leaves them out while they hold their defaults (Bell's)
    kinetics: str = eqx.field(default="bell", static=True, metadata={"omit_at_default": True})
    nu: float = eqx.field(default=1.0, metadata={"omit_at_default": True})  # DHS shape
    barrier_break: float = eqx.field(default=20.0, metadata={"omit_at_default": True})  # kT
    barrier_end: float = eqx.field(default=20.0, metadata={"omit_at_default": True})  # kT

    def __check_init__(self):
        for name in (
            "kT",
            "persistence_length",
            "alpha0",
            "beta0",
            "alpha_end",
            "dx_break",
            "dx_form",
            "dx_end",
            "barrier_break",
            "barrier_end",
        ):
            check_positive("PolymerParams", name, getattr(self, name))
        check_open_interval("PolymerParams", "z_reg", self.z_reg, 0.0, 1.0)
        check_choice("PolymerParams", "kinetics", self.kinetics, KINETICS)
        if is_concrete(self.nu):
            check_number("PolymerParams", "nu", self.nu)
            if not 0.0 < float(self.nu) <= 1.0:  # NaN fails too
                raise ValueError(f"PolymerParams.nu must lie in (0, 1], got {show(self.nu)}")

    @classmethod
    def at_temperature(cls, temperature: float, **kwargs) -> PolymerParams:
        """Build with kT = k_B T for a temperature in kelvin.

        Args:
            temperature: Temperature (K), > 0.
            **kwargs: The other fields of `PolymerParams`.

        Returns:
            The `PolymerParams` with kT = 1.380649e-2 pN·nm/K × `temperature`.

        Raises:
            ValueError: `temperature` is not finite and positive.
        """
        check_positive("PolymerParams", "temperature", temperature)
        return cls(kT=BOLTZMANN_PN_NM * temperature, **kwargs)


class PopulationParams(eqx.Module):
    """How the polymers of the interface are drawn (paper 2.2-2.3, Table 1).

    Attributes:
        density: D, polymers per nm of fibril.
        n_bonds: Static: N, sacrificial bonds of each polymer.
        lc_min: Contour length lower bound, nm.
        lc_max: Contour length upper bound, nm.
        hidden_coeff: C: each hidden loop ~ U(0, C·Lc/N).
        min_initial_length: nm; L0 = Lc - sum(loops) must exceed it, else the
            polymer is redrawn.
        alpha0_spread: σ of ln α0 across polymers: each polymer's sacrificial bonds
            break at α0·exp(σ z), z ~ N(0, 1) (barrier heterogeneity, Raible &
            Reimann, EPL 2006; MODEL.md, "Rate heterogeneity"); 0: every polymer α0.
        alpha_end_spread: σ of ln α_e across polymers, likewise for the end bonds.
            Both static (a program is compiled per value; no derivative).

    Raises:
        ValueError: a length, `density` or `hidden_coeff` is not finite and positive,
            `n_bonds` is negative, `lc_min` exceeds `lc_max`, `min_initial_length`
            is not below `lc_min`, or a spread is negative or not finite.
        TypeError: a field is not a number (`n_bonds`: not an integer).
    """

    density: float = 25.0  # D, polymers per nm of fibril
    n_bonds: int = eqx.field(default=8, static=True)  # N, sacrificial bonds each
    lc_min: float = 75.0  # contour length lower bound, nm
    lc_max: float = 225.0  # contour length upper bound, nm
    hidden_coeff: float = 1.0  # C: each hidden loop ~ U(0, C·Lc/N)
    min_initial_length: float = 1.0  # L0 must exceed this (nm), else redraw
    # σ of ln α0 and of ln α_e across polymers (log-normal, median the PolymerParams').
    # Static: whether the polymers carry rate factors at all is decided when a program
    # is traced (without a spread it is the program of a population without them)
    alpha0_spread: float = eqx.field(default=0.0, static=True, metadata={"omit_at_default": True})
    alpha_end_spread: float = eqx.field(
        default=0.0, static=True, metadata={"omit_at_default": True}
    )

    def __check_init__(self):
        check_positive("PopulationParams", "density", self.density)
        for name in ("alpha0_spread", "alpha_end_spread"):
            check_nonnegative("PopulationParams", name, getattr(self, name))
            if not isinstance(getattr(self, name), int | float):  # static: a plain number
                raise TypeError(
                    f"PopulationParams.{name} must be a number (static), "
                    f"got {show(getattr(self, name))}"
                )
        check_count("PopulationParams", "n_bonds", self.n_bonds)
        check_int("PopulationParams", "n_bonds", self.n_bonds, 0)
        check_positive("PopulationParams", "lc_min", self.lc_min)
        check_positive("PopulationParams", "lc_max", self.lc_max)
        check_positive("PopulationParams", "hidden_coeff", self.hidden_coeff)
        check_positive("PopulationParams", "min_initial_length", self.min_initial_length)
        if is_concrete(self.lc_min) and is_concrete(self.lc_max):
            if float(self.lc_min) > float(self.lc_max):
                raise ValueError(
                    f"PopulationParams.lc_min ({show(self.lc_min)}) must not exceed "
                    f"lc_max ({show(self.lc_max)})"
                )
            if float(self.min_initial_length) >= float(self.lc_min):
                raise ValueError(
                    "PopulationParams.min_initial_length "
                    f"({show(self.min_initial_length)}) must be below lc_min "
                    f"({show(self.lc_min)})"
                )


class SolverParams(eqx.Module):
    """Adaptive event stepping (paper A2, vectorised), shared by all drivers.

    A trial step is rejected and halved when
    - some polymer's rate integral passes its threshold by more than
      `event_tol` *and* the force released by the step's events exceeds
      `release_tol` of the total polymer force (the paper's 1 + ε rule), or
    - the trapezoid correction of some polymer's rate integral,
      |g1 - g0| dt / 2, exceeds `integration_tol` (a local error control of
      the integrals A1.7-A1.8 between events).
    An accepted easy step grows the next one by `growth`, up to `dt_max`.
    At `dt_min` a step is accepted whatever it does (counted as forced).

    `step_control`: "predictive" sizes the next step from how much of each allowance
    the last one used (released force and event rows ~ Δt, trapezoid correction ~ Δt²),
    aiming at `safety` of the tightest; "halving" is the paper's rule (grow by `growth`,
    halve on rejection). `precision`: the Bell factors of the kinetics kernel in
    float32 ("mixed", the rate integrals stay float64) or "float64" (for checking).

    Attributes:
        dt_initial: First trial step, s.
        dt_min: Smallest step, s; a step this short is accepted whatever it does.
        dt_max: Largest step, s.
        growth: Factor (>= 1) by which an accepted easy step grows the next one.
        event_tol: ε, allowed overshoot of a threshold, in units of I.
        release_tol: Tolerated released force / total force.
        integration_tol: Allowed trapezoid correction per step, in units of I.
        max_displacement_step: Most imposed displacement in one step, nm.
        newton_rtol: Quasistatic equilibrium: |R| <= rtol · force scale.
        newton_max_iter: Static: most Newton iterations per quasistatic solve.
        output_interval: Chain runs: simulated time between outputs, s.
        max_steps: Static: pull output buffer size (>= 2).
        max_trials: Static: most trial steps, accepted and rejected.
        step_control: Static: "predictive" or "halving".
        safety: Predictive control aims at this fraction of an allowance; in (0, 1).
        max_event_blocks: Static: event rows per step, blocks of 32 polymer slots
            holding an event (more wait a step).
        precision: Static: "mixed" or "float64" (for checking).
        column_levels: Static: steps compiled for every polymer and for halvings of
            the polymer set (1: always every polymer).
        min_level_slots: Static: no level narrower than this many polymer slots.

    Raises:
        ValueError: a choice is not one of its values, a step, tolerance or interval
            is not finite and positive, `safety` is not in (0, 1), `growth` < 1, a
            count is below its minimum, or `dt_min` exceeds `dt_max`.
        TypeError: a numeric field is not a number, or a static count not an integer.
    """

    dt_initial: float = 1e-5  # s
    dt_min: float = 1e-12  # s
    dt_max: float = 1e-3  # s
    growth: float = 1.5
    event_tol: float = 1e-3  # ε: allowed overshoot of a threshold, in units of I
    release_tol: float = 1e-3  # tolerated released force / total force
    integration_tol: float = 1e-3  # allowed trapezoid correction per step, units of I
    max_displacement_step: float = 0.5  # nm, most imposed displacement in one step
    newton_rtol: float = 1e-9  # quasistatic equilibrium: |R| <= rtol · force scale
    newton_max_iter: int = eqx.field(default=25, static=True)
    output_interval: float = 1e-3  # s, chain runs: simulated time between outputs
    max_steps: int = eqx.field(default=20_000, static=True)  # pull output buffer size
    max_trials: int = eqx.field(default=200_000, static=True)  # accepted + rejected
    step_control: str = eqx.field(default="predictive", static=True)  # or "halving"
    safety: float = 0.9  # predictive control aims at this fraction of an allowance
    # event rows per step: blocks of 32 polymer slots holding an event (more wait a step)
    max_event_blocks: int = eqx.field(default=256, static=True)
    precision: str = eqx.field(default="mixed", static=True)  # or "float64" (for checking)
    # steps compiled for every polymer and for halvings of the polymer set (the chain's
    # columns, a pull's slots, longest polymers first), each step working on the fewest
    # that hold every attached polymer (MODEL.md, "Slot layout"); 1: always every polymer
    column_levels: int = eqx.field(default=4, static=True)
    # no level narrower than this many polymer slots: below it a step's fixed cost
    # dominates and another compiled program (about 5 s of compile) costs more than it
    # saves a run (the paper chain's 63-column level: 0.14 s on one core, about 0.25 s on two; MODEL.md, "Slot
    # layout"). 4096 gives that chain a fourth level, worth it only for dozens of runs
    # sharing one compile (a study with the compilation cache); tests lower it
    min_level_slots: int = eqx.field(default=8192, static=True)

    def __check_init__(self):
        check_choice("SolverParams", "step_control", self.step_control, STEP_CONTROLS)
        check_choice("SolverParams", "precision", self.precision, PRECISIONS)
        check_open_interval("SolverParams", "safety", self.safety, 0.0, 1.0)
        for name in (
            "dt_initial",
            "dt_min",
            "dt_max",
            "event_tol",
            "release_tol",
            "integration_tol",
            "max_displacement_step",
            "newton_rtol",
            "output_interval",
        ):
            check_positive("SolverParams", name, getattr(self, name))
        check_positive("SolverParams", "growth", self.growth)
        if is_concrete(self.growth) and float(self.growth) < 1.0:
            raise ValueError(f"SolverParams.growth must be >= 1, got {show(self.growth)}")
        check_count("SolverParams", "max_steps", self.max_steps)
        check_count("SolverParams", "max_trials", self.max_trials)
        check_int("SolverParams", "max_steps", self.max_steps, 2)
        check_int("SolverParams", "max_trials", self.max_trials, 1)
        check_int("SolverParams", "newton_max_iter", self.newton_max_iter, 1)
        check_int("SolverParams", "max_event_blocks", self.max_event_blocks, 1)
        check_int("SolverParams", "column_levels", self.column_levels, 1)
        check_int("SolverParams", "min_level_slots", self.min_level_slots, 1)
        if self.max_steps < 2:
            raise ValueError(f"SolverParams.max_steps must be >= 2, got {self.max_steps}")
        if is_concrete(self.dt_min) and is_concrete(self.dt_max):
            if float(self.dt_min) > float(self.dt_max):
                raise ValueError(
                    f"SolverParams.dt_min ({show(self.dt_min)}) must not exceed "
                    f"dt_max ({show(self.dt_max)})"
                )


SCHEMES = ("newton", "predictor_corrector")
MODES = ("auto", "quasistatic", "dynamic")


class DynamicParams(eqx.Module):
    """Newmark-beta solver and the quasistatic-to-dynamic switch (SPEC 7).

    `mode`: "auto" runs quasistatically and switches to dynamic when the largest
    spring strain reaches (1 - switch_margin) ε_y or at a quasistatic
    instability; "quasistatic" never switches; "dynamic" integrates from t = 0.
    The dynamic phase ends `settle_time` after the first spring failure, when
    every polymer has detached, after `max_duration` (default None: no limit), or at
    the end of loading; `SimulationResult.ending` says which.

    `follow_runaway` (mode "auto"): also switch when the interface crack runs away,
    by SPEC 8's rule evaluated as the run goes (the running speed over the last
    `runaway_window` jumps exceeds `runaway_kappa` times the least-squares speed of
    the jumps so far, after `runaway_min_jumps` of them), and follow the crack
    dynamically to full detachment (`max_duration` does not apply to that phase).
    Off by default: the crack runs at mm/s against elastic waves at km/s, so the
    quasistatic answer stands (MODEL.md). `stop_at_detachment`: the dynamic phase
    also ends when a block loses its last polymer (the interface has begun to fail:
    enough to tell the failure mode, `experiments/failure_map.py`).

    Attributes:
        mode: Static: "auto", "quasistatic" or "dynamic".
        scheme: Static: "newton" or "predictor_corrector" (the Newmark step's solve).
        beta: Newmark β.
        gamma: Newmark γ.
        dt_initial: First dynamic step, s.
        dt_min: Smallest dynamic step, s.
        dt_max: Largest dynamic step, s.
        growth: Step growth factor (>= 1).
        corrector_rtol: Predictor-corrector: relative change of u and v (paper A2).
        max_corrector_iter: Static: most predictor-corrector iterations.
        newton_rtol: Newton converges when |residual| <= rtol · force scale, or
            when `newton_utol` holds.
        newton_utol: nm: Newton converges when the last update moved no block by
            more than this.
        newton_max_iter: Static: most Newton iterations per step.
        strain_step: Most |Δε| in one step of a spring at |ε| >= (1 - δ) ε_y.
        displacement_step: Most |Δu| of any free block in one step, nm.
        jump_tol: Most strain a step may end past a jump of a spring's law (the
            slip at yield and at each tooth, failure at ε_f, buckling); a step that
            ends farther is retried to land `jump_tol`/2 past it.
        local_error_tol: Zienkiewicz-Xie local error estimate per step, nm
            (inf: off).
        unload_hysteresis: nm a block must retreat before its polymers unload.
        switch_margin: δ: switch at (1 - δ) ε_y; in [0, 1).
        settle_time: Simulated time after the first spring failure, s.
        max_duration: Longest dynamic phase, s; None: no limit but the loading's
            duration.
        follow_runaway: Switch at a crack runaway and follow it dynamically.
        stop_at_detachment: End at the first block lost.
        relax_transits: Transit times L_f/sqrt(E/ρ) of dynamic motion after a jump of
            a yielded spring's law before the chain is followed by equilibrium steps;
            None: never.
        held_rtol: Once a spring has yielded or failed, Newmark steps shorter than
            `held_dt` run in segments with the bonds held (no bond can break within
            them: `kinetics.hold_time`), each block's polymer force a polynomial in
            its displacement (`chain/held.py`) that errs by at most this fraction of
            the chain's force scale; the rate integrals are caught up at the segment's
            end. None: every step evaluates every polymer.
        held_dt: Steps shorter than this (s) may run held (`held_rtol`).
        guide: Static: Newmark and equilibrium steps of at least `held_dt` start
            Newton from the solution on each block's polymer force as a polynomial
            (refitted where its bonds change), which Newton on every polymer then
            accepts with one evaluation where the fits are within their tolerance:
            the step is solved to the same test from another start. False: Newton
            starts from the chain translated with the edge (or the predictor).
        runaway_kappa: κ of the runaway switch (SPEC 8).
        runaway_window: Static: jumps in the running speed (>= 1).
        runaway_min_jumps: Static: jumps before a speed is fitted.
        output_interval: Simulated time between dynamic outputs, s.
        output_rows: Static: rows of the dynamic output buffer (>= 4).
        max_steps: Static: most dynamic trial steps.

    Raises:
        ValueError: `mode` or `scheme` is not one of its values, a step, tolerance or
            time is not finite and positive, `growth` < 1, `switch_margin` is not in
            [0, 1), a count is negative, `output_rows` < 4, `runaway_window` < 1, or
            `dt_min` exceeds `dt_max`.
        TypeError: a numeric field is not a number, a count not an integer, or
            `follow_runaway`, `stop_at_detachment` or `guide` not a bool.
    """

    mode: str = eqx.field(default="auto", static=True)
    scheme: str = eqx.field(default="newton", static=True)
    beta: float = 0.25
    gamma: float = 0.5
    dt_initial: float = 1e-12  # s
    dt_min: float = 1e-18  # s
    dt_max: float = 1e-6  # s
    growth: float = 1.5
    corrector_rtol: float = 1e-6  # predictor-corrector: relative change of u and v (paper A2)
    max_corrector_iter: int = eqx.field(default=100, static=True)
    newton_rtol: float = 1e-10  # Newton: |residual| <= rtol · force scale, or
    newton_utol: float = 1e-9  # nm: the last update moved no block by more than this
    newton_max_iter: int = eqx.field(default=25, static=True)
    strain_step: float = 1e-3  # most |Δε| in one step of a spring at |ε| >= (1 - δ) ε_y
    displacement_step: float = 0.1  # nm, most |Δu| of any free block in one step
    # most strain a step may end past a jump of a spring's law; a run file written without
    # it (and one at its default) reads the same
    jump_tol: float = eqx.field(default=1e-5, metadata={"omit_at_default": True})
    local_error_tol: float = float("inf")  # nm, Zienkiewicz-Xie estimate per step (off)
    unload_hysteresis: float = 0.01  # nm a block must retreat before its polymers unload
    switch_margin: float = 0.02  # δ: switch at (1 - δ) ε_y
    settle_time: float = 1e-9  # s simulated after the first spring failure
    # s, longest dynamic phase; None: no limit but the loading's duration, so that every
    # case of the paper runs to its end (the fibril breaks, or the interface detaches)
    max_duration: float | None = None
    follow_runaway: bool = False
    stop_at_detachment: bool = False  # end at the first block lost
    # transit times of dynamic motion after a yielded spring's slip before equilibrium
    # steps take over (None: never); a run file written without it reads the default
    relax_transits: float | None = eqx.field(default=2.0, metadata={"omit_at_default": True})
    # once a spring has yielded or failed, Newmark steps shorter than `held_dt` run in
    # segments with the bonds held, each block's polymer force a polynomial within
    # `held_rtol` of the force scale (None: every step evaluates every polymer); a run
    # file written without them reads the defaults
    held_rtol: float | None = eqx.field(default=1e-9, metadata={"omit_at_default": True})
    held_dt: float = eqx.field(default=1e-9, metadata={"omit_at_default": True})
    # Newmark and equilibrium steps of at least `held_dt` start Newton from the blocks'
    # polynomial fits (False: from the translated chain); a run file without it reads True
    guide: bool = eqx.field(default=True, static=True, metadata={"omit_at_default": True})
    runaway_kappa: float = 3.0  # κ of the runaway switch (SPEC 8)
    runaway_window: int = eqx.field(default=3, static=True)  # jumps in the running speed
    runaway_min_jumps: int = eqx.field(default=3, static=True)  # before a speed is fitted
    output_interval: float = 1e-11  # s between dynamic outputs
    output_rows: int = eqx.field(default=4000, static=True)
    max_steps: int = eqx.field(default=1_000_000, static=True)  # trial steps

    def __check_init__(self):
        check_choice("DynamicParams", "mode", self.mode, MODES)
        check_choice("DynamicParams", "scheme", self.scheme, SCHEMES)
        for name in (
            "beta",
            "gamma",
            "dt_initial",
            "dt_min",
            "dt_max",
            "corrector_rtol",
            "newton_rtol",
            "newton_utol",
            "strain_step",
            "displacement_step",
            "jump_tol",
            "unload_hysteresis",
            "settle_time",
            "output_interval",
        ):
            check_positive("DynamicParams", name, getattr(self, name))
        if self.max_duration is not None:
            check_positive("DynamicParams", "max_duration", self.max_duration)
        if self.relax_transits is not None:
            check_positive("DynamicParams", "relax_transits", self.relax_transits)
        if self.held_rtol is not None:
            check_positive("DynamicParams", "held_rtol", self.held_rtol)
        check_positive("DynamicParams", "held_dt", self.held_dt)
        if is_concrete(self.local_error_tol) and not float(self.local_error_tol) > 0.0:
            raise ValueError(
                f"DynamicParams.local_error_tol must be > 0 (inf: off), got {show(self.local_error_tol)}"
            )
        check_positive("DynamicParams", "growth", self.growth)
        if is_concrete(self.growth) and float(self.growth) < 1.0:
            raise ValueError(f"DynamicParams.growth must be >= 1, got {show(self.growth)}")
        if is_concrete(self.switch_margin) and not 0.0 <= float(self.switch_margin) < 1.0:
            raise ValueError(
                f"DynamicParams.switch_margin must lie in [0, 1), got {show(self.switch_margin)}"
            )
        for name in (
            "max_corrector_iter",
            "newton_max_iter",
            "output_rows",
            "max_steps",
            "runaway_window",
            "runaway_min_jumps",
        ):
            check_count("DynamicParams", name, getattr(self, name))
            check_int("DynamicParams", name, getattr(self, name), 0)
        if self.output_rows < 4:
            raise ValueError(
                f"DynamicParams.output_rows must be >= 4 (a full buffer is thinned to half), "
                f"got {show(self.output_rows)}"
            )
        check_positive("DynamicParams", "runaway_kappa", self.runaway_kappa)
        if self.runaway_window < 1:
            raise ValueError(
                f"DynamicParams.runaway_window must be >= 1, got {show(self.runaway_window)}"
            )
        if not isinstance(self.guide, bool):
            raise TypeError(f"DynamicParams.guide must be True or False, got {show(self.guide)}")
        # traced switches, not static ones: runs that differ in them share their programs
        for name in ("follow_runaway", "stop_at_detachment"):
            flag = getattr(self, name)  # a bool, or a batch's bool array
            if is_concrete(flag) and getattr(flag, "dtype", type(flag)) not in (bool, np.bool_):
                raise TypeError(f"DynamicParams.{name} must be True or False, got {show(flag)}")
        if is_concrete(self.dt_min) and is_concrete(self.dt_max):
            if float(self.dt_min) > float(self.dt_max):
                raise ValueError(
                    f"DynamicParams.dt_min ({show(self.dt_min)}) must not exceed dt_max ({show(self.dt_max)})"
                )


def check_thresholds(owner: str, thresholds: str) -> None:
    check_choice(owner, "thresholds", thresholds, THRESHOLD_MODES)
