"""The host loop of chain runs: phases of jitted chunks, one after another.

A run is a sequence of `Phase`s (for a chain: quasistatic, then dynamic where it is
wanted). Each phase calls its jitted `chunk` until it is `done`, saving after every chunk
(`save`, a checkpoint) and redrawing its progress line (`show`); the state it ends with is
handed to the next phase's `start`. The chunk size changes nothing but how often control
comes back to Python: the step sequence is the same.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..outcome import RESULTS
from .checkpoint import PHASES
from .programs import dynamic_running


@dataclasses.dataclass(frozen=True)
class Phase:
    """One phase of a run: chunks of steps until it is done.

    - `chunk(state) -> state`: a jitted chunk of trial steps;
    - `done(state) -> bool`: every run of the state has ended this phase;
    - `start(previous) -> state`: the phase's first state, from the state the run arrived
      with (the previous phase's last, or the run's first for the first phase);
    - `wanted(previous) -> bool`: whether the phase runs at all (else it is passed over);
    - `show(state, started, stream, final=False)`: redraw the progress line (`started`:
      the phase's `time.perf_counter()` at its start), or None: no progress lines;
    - `save(state)`: after every chunk (a checkpoint), or None.
    """

    chunk: Callable[[Any], Any]
    done: Callable[[Any], bool]
    show: Callable[..., None] | None = None
    start: Callable[[Any], Any] = lambda previous: previous
    wanted: Callable[[Any], bool] = lambda previous: True
    save: Callable[[Any], None] | None = None


def drive(phase: Phase, state, progress: bool = False):
    """Call `phase.chunk` from `state` until `phase.done` (`phase.save` after each chunk),
    with progress lines on stderr where `progress` (and the phase has them)."""
    started = time.perf_counter()
    progress = progress and phase.show is not None
    if progress:
        # the first chunk compiles the program (seconds, silent otherwise); later calls reuse
        # it, and the narrower column levels compile beside the run (`compile_levels`) or,
        # in a one-core process, when the run first reaches them
        sys.stderr.write("compiling (first chunk) ...")
        sys.stderr.flush()
    first = True
    try:
        while not phase.done(state):
            state = phase.chunk(state)
            if phase.save is not None:
                phase.save(state)
            if progress:
                if first:
                    sys.stderr.write(f" {time.perf_counter() - started:.1f} s\n")
                    first = False
                phase.show(state, started, sys.stderr)
    except BaseException:
        if progress:  # end the open progress line: what reports the stop starts a line of its own
            sys.stderr.write("\n")
            sys.stderr.flush()
        raise
    if progress:
        if first:
            sys.stderr.write(" nothing to run\n")
        else:
            phase.show(state, started, sys.stderr, final=True)
        sys.stderr.write("\n")
    return state


def run_phases(phases, state, progress: bool = False) -> list:
    """Run `phases` in order from `state`, each from the state the one before it ended with
    (a phase not wanted hands on the state it was given). Returns the last state of every
    phase, None for those not wanted."""
    ends = []
    for phase in phases:
        if not phase.wanted(state):
            ends.append(None)
            continue
        state = drive(phase, phase.start(state), progress)
        ends.append(state)
    return ends


# The phases of a chain run (SPEC 7). Their tests run on the host, on numpy copies of the
# state: `duration` is a scalar, or one per run for a batch of configs (`simulate_batch`).


def quasistatic_done(state, config) -> bool:
    """No run of the quasistatic state is still loading, attached and successful."""
    return not bool(
        np.any(
            (np.asarray(state.t) < np.asarray(config.loading.duration))
            & (np.asarray(state.n_attached) > 0)
            & (np.asarray(state.result) == RESULTS.successful)
        )
    )


def dynamic_done(dyn) -> bool:
    return not bool(np.any(np.asarray(dynamic_running(dyn))))


def wants_dynamic(state, config) -> bool:
    """Whether a run of the quasistatic state goes on dynamically (`DynamicParams.mode`)."""
    if config.dynamic.mode == "quasistatic":
        return False
    if config.dynamic.mode == "dynamic":
        return True
    handed = (RESULTS.switched, RESULTS.qs_instability, RESULTS.runaway)
    return bool(np.any(np.isin(np.asarray(state.result), handed)))


def show_quasistatic(state, started, stream, final=False, *, config):
    """[####  ] loaded fraction, time (s), crack length (nm), wall time (s)."""
    t = float(np.max(np.asarray(state.t)))
    crack = float(np.max(np.asarray(state.out.crack_length)))
    frac = min(t / float(np.max(np.asarray(config.loading.duration))), 1.0)
    finished = (np.asarray(state.n_attached) == 0) | (
        np.asarray(state.t) >= np.asarray(config.loading.duration)
    )
    if final and np.all(finished):
        # a run ends at full detachment, usually well before loading.duration: it is done
        # (one stopped by a failure or handed to the dynamic solver is not, and says so)
        frac = 1.0
    bar = "#" * int(30 * frac)
    stream.write(
        f"\r[{bar:<30}] {100 * frac:3.0f} %  t = {t:.4f} s  crack = {crack:7.1f} nm  "
        f"({time.perf_counter() - started:5.1f} s)"
    )
    stream.flush()


def show_dynamic(state, started, stream, final=False):
    """Time since the switch (ns), dynamic steps, wall time (s)."""
    t = float(np.max(np.asarray(state.t - state.t_switch)))
    stream.write(
        f"\r[dynamic] t - t_switch = {t * 1e9:10.3f} ns  steps = {int(np.max(np.asarray(state.n_trials)))}"
        f"  ({time.perf_counter() - started:5.1f} s)"
    )
    stream.flush()


def chain_phases(config, quasistatic_chunk, dynamic_chunk, start_dynamic, checkpoint=None):
    """The phases of a chain run (or batch) of `config`: quasistatic (none in mode
    "dynamic"), then dynamic where a run wants it (`wants_dynamic`), from the last
    quasistatic state (`start_dynamic(state)`). The chunks are `chunk(state) -> state`.

    With a `Checkpoint`, each phase saves after every chunk, and the dynamic phase starts
    from its saved state where there is one (the caller restores the quasistatic one)."""
    save = {} if checkpoint is None else {p: checkpoint.saver(p) for p in PHASES}

    def start(state):
        dyn = start_dynamic(state)
        return dyn if checkpoint is None else checkpoint.restore("dynamic", dyn)

    return (
        Phase(
            chunk=quasistatic_chunk,
            done=functools.partial(quasistatic_done, config=config),
            show=functools.partial(show_quasistatic, config=config),
            wanted=lambda state: config.dynamic.mode != "dynamic",
            save=save.get("quasistatic"),
        ),
        Phase(
            chunk=dynamic_chunk,
            done=dynamic_done,
            show=show_dynamic,
            start=start,
            wanted=functools.partial(wants_dynamic, config=config),
            save=save.get("dynamic"),
        ),
    )


def run_chain(phases, state, progress: bool = False):
    """(last quasistatic state, last dynamic state or None) of a chain run from `state`
    through its `chain_phases`; in mode "dynamic" the quasistatic state is `state`."""
    qs, dyn = run_phases(phases, state, progress)
    return (state if qs is None else qs), dyn
