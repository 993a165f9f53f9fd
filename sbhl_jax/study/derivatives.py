"""Derivatives of a chain run's crack metrics: `sensitivity` (MODEL.md, "Derivatives").

One run carries, beside its state, the tangent of every float leaf of that state with
respect to each parameter named in `wrt` (forward mode, `jax.jvp` of every program of
the run, vmapped over the parameters): the population drawn from the key (the same
uniforms and thresholds, so the contour and hidden lengths move with `population.*`),
every quasistatic chunk at its column level, the switch to the dynamic solver and every
dynamic chunk. The steps are the controller's and carry no derivative; each equilibrium
carries the implicit function's (`newton_equilibrium(implicit=True)`) and each event the
terms of its moving crossing (`kinetics.trial_step(boundaries=True)`).

The metrics are host functions of the run's result (`crack_metrics`): piecewise linear
or rational in the recorded numbers once their discrete choices are made (which block
is the crack tip, the breakpoint of the stable regime, the row of the peak). Their
derivative along each parameter's tangent is the central difference of the host
function between the result moved by ±h times its tangent, h = 1e-6 of the parameter:
the simulator's part is exact, and the host function's, smooth at that scale, is exact
to rounding (checked against the tangents read directly, `tests/test_sensitivity.py`).
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validation import require_x64
from ..chain import dynamic, quasistatic
from ..chain.config import ChainConfig
from ..polymer.kinetics import BondTables, commit, trial_step
from ..polymer.wlc import wlc_force_tangent
from ..runs import programs
from ..runs.driver import (
    Phase,
    chain_phases,
    drive,
    dynamic_done,
    quasistatic_done,
    run_chain,
    run_phases,
    show_dynamic,
    show_quasistatic,
    wants_dynamic,
)
from ..runs.result import SimulationResult, to_result
from ..runs.simulate import check_config
from .metrics import METHODS, crack_metrics

#: The metrics `sensitivity` differentiates, and their names in `crack_metrics`: event
#: times (the crack tip's arrivals), fits to them, and the energy every rupture gave up.
METRICS = {
    "initiation_time": "initiation_time",  # s, the first block's detachment
    "stable_speed": "stable_speed",  # nm/s, fitted to the arrivals of the stable regime
    "dissipated_energy": "energy_dissipated",  # pN·nm, at the end of the run
    "critical_time": "critical_time",  # s, the tip's arrival at the critical size
    "runaway_speed": "runaway_speed",  # nm/s, fitted to the arrivals past it
}

_FIXED_TIME = (
    "read at a fixed time (an output row), where the ruptures of many polymers make it "
    "jump: its pathwise derivative misses the ruptures that move across that time and can "
    "have the wrong sign (MODEL.md, Derivatives); compare runs instead"
)

#: Metrics with no derivative here, and why (`sensitivity` gives NaN and the reason).
NOT_DEFINED = {
    "critical_length": "a whole number of blocks: it changes by jumps, its derivative is "
    "zero or undefined",
    "peak_interface_force": "the peak of the interface force is " + _FIXED_TIME,
    "peak_f_avg": "the peak of the interface force is " + _FIXED_TIME,
    "edge_displacement_at_peak": "it is " + _FIXED_TIME,
    "edge_displacement_at_failure": "it is " + _FIXED_TIME,
    "energy_dissipated_critical": "it is " + _FIXED_TIME,
    "initiation_toughness": "it is " + _FIXED_TIME,
    "instability_time": "it is the step at which the controller's Newton solve failed, "
    "which carries no derivative",
    "dynamic_speed": "the dynamic phase records each block's detachment at the end of its "
    "step, which carries no derivative",
}

#: The metrics of `sensitivity` by default.
DEFAULT_METRICS = ("initiation_time", "stable_speed", "dissipated_energy")

#: The five parameters that move the initiation time of the paper's chain
#: (docs/model/timing.md), in the order of its table.
TIMING_PATHS = (
    "population.lc_max",
    "loading.speed",
    "polymer.dx_end",
    "polymer.persistence_length",
    "polymer.alpha_end",
)

#: The groups of a ChainConfig whose float fields `wrt` may name.
GROUPS = ("fibril", "population", "polymer", "loading", "dynamic")

#: Float fields that `wrt` may not name, and why.
REFUSED = {
    "population.density": "it acts through the whole number of polymers per block, "
    "round(D·a), so the run's derivative with respect to it is zero or undefined; "
    "compare runs at several densities instead (`sbhl sweep`)",
    "fibril.length": "it sizes the chain's blocks and the metrics' crack lengths, which "
    "the host reads as numbers; compare runs at several lengths instead (`sbhl sweep`)",
    "loading.duration": "it ends the run, it is not a parameter of the physics",
}

#: Relative size of the host functions' central differences (module docstring).
HOST_STEP = 1e-6


@dataclasses.dataclass(frozen=True)
class Sensitivity:
    """Derivatives of a run's crack metrics with respect to parameters of its config.

    `sens[metric][path]` is `derivatives[metric][path]`.

    Attributes:
        derivatives: {metric: {path: d metric / d parameter}} (metric units per
            parameter unit; NaN where the metric is not defined, see `reasons`).
        elasticities: {metric: {path: (p / m) dm/dp}}, dimensionless.
        values: {metric: the metric of this run}.
        parameters: {path: the parameter's value}.
        reasons: {metric: why its value or derivatives are NaN}; only such metrics.
        result: The run's `SimulationResult` (its numbers from the run that carried the
            tangents: equal to `simulate`'s to rounding, see MODEL.md).
        tangents: {path: the derivative of every float array of `result` with respect
            to the parameter, as a `SimulationResult`} (a curve's derivative at fixed
            times; integer fields hold zeros); None where the run carried none: the
            initiation time the only metric with a derivative, and `full_tangents`
            False (`sensitivity`).
    """

    derivatives: dict
    elasticities: dict
    values: dict
    parameters: dict
    reasons: dict
    result: SimulationResult
    tangents: dict | None

    def __getitem__(self, metric):
        return self.derivatives[metric]

    def table(self) -> str:
        """The derivatives and elasticities as a plain-text table."""
        lines = [
            f"{'metric':<22} {'parameter':<32} {'value':>12} {'derivative':>12} {'elasticity':>10}"
        ]
        for m, row in self.derivatives.items():
            for p, d in row.items():
                lines.append(
                    f"{m:<22} {p:<32} {self.values[m]:>12.5g} {d:>12.5g} "
                    f"{self.elasticities[m][p]:>10.4f}"
                )
        lines += [f"{m}: {why}" for m, why in self.reasons.items()]
        return "\n".join(lines)


def _field(config: ChainConfig, path: str):
    """(group object, field) named by `path`, or ValueError naming what is wrong."""
    parts = path.split(".") if isinstance(path, str) else []
    if len(parts) != 2:
        raise ValueError(
            f"sensitivity: wrt entry {path!r} is not a path 'group.field' such as 'polymer.alpha0'"
        )
    group, name = parts
    if group == "solver":
        raise ValueError(
            f"sensitivity: wrt path {path!r}: the step control's settings carry no derivative"
        )
    if group not in GROUPS:
        raise ValueError(f"sensitivity: wrt path {path!r}: no group {group!r}; one of {GROUPS}")
    part = getattr(config, group)
    fields = {f.name: f for f in dataclasses.fields(part)}
    if name not in fields:
        raise ValueError(
            f"sensitivity: wrt path {path!r}: {type(part).__name__} has no field {name!r}"
        )
    f = fields[name]
    if f.metadata.get("static", False):
        raise ValueError(
            f"sensitivity: wrt path {path!r} names a static field (a choice fixed when the "
            "run's programs compile), which has no derivative"
        )
    value = getattr(part, name)
    if "float" not in str(f.type) or isinstance(value, bool | np.bool_):
        raise ValueError(
            f"sensitivity: wrt path {path!r} names a field of type {f.type}, not a float: "
            "it has no derivative"
        )
    if np.ndim(value) != 0:
        raise ValueError(f"sensitivity: wrt path {path!r} holds an array, not one number")
    if path in REFUSED:
        raise ValueError(f"sensitivity: wrt path {path!r}: {REFUSED[path]}")
    return part, name


def _values(config: ChainConfig, paths) -> np.ndarray:
    """The values of the fields at `paths` (checked by `_field`)."""
    return np.array([float(getattr(*_field(config, p))) for p in paths])


def _check(config: ChainConfig, wrt, metrics) -> tuple[tuple, tuple]:
    """(paths, metric names), or ValueError naming the first bad entry."""
    wrt = (wrt,) if isinstance(wrt, str) else tuple(wrt)
    metrics = (metrics,) if isinstance(metrics, str) else tuple(metrics)
    if not wrt:
        raise ValueError("sensitivity: wrt names no parameter")
    if not metrics:
        raise ValueError("sensitivity: metrics names no metric")
    for path in wrt:
        _field(config, path)
    if len(set(wrt)) < len(wrt):
        raise ValueError(f"sensitivity: wrt names a parameter twice: {wrt}")
    for m in metrics:
        if m not in METRICS and m not in NOT_DEFINED:
            raise ValueError(
                f"sensitivity: unknown metric {m!r}; one of {sorted(METRICS)} (derivatives) "
                f"or {sorted(NOT_DEFINED)} (NaN, with the reason)"
            )
    return wrt, metrics


def with_values(config: ChainConfig, paths: tuple, values) -> ChainConfig:
    """`config` with the field at each of `paths` set to the matching entry of `values`."""
    for i, path in enumerate(paths):
        group, name = path.split(".")
        config = eqx.tree_at(
            lambda c, g=group, n=name: getattr(getattr(c, g), n), config, values[i]
        )
    return config


# Float leaves carry tangents; the others (counts, flags, codes, keys) do not.


def _split(tree):
    leaves, treedef = jax.tree.flatten(tree)
    is_float = tuple(jnp.issubdtype(jnp.result_type(x), jnp.inexact) for x in leaves)
    floats = [x for x, f in zip(leaves, is_float, strict=True) if f]
    others = [x for x, f in zip(leaves, is_float, strict=True) if not f]
    return floats, others, (treedef, is_float)


def _join(floats, others, spec):
    treedef, is_float = spec
    fl, ot = iter(floats), iter(others)
    return jax.tree.unflatten(treedef, [next(fl) if f else next(ot) for f in is_float])


def _program(kind: str, state, tables, config, n_trials, level):
    if kind == "quasistatic":
        return quasistatic.run_chunk(state, tables, config, n_trials, level, boundaries=True)
    if kind == "dynamic":
        return dynamic.run_chunk(state, tables, config, n_trials, boundaries=True)
    return programs.dynamic_first_state(state, tables, config)


@functools.partial(jax.jit, static_argnames=("paths",), compiler_options=programs.ONCE)
def _setup_tangents(key, config, values, basis, paths):
    """((tables, state), their float leaves' tangents [k, ...]): the run's first state."""
    out_spec = []

    def f(v):
        floats, others, spec = _split(programs.first_state(key, with_values(config, paths, v)))
        out_spec.append(spec)
        return floats, others

    primal, tangent, others = jax.vmap(
        lambda e: jax.jvp(f, (values,), (e,), has_aux=True), out_axes=(None, 0, None)
    )(basis)
    return _join(primal, others, out_spec[0]), tangent


@functools.partial(jax.jit, static_argnames=("kind", "level", "paths"))
def _tangent_program(
    state, tables, d_state, d_tables, config, values, basis, n_trials, *, kind, level, paths
):
    """(new state, its float leaves' tangents [k, ...]): a chunk ("quasistatic" at
    `level`, "dynamic") or the dynamic phase's start ("start") carrying the tangents
    `d_state`, `d_tables` and the unit tangents `basis` [k, k] of the parameters."""
    s_f, s_o, s_spec = _split(state)
    t_f, t_o, t_spec = _split(tables)
    out_spec = []

    def f(s_f, t_f, v):
        s, t = _join(s_f, s_o, s_spec), _join(t_f, t_o, t_spec)
        out = _program(kind, s, t, with_values(config, paths, v), n_trials, level)
        floats, others, spec = _split(out)
        out_spec.append(spec)
        return floats, others

    def one(ds, dt, dv):
        return jax.jvp(f, (s_f, t_f, values), (ds, dt, dv), has_aux=True)

    primal, tangent, others = jax.vmap(one, out_axes=(None, 0, None))(d_state, d_tables, basis)
    return _join(primal, others, out_spec[0]), tangent


def _result_tangents(state, d_state, dyn, d_dyn, config):
    """(the run's SimulationResult, its tangents [k, ...] as SimulationResults)."""
    s_f, s_o, s_spec = _split(state)
    y_f, y_o, y_spec = _split(dyn) if dyn is not None else ([], [], None)

    def f(s_f, y_f):
        d = None if dyn is None else _join(y_f, y_o, y_spec)
        return to_result(_join(s_f, s_o, s_spec), config, d)

    def one(ds, dy):
        return jax.jvp(f, (s_f, y_f), (ds, dy))

    res, d_res = jax.jit(jax.vmap(one, out_axes=(None, 0)))(d_state, d_dyn)
    return res, d_res


def _moved(res, d_res, j: int, h: float):
    """`res` with every float leaf moved by h times its j-th tangent."""

    def move(x, dx):
        x = np.asarray(x)
        if not np.issubdtype(x.dtype, np.inexact):
            return x
        dx = np.asarray(dx)[j]
        return x + h * np.where(np.isfinite(x), dx, 0.0)

    return jax.tree.map(move, res, d_res)


def _reason(metric: str, name: str, res) -> str:
    if metric in NOT_DEFINED:
        return NOT_DEFINED[metric]
    why = {
        "initiation_time": "no block detached in this run",
        "stable_speed": "this run has no stable regime to fit (too few blocks arrived)",
        "instability_time": "this run had no quasistatic instability",
        "dynamic_speed": "this run had no dynamic phase with crack growth",
        "runaway_speed": "this run has no runaway regime",
    }
    return why.get(name, f"{metric} is not defined for this run (NaN)")


def _dynamic_reason(name: str, res, base: dict) -> str | None:
    """Why a metric defined by the run has no derivative in it, where its dynamic phase
    decides it (None: it has one). The dynamic phase records each block's detachment at
    the end of its step, and a yielded fibril's slips follow one another as the ringing
    has it, a sequence that moves by jumps."""
    t_switch = float(np.asarray(res.switch_time))
    detach = np.asarray(res.block_detach_time, float)
    arrived = detach[np.isfinite(detach)]
    if name == "initiation_time":
        read = [float(base["initiation_time"])]
    elif name in ("stable_speed", "critical_time"):
        end = float(base["critical_time"])
        read = arrived[arrived <= end] if np.isfinite(end) else arrived
    elif name == "runaway_speed":
        read = arrived
    elif name == "energy_dissipated":
        k = int(np.asarray(res.n_outputs))
        if float(np.asarray(res.energy["dissipated_fibril"])[k - 1]) > 0.0:
            return (
                "the fibril yielded or broke: its plastic work follows the sequence of its "
                "slips, which moves by jumps (no derivative)"
            )
        return None
    else:
        return None
    if np.isfinite(t_switch) and np.any(np.asarray(read) > t_switch):
        return (
            "it reads detachments of the dynamic phase, which records each at the end of "
            "its step (no derivative)"
        )
    return None


def sensitivity(
    config: ChainConfig | None = None,
    key=None,
    wrt=("polymer.persistence_length", "polymer.alpha0", "population.lc_max", "loading.speed"),
    metrics=DEFAULT_METRICS,
    *,
    chunk_size: int = 2000,
    method: str = "breakpoint",
    progress: bool = False,
    full_tangents: bool = False,
) -> Sensitivity:
    """Derivatives of a chain run's crack metrics with respect to parameters, from one run.

    The pathwise derivative of the run drawn with `key` (its polymers and thresholds held:
    common random numbers), carried through every chunk, column level and the switch to
    the dynamic solver (module docstring; MODEL.md, "Derivatives"). A run carrying one
    tangent costs about 3 plain runs, five about 8 (the paper's chain: 8.2 on two cores,
    9.8-10 on one; central differences take 2 per parameter). Where the initiation time
    is the only metric with a derivative, the edge block's polymers alone carry tangents
    (`full_tangents`): about 1.1 plain runs for the paper's chain, five parameters.

    Args:
        config: The run's configuration; None: `ChainConfig()`.
        key: JAX PRNG key of the polymers and thresholds; None: `PRNGKey(0)`.
        wrt: Paths "group.field" of float fields of `config` (groups: fibril,
            population, polymer, loading, dynamic), e.g. "polymer.alpha0",
            "population.lc_max", "loading.speed", "fibril.modulus_mineralized".
        metrics: Names in `METRICS` (initiation_time s, stable_speed nm/s,
            dissipated_energy pN·nm, critical_time s, runaway_speed nm/s), or in
            `NOT_DEFINED` (critical_length, peak_interface_force, ...: NaN, with the
            reason in `reasons`).
        chunk_size: Trial steps per compiled chunk.
        method: `crack_metrics`' method for the stable regime.
        progress: Draw progress lines on stderr.
        full_tangents: Carry the tangents of every polymer through the whole run
            (`tangents`) even where the initiation time is the only metric with a
            derivative. False: that derivative then comes from block 0's polymers, whose
            extension the edge imposes (u_0 = v_0 t), stepped again with their tangents
            through the plain run's accepted steps up to their last detachment; the
            same derivative (within 1e-9 on the tests' chain), `tangents` None.

    Returns:
        A `Sensitivity`: `sens[metric][path]` is d metric / d parameter.

    Raises:
        TypeError: `config` is not a `ChainConfig`.
        ValueError: a `wrt` path does not exist, names a static, integer, boolean or
            refused field (`REFUSED`), or appears twice; an unknown metric or method;
            round(D·a) < 1 polymers per block.
        RuntimeError: float64 is not enabled.
    """
    require_x64()
    config = ChainConfig() if config is None else config
    check_config(config)
    paths, metrics = _check(config, wrt, metrics)
    if method not in METHODS:
        raise ValueError(f"sensitivity: method must be one of {METHODS}, got {method!r}")
    config = config.resolved()
    key = jax.random.PRNGKey(0) if key is None else key
    theta = _values(config, paths)
    values = jnp.asarray(theta)
    basis = jnp.eye(len(paths), dtype=values.dtype)
    (tables, state), (d_tables, d_state) = _split_setup(key, config, values, basis, paths)

    # the initiation time is block 0's detachment, and the edge imposes its polymers'
    # extension: where it is the only metric with a derivative, their tangents alone do
    edge_only = (
        not full_tangents
        and config.dynamic.mode != "dynamic"
        and all(m == "initiation_time" or m in NOT_DEFINED for m in metrics)
    )
    if edge_only:
        return _from_the_edge(
            (tables, state), (d_tables, d_state), config, values, basis, paths, theta,
            metrics, method, chunk_size, progress,
        )  # fmt: skip

    def run(kind):
        def chunk(pair):
            s, ds = pair
            lv = int(s.level) if kind == "quasistatic" else None
            return _tangent_program(
                s, tables, ds, d_tables, config, values, basis, chunk_size,
                kind=kind, level=lv, paths=paths,
            )  # fmt: skip

        return chunk

    def on_primal(fn, **kw):
        return lambda pair, *a, **k: fn(pair[0], *a, **kw, **k)

    phases = (
        Phase(
            chunk=run("quasistatic"),
            done=on_primal(quasistatic_done, config=config),
            show=on_primal(show_quasistatic, config=config),
            wanted=lambda pair: config.dynamic.mode != "dynamic",
        ),
        Phase(
            chunk=run("dynamic"),
            done=on_primal(dynamic_done),
            show=on_primal(show_dynamic),
            start=run("start"),
            wanted=on_primal(wants_dynamic, config=config),
        ),
    )
    start = (state, d_state)
    qs, dyn = run_phases(phases, start, progress)
    qs = start if qs is None else qs
    res, d_res = _result_tangents(
        qs[0], qs[1], None if dyn is None else dyn[0], [] if dyn is None else dyn[1], config
    )
    return _metric_derivatives(res, d_res, paths, theta, metrics, method)


def _initiated(state) -> bool:
    return bool(np.isfinite(np.asarray(state.block_detach_time)[0]))


@functools.partial(jax.jit, static_argnames=("level", "n_trials"))
def _logged_chunk(state, tables, config, *, level, n_trials):
    """(state, times [n_trials], count): at most `n_trials` plain trial steps at column
    `level` (`quasistatic.run_chunk`'s), ending at the step that detaches block 0, and the
    end times (s) of the `count` steps it accepted."""

    def cond(c):
        s, _, _, i = c
        go = quasistatic.running(s, config) & (i < n_trials) & (s.level == level)
        return go & jnp.isnan(s.block_detach_time[0])

    def loop(s, width):
        def body(c):
            s, times, k, i = c
            new = quasistatic.step(s, tables, config, width)
            # a rejected trial leaves t; the next accepted one overwrites the entry
            return new, times.at[k].set(new.t), k + (new.t != s.t), i + 1

        times = jnp.full((n_trials,), jnp.nan, s.t.dtype)
        out, times, k, _ = jax.lax.while_loop(
            cond, body, (s, times, jnp.asarray(0), jnp.asarray(0))
        )
        return out, times, k

    return quasistatic.on_level(state, tables, config, level, loop)


def _edge_block(tables: BondTables, state_bonds, d_tables, d_bonds):
    """Block 0's slots as tables and a bond state of their own (with the tangents of their
    float leaves), one slot an event block: its polymers' steps apply every event of the
    chain's accepted steps."""
    w, n = tables.shape
    idx = jnp.arange(w) * n  # slot j·n + b is column j of block b
    sub = dataclasses.replace(
        jax.tree.map(lambda a: a[idx], tables),  # every [M, ...] array, the statics kept
        shape=(w,),
        block_size=1,
        max_event_blocks=min(tables.max_event_blocks, w),
    )
    bonds = jax.tree.map(lambda a: a[idx], state_bonds)
    return sub, bonds, [d[:, idx] for d in d_tables], [d[:, idx] for d in d_bonds]


def _from_the_edge(
    start, d_start, config, values, basis, paths, theta, metrics, method, chunk_size, progress
):
    """`sensitivity` where the initiation time is the only metric with a derivative: the
    plain run (`simulate`'s steps) logs the times of its accepted steps up to the step
    that detaches block 0 and goes on by `simulate`'s programs; block 0's polymers, stepped
    again through those steps with the tangents (`_edge_replay`), give the derivative."""
    tables, state = start
    d_tables, d_state = d_start
    times = []

    def logged(s):
        s, t, k = _logged_chunk(s, tables, config, level=int(s.level), n_trials=chunk_size)
        times.append(np.asarray(t)[: int(k)])
        return s

    to_edge = Phase(
        chunk=logged,
        done=lambda s: quasistatic_done(s, config) or _initiated(s),
        show=functools.partial(show_quasistatic, config=config),
    )
    stop = drive(to_edge, state, progress)
    phases = chain_phases(
        config,
        programs.narrowing_chunk(tables, config, chunk_size),
        lambda s: programs.dynamic_chunk(s, tables, config, n_trials=chunk_size),
        lambda s: programs.start_dynamic(s, tables, config),
    )
    qs, dyn = run_chain(phases, stop, progress)
    res = to_result(qs, config, dyn)
    d_t = None
    if _initiated(stop):
        log = np.concatenate(times)
        size = 1 << max(int(len(log) - 1).bit_length(), 0)  # few shapes, few compiles
        padded = np.full(size, np.nan)
        padded[: len(log)] = log
        bond_paths = [
            any(getattr(k, "name", None) == "bonds" for k in path)
            for path, x in jax.tree_util.tree_flatten_with_path(state)[0]
            if jnp.issubdtype(jnp.result_type(x), jnp.inexact)
        ]
        d_bonds = [d for d, b in zip(d_state, bond_paths, strict=True) if b]
        sub, bonds, d_sub, d_b = _edge_block(tables, state.bonds, d_tables, d_bonds)
        sub_f, sub_o, sub_spec = _split(sub)
        b_f, b_o, b_spec = _split(bonds)
        t_detach, d_t = _edge_replay(
            sub_f, b_f, (sub_o, b_o), d_sub, d_b, config, values, basis, state.t,
            jnp.asarray(padded), len(log), paths=paths, specs=(sub_spec, b_spec),
        )  # fmt: skip
        if float(t_detach) != float(np.asarray(stop.block_detach_time)[0]):
            raise RuntimeError(
                "sensitivity: block 0's polymers stepped again did not detach when the run's "
                f"did ({float(t_detach)!r} s against {float(stop.block_detach_time[0])!r} s): "
                "please report it (full_tangents=True carries the tangents through the run)"
            )
        d_t = np.asarray(d_t)
    return _edge_sensitivity(res, d_t, paths, theta, metrics, method)


def _edge_sensitivity(res, d_t, paths, theta, metrics, method) -> Sensitivity:
    """The `Sensitivity` of `res` whose initiation time has the derivatives `d_t` [k]
    (None: block 0 did not detach in the quasistatic phase); every other metric asked
    for has none."""

    def derivative(m, name, j):
        return float(d_t[j]) if m == "initiation_time" and d_t is not None else np.nan

    base = crack_metrics(res, method=method)
    return _sensitivity(res, base, derivative, paths, theta, metrics, tangents=None)


@functools.partial(jax.jit, static_argnames=("paths", "specs"))
def _edge_replay(
    sub_f, b_f, others, d_sub, d_b, config, values, basis, t_start, times, count, *, paths, specs
):
    """(block 0's detachment time (s), its tangents [k]): block 0's polymers stepped
    through the chain's accepted steps (`times`, the first `count` valid, from `t_start`).
    The edge block's displacement is imposed (u_0 = v_0 t), so the chain's equilibrium,
    the load its ruptures pass on and its settlement give these polymers nothing: their
    steps are the chain's, value for value, and so are their tangents."""
    sub_o, b_o = others
    sub_spec, b_spec = specs
    t0s = jnp.concatenate([t_start[None], times[:-1]])
    valid = jnp.arange(times.shape[0]) < count

    def detach(sub_f, b_f, v):
        c = with_values(config, paths, v)
        sub, bonds = _join(sub_f, sub_o, sub_spec), _join(b_f, b_o, b_spec)
        params, speed = c.polymer, c.loading.speed

        def one(carry, step):
            bonds, t_detach = carry
            t0, t1, ok = step
            dt = t1 - t0
            x1 = jnp.full(bonds.available_length.shape, speed * t1)
            f, _ = wlc_force_tangent(x1, bonds.available_length, params)
            f = jnp.where(bonds.attached, f, 0.0)
            trial = trial_step(
                bonds, sub, x1, dt, True, params, force=f,
                extension_start=jnp.full(x1.shape, speed * t0),
                precision=c.solver.precision, boundaries=True,
            )  # fmt: skip
            new = commit(bonds, trial, sub, t1, ok, dt, boundaries=True)
            crossed = t1 - (1.0 - trial.event_values.event_time[:, 1]) * dt
            crossed = jnp.max(jnp.where(trial.hit_e, crossed, -jnp.inf))
            gone = ok & jnp.isnan(t_detach) & ~jnp.any(new.attached)
            return (new, jnp.where(gone, jnp.clip(crossed, t0, t1), t_detach)), None

        nan = jnp.asarray(jnp.nan, times.dtype)
        (_, t_detach), _ = jax.lax.scan(one, (bonds, nan), (t0s, times, valid))
        return t_detach

    def jvp(d_sub, d_b, dv):
        return jax.jvp(detach, (sub_f, b_f, values), (d_sub, d_b, dv))

    return jax.vmap(jvp, out_axes=(None, 0))(d_sub, d_b, basis)


def _split_setup(key, config, values, basis, paths):
    """The first (tables, state) and the tangents of their float leaves, apart."""
    (tables, state), d = _setup_tangents(key, config, values, basis, paths)
    n_tables = len(_split(tables)[0])
    return (tables, state), (d[:n_tables], d[n_tables:])


def _metric_derivatives(res, d_res, paths, theta, metrics, method) -> Sensitivity:
    """The `Sensitivity` of the metrics of `res` along the tangents `d_res`."""
    moved = []
    for j in range(len(paths)):
        h = HOST_STEP * (abs(theta[j]) if theta[j] != 0 else 1.0)
        up = crack_metrics(_moved(res, d_res, j, h), method=method)
        down = crack_metrics(_moved(res, d_res, j, -h), method=method)
        moved.append((h, up, down))

    def derivative(m, name, j):
        h, up, down = moved[j]
        return (float(up[name]) - float(down[name])) / (2.0 * h)

    tangents = {p: _tangent_of(d_res, j) for j, p in enumerate(paths)}
    base = crack_metrics(res, method=method)
    return _sensitivity(res, base, derivative, paths, theta, metrics, tangents)


def _sensitivity(res, base, derivative, paths, theta, metrics, tangents) -> Sensitivity:
    """The `Sensitivity` of `res` (its metrics `base`), `derivative(metric, name, j)`
    giving d metric / d parameter j where the metric has one and `res` defines it."""
    derivatives, elasticities, values, reasons = {}, {}, {}, {}
    for m in metrics:
        name = METRICS.get(m, "peak_f_avg" if m == "peak_interface_force" else m)
        value = values[m] = float(base[name])
        has = m in METRICS and np.isfinite(value)
        row = {p: derivative(m, name, j) if has else np.nan for j, p in enumerate(paths)}
        derivatives[m] = row
        elasticities[m] = {
            p: d * theta[j] / value if value != 0 else np.nan
            for j, (p, d) in enumerate(row.items())
        }
        if m in NOT_DEFINED or not np.isfinite(value):
            reasons[m] = _reason(m, name, res)
        elif (why := _dynamic_reason(name, res, base)) is not None:
            derivatives[m] = dict.fromkeys(paths, np.nan)
            elasticities[m] = dict.fromkeys(paths, np.nan)
            reasons[m] = why
        elif not all(np.isfinite(d) for d in row.values()):
            reasons[m] = "a tangent of the run is not finite where its value is: please report it"
    return Sensitivity(
        derivatives=derivatives,
        elasticities=elasticities,
        values=values,
        parameters={p: float(theta[j]) for j, p in enumerate(paths)},
        reasons=reasons,
        result=res,
        tangents=tangents,
    )


def _tangent_of(d_res, j: int):
    """The j-th parameter's tangent of a result (float0 leaves become integer zeros)."""

    def one(x):
        x = np.asarray(x)
        return np.zeros(x.shape[1:], int) if x.dtype == jax.dtypes.float0 else x[j]

    return jax.tree.map(one, d_res)


@dataclasses.dataclass(frozen=True)
class Calibration:
    """What `calibrate` found.

    Attributes:
        parameters: {path: the calibrated value}.
        metrics: {metric: its value in the last run}.
        converged: Every metric within `rtol` of its target in the last run.
        runs: Sensitivity runs made (each one chain run and its tangents).
        history: One dict per run: {"parameters": {...}, "metrics": {...}}.
        config: The config with the calibrated values.
    """

    parameters: dict
    metrics: dict
    converged: bool
    runs: int
    history: list
    config: ChainConfig


def calibrate(
    config: ChainConfig | None,
    key,
    targets: dict,
    wrt,
    *,
    max_runs: int = 5,
    rtol: float = 1e-3,
    chunk_size: int = 2000,
    progress: bool = False,
) -> Calibration:
    """Parameters that put a run's metrics on their targets: Newton's method in the
    logarithms, with the Jacobian of one `sensitivity` run per iteration.

    As many parameters as targets; each step solves E Δln p = ln(target / m), E the
    elasticities, and is capped at a factor of 2 per parameter. Every run uses `key`
    (its polymers drawn anew from the moved parameters with the same uniforms).

    Args:
        config: The starting configuration; None: `ChainConfig()`.
        key: JAX PRNG key; None: `PRNGKey(0)`.
        targets: {metric: target value}, metrics of `METRICS` with positive values.
        wrt: Paths of float fields (see `sensitivity`), as many as `targets`.
        max_runs: Most sensitivity runs.
        rtol: Relative distance to every target at which to stop.
        chunk_size: Trial steps per compiled chunk.
        progress: Draw progress lines on stderr.

    Returns:
        A `Calibration`; `converged` False where `max_runs` runs did not reach `rtol`.

    Raises:
        ValueError: a bad path or metric (`sensitivity`), targets and parameters of
            different counts, a target that is not finite and positive, `max_runs` < 1 or
            `rtol` not in (0, 1).
    """
    config = ChainConfig() if config is None else config
    targets = dict(targets)
    wrt = (wrt,) if isinstance(wrt, str) else tuple(wrt)
    check_config(config)
    paths, metrics = _check(config, wrt, tuple(targets))
    if len(paths) != len(metrics):
        raise ValueError(
            f"calibrate: {len(metrics)} targets need as many parameters, got {len(paths)}"
        )
    for m, v in targets.items():
        if m not in METRICS:
            raise ValueError(f"calibrate: {m!r} has no derivative; targets take {sorted(METRICS)}")
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"calibrate: the target of {m} must be finite and > 0, got {v!r}")
    if not (isinstance(max_runs, int) and max_runs >= 1):
        raise ValueError(f"calibrate: max_runs must be an integer >= 1, got {max_runs!r}")
    if not 0 < rtol < 1:
        raise ValueError(f"calibrate: rtol must be in (0, 1), got {rtol!r}")
    config = config.resolved()
    goal = np.array([float(targets[m]) for m in metrics])
    theta = _values(config, paths)
    history = []
    for _ in range(max_runs):
        current = with_values(config, paths, [float(t) for t in theta])
        sens = sensitivity(
            current, key, wrt=paths, metrics=metrics, chunk_size=chunk_size, progress=progress
        )
        got = np.array([sens.values[m] for m in metrics])
        history.append(
            {
                "parameters": dict(zip(paths, theta.tolist(), strict=True)),
                "metrics": dict(zip(metrics, got.tolist(), strict=True)),
            }
        )
        if np.all(np.abs(got / goal - 1.0) <= rtol):
            break
        e = np.array([[sens.elasticities[m][p] for p in paths] for m in metrics])
        if not np.all(np.isfinite(e)) or not np.all(np.isfinite(got)):
            break  # a metric the run does not define: no Newton step to take
        step = np.linalg.solve(e, np.log(goal / got))
        theta = theta * np.exp(np.clip(step, -np.log(2.0), np.log(2.0)))
    last = history[-1]
    converged = bool(np.all(np.abs(np.array(list(last["metrics"].values())) / goal - 1.0) <= rtol))
    return Calibration(
        parameters=last["parameters"],
        metrics=last["metrics"],
        converged=converged,
        runs=len(history),
        history=history,
        config=with_values(config, paths, list(last["parameters"].values())),
    )
