"""Rate-dependent rupture of sacrificial and end bonds (paper appendix A1; Bell 1978).

Rates (A1.1-A1.3), with F the polymer force of Eq. (1):
  k_break = α0 exp(F Δx_f / kT),  k_form = β0 exp(-F Δx_b / kT),
  k_end   = α_e exp(F Δx_e / kT);
or, with PolymerParams(kinetics="dhs"), for breaking and the end bond the rate of
Dudko, Hummer & Szabo (PRL 96, 108101, 2006) for a barrier ΔG (kT) of shape ν:
  k = k0 u^(1/ν - 1) exp{ΔG [1 - u^(1/ν)]},  u = 1 - ν F Δx / (ΔG kT),
Bell's at ν = 1 (`dhs_log_factor`).
Integrals (A1.7-A1.8), trapezoidal in time, advanced only while the polymer is
being stretched (no rupture on unloading, paper Fig. 5):
  I_s += (k_break N_b - k_form N_f) dt,  N_f = Lc/b - 2 N_b   (reset after each event)
  I_e += k_end dt.
A sacrificial bond breaks when I_s >= θ_s (N_b -= 1, La += next loop); the
polymer detaches when I_e >= θ_e. θ = 1 ("deterministic", the paper) or
θ ~ Exp(1) drawn per event ("stochastic": exact first-passage sampling of the
non-homogeneous Poisson process). All thresholds a polymer will need are drawn
up front, so a run does not depend on how it is stepped, chunked or batched.

Layout. Polymers live on one flat axis of M slots (a population of shape
[..., P] is flattened and padded). The work every polymer needs every step
(force, three Bell factors, the two integrals) is dense; the work only
rupturing polymers need (next loop, new force and rates, dissipated energy,
the event log) is done on the event slots alone, found in two levels (the
blocks of `block_size` slots that hold an event, then the events in them) and
written back by one in-place scatter per array: at most `max_event_blocks`
blocks and events per step, further events wait for the next step (and the
step controller shrinks the step). Events are
applied by masking, never by Python branching, so the same code runs under
jit, vmap and grad.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp

from .._validation import check_int
from ..params import PRECISIONS, PolymerParams, check_thresholds
from .population import Population
from .wlc import wlc_energy, wlc_force, wlc_force_tangent

#: Exponents of the Bell factors are clipped here (exp(700) ~ 1e304 in float64,
#: exp(80) ~ 5.5e34 in float32, SPEC 0): a force this far past any rupture force
#: only ever means "breaks now".
MAX_BELL_EXPONENT = 700.0
MAX_BELL_EXPONENT_F32 = 80.0


def dhs_log_factor(y, barrier, nu):
    """log(k / k0) of the DHS rate law at the Bell exponent y = F Δx / kT, for a barrier
    ΔG = `barrier` (kT) of shape `nu` in (0, 1]: (1/ν - 1) log u + ΔG [1 - u^(1/ν)] with
    u = 1 - ν y / ΔG; y itself (Bell's exponent, to rounding) at ν = 1.

    The law holds while the barrier stands (u > 0). For ν < 1 its rate peaks at
    u* = ((1 - ν)/ΔG)^ν, just short of the force that removes the barrier, and falls to 0
    after it, which no bond does: past u* the rate is held at that peak (k0 e^ΔG times a
    factor near 1: for ΔG = 20, a rupture within nanoseconds). At ν = 1 the law is Bell's
    for every force, u < 0 included."""
    u = 1.0 - nu * y / barrier
    below_one = nu < 1.0
    # every power and log on a positive base in both branches of each `where`, so that
    # the derivatives (with respect to ν too) are those of the law itself, and finite
    u_peak = jnp.where(below_one, jnp.where(below_one, (1.0 - nu) / barrier, 1.0) ** nu, 0.0)
    law = below_one | (u > 0.0)  # at ν = 1 past the barrier: Bell's exponent, y
    u_safe = jnp.where(law, jnp.where(below_one, jnp.maximum(u, u_peak), u), 1.0)
    log_k = (1.0 / nu - 1.0) * jnp.log(u_safe) + barrier * (1.0 - u_safe ** (1.0 / nu))
    return jnp.where(law, log_k, y)


def log_rate_factor(y, params: PolymerParams, barrier=None):
    """log(k / k0) at the Bell exponent y = F Δx / kT: y itself (Bell), or
    `dhs_log_factor` of `barrier` (kT) where params.kinetics is "dhs" and a barrier is
    given (forming has none: it stays Bell's). Not clipped; ν and the barrier take y's
    precision. The one place the rate law is chosen, for the kinetics and the AFM losses."""
    if barrier is None or params.kinetics != "dhs":
        return y
    return dhs_log_factor(y, jnp.asarray(barrier, y.dtype), jnp.asarray(params.nu, y.dtype))


def _rate(rate0, force, distance, params: PolymerParams, barrier=None):
    """rate0 exp(`log_rate_factor`) (Bell's, or the DHS law of `barrier`, kT); the
    exponent clipped."""
    # the parameters take the force's precision, so a float32 kernel stays float32
    dtype = jnp.result_type(force, float)
    cap = MAX_BELL_EXPONENT_F32 if dtype == jnp.float32 else MAX_BELL_EXPONENT
    beta = jnp.asarray(distance / params.kT, dtype)
    exponent = log_rate_factor(force * beta, params, barrier)
    return jnp.asarray(rate0, dtype) * jnp.exp(jnp.minimum(exponent, cap))


def k_break(force, params: PolymerParams):
    """Sacrificial-bond breaking rate (1/s), Eq. (A1.1).

    Args:
        force: Polymer force F (pN); any shape. Its dtype sets the precision of the
            result (float32 stays float32).
        params: Polymer parameters; `kT`, `alpha0` and `dx_break` are read.

    Returns:
        The rate (1/s), of the shape and dtype of `force`: `alpha0` exp(F `dx_break` / kT),
        or with kinetics="dhs" `alpha0` exp(`dhs_log_factor`) of barrier `barrier_break`,
        the exponent clipped at `MAX_BELL_EXPONENT` (float64) or
        `MAX_BELL_EXPONENT_F32` (float32).
    """
    return _rate(params.alpha0, force, params.dx_break, params, params.barrier_break)


def k_form(force, params: PolymerParams):
    """Sacrificial-bond forming rate (1/s), Eq. (A1.2).

    Args:
        force: Polymer force F (pN); any shape. Its dtype sets the precision of the
            result (float32 stays float32).
        params: Polymer parameters; `kT`, `beta0` and `dx_form` are read.

    Returns:
        The rate (1/s), of the shape and dtype of `force`: `beta0` exp(-F `dx_form` / kT),
        the exponent clipped at `MAX_BELL_EXPONENT` (float64) or
        `MAX_BELL_EXPONENT_F32` (float32).
    """
    return _rate(params.beta0, -force, params.dx_form, params)


def k_end(force, params: PolymerParams):
    """End-bond breaking rate (1/s), Eq. (A1.3).

    Args:
        force: Polymer force F (pN); any shape. Its dtype sets the precision of the
            result (float32 stays float32).
        params: Polymer parameters; `kT`, `alpha_end` and `dx_end` are read.

    Returns:
        The rate (1/s), of the shape and dtype of `force`: `alpha_end` exp(F `dx_end` / kT),
        or with kinetics="dhs" `alpha_end` exp(`dhs_log_factor`) of barrier `barrier_end`,
        the exponent clipped at `MAX_BELL_EXPONENT` (float64) or
        `MAX_BELL_EXPONENT_F32` (float32).
    """
    return _rate(params.alpha_end, force, params.dx_end, params, params.barrier_end)


def sacrificial_rate(force, n_intact, contour_length, params: PolymerParams):
    """Integrand of Eq. (A1.7): k_break N_b - k_form N_f (1/s); 0 once N_b = 0."""
    dtype = jnp.result_type(force, float)
    n_b = n_intact.astype(dtype)
    g = k_break(force, params) * n_b
    if params.formation:
        n_free = jnp.asarray(contour_length / params.persistence_length, dtype) - 2.0 * n_b
        g = g - k_form(force, params) * n_free
    return jnp.where(n_intact > 0, g, 0.0)


class BondTables(eqx.Module):
    """What a run of bond kinetics reads but never changes (flat polymer axis M).

    Made by `make_tables`: M is the population's size padded to whole event blocks,
    N its most sacrificial bonds per polymer.

    Attributes:
        contour_length: [M] nm, contour length Lc of each slot (1 for padding).
        hidden_lengths: [M, N] nm, hidden loop lengths in release order.
        n_bonds: [M] int32, sacrificial bonds intact at the start.
        exists: [M] bool, False for padding slots.
        theta_s: [M, N] thresholds θ_s of the successive sacrificial events
            (1, or Exp(1) draws).
        theta_e: [M] end-bond threshold θ_e.
        alpha0_scale: [M] each slot's factor on α0 (1 for padding), or None: every
            slot α0 (`Population.alpha0_scale`).
        alpha_end_scale: [M] each slot's factor on α_e, or None.
        shape: Static: the population shape [..., P] before flattening.
        block_size: Static: slots per event block (at most 32).
        max_event_blocks: Static: most event blocks (and events) applied per step,
            at most the number of blocks.
    """

    contour_length: jax.Array  # [M] nm
    hidden_lengths: jax.Array  # [M, N] nm, release order
    n_bonds: jax.Array  # [M] int32, bonds at the start
    exists: jax.Array  # [M] bool (False for padding)
    theta_s: jax.Array  # [M, N] thresholds of the successive sacrificial events
    theta_e: jax.Array  # [M] end-bond threshold
    shape: tuple = eqx.field(static=True)  # population shape [..., P] before flattening
    block_size: int = eqx.field(static=True)
    max_event_blocks: int = eqx.field(static=True)
    alpha0_scale: jax.Array | None = None  # [M] factor on α0 per slot; None: 1
    alpha_end_scale: jax.Array | None = None  # [M] factor on α_e per slot; None: 1

    @property
    def n_slots(self) -> int:
        return self.contour_length.shape[0]

    @property
    def n_real(self) -> int:
        return math.prod(self.shape)

    def unflatten(self, a):
        """[M, ...] -> [*shape, ...] (padding dropped)."""
        return a[: self.n_real].reshape(self.shape + a.shape[1:])

    def as_slots(self) -> BondTables:
        """These tables as a population of all M slots (`shape` = (M,)): what a compiled
        program takes, so that every population padded to the same slots shares one
        program (the population's own shape is static, and would compile one each)."""
        return dataclasses.replace(self, shape=(self.n_slots,))


class BondState(eqx.Module):
    """Bond state of every polymer slot; fixed shape from step to step.

    Made by `init_bonds`, advanced by `trial_step` and `commit`. M is the slot count
    of the `BondTables`, N their most sacrificial bonds per polymer.

    Attributes:
        available_length: [M] nm, available length La.
        n_intact: [M] int32, intact sacrificial bonds N_b.
        attached: [M] bool, end bond intact (and slot exists).
        integral_s: [M] rate integral I_s, Eq. (A1.7).
        integral_e: [M] rate integral I_e, Eq. (A1.8).
        rate_s: [M] 1/s, integrand of I_s at the current state, in the Bell kernel's
            precision (float32 under "mixed"); the integrals add it in float64.
        rate_e: [M] 1/s, integrand of I_e, likewise.
        theta_now: [M] threshold of the next sacrificial event.
        event_time: [M, N+1] s, time of the k-th loop release, the last column the
            end bond; NaN where none.
        event_extension: [M, N+1] nm, extension at those events; NaN where none.
    """

    available_length: jax.Array  # [M] nm, La
    n_intact: jax.Array  # [M] int32, N_b
    attached: jax.Array  # [M] bool, end bond intact (and slot exists)
    integral_s: jax.Array  # [M] I_s, Eq. (A1.7)
    integral_e: jax.Array  # [M] I_e, Eq. (A1.8)
    # [M] 1/s, integrands of I_s and I_e at the current state, in the Bell kernel's
    # precision (float32 under "mixed": they are float32 values, and half the bytes
    # of four of a step's polymer-sized passes); the integrals add them in float64
    rate_s: jax.Array
    rate_e: jax.Array
    theta_now: jax.Array  # [M] threshold of the next sacrificial event
    event_time: jax.Array  # [M, N+1] s: k-th loop release, last column the end bond; NaN: none
    event_extension: jax.Array  # [M, N+1] nm, extension at those events


class Trial(eqx.Module):
    """A trial step: the candidate state and what the step controller needs."""

    state: BondState  # dense candidate: integrals and rates, events not yet applied
    event_values: BondState  # [E] post-event values of the event slots (log fields: [E, 2])
    force_before: jax.Array  # scalar pN: total force at the new extension, before events
    force_after: jax.Array  # scalar pN: total force after events
    max_overshoot: jax.Array  # max I - θ over the step's events (-inf if none)
    double_event: jax.Array  # bool: some polymer owed two sacrificial events
    deferred: jax.Array  # bool: more event blocks or events than max_event_blocks
    released_force: jax.Array  # pN, sum of force drops by events
    integration_error: jax.Array  # max trapezoid correction |g1 - g0| dt/2 without events
    dissipated: jax.Array  # pN·nm, energy released by the step's events
    work_shift: jax.Array  # pN·nm, 0 with a tangent: the work's moving boundaries (see trial_step)
    n_events: jax.Array  # events applied
    n_regularised: jax.Array  # attached polymers past z_reg
    finite: jax.Array  # bool: all forces and integrals finite
    # the event slots, E = max_event_blocks of them
    slots: jax.Array  # [E] int32 flat slot index (n_slots: none)
    hit_s: jax.Array  # [E] bool, a loop released
    hit_e: jax.Array  # [E] bool, the end bond broke
    broken_before: jax.Array  # [E] int32, loops released before the step
    n_event_blocks: jax.Array  # the larger of event blocks and events (budget: max_event_blocks)
    released_events: jax.Array  # [E] pN, each event slot's force drop f1 - f2


def make_tables(
    population: Population,
    thresholds: str = "deterministic",
    key=None,
    *,
    block_size: int = 32,
    max_event_blocks: int = 64,
) -> BondTables:
    """Flatten a population, pad it to whole blocks and draw every threshold it will need.

    `block_size` (slots per event block) is at most 32: a block's event flags are one
    uint32 word of the event search.

    Args:
        population: The polymers, of shape [..., P] (`Population`).
        thresholds: "deterministic" (every θ = 1, the paper) or "stochastic"
            (θ ~ Exp(1), drawn from `key`).
        key: JAX PRNG key for the stochastic thresholds; unused when deterministic.
        block_size: Slots per event block, 1 to 32.
        max_event_blocks: Most event blocks (and events) applied per step; capped
            at the number of blocks.

    Returns:
        The `BondTables`, M = the population's size rounded up to whole blocks.

    Raises:
        ValueError: `thresholds` is neither mode, `block_size` or `max_event_blocks`
            is below 1, `block_size` exceeds 32, or `thresholds="stochastic"`
            without a `key`.
        TypeError: `block_size` or `max_event_blocks` is not an integer.
    """
    check_thresholds("bond kinetics", thresholds)
    check_int("make_tables", "block_size", block_size, 1)
    if block_size > WORD_BITS:
        raise ValueError(
            f"make_tables.block_size must be <= {WORD_BITS} (a block's event flags are "
            f"the bits of one word), got {block_size}"
        )
    check_int("make_tables", "max_event_blocks", max_event_blocks, 1)
    if thresholds == "stochastic" and key is None:
        raise ValueError("thresholds='stochastic' needs a PRNG key (key=...)")
    shape = tuple(population.contour_length.shape)
    n_bonds_max = population.hidden_lengths.shape[-1]
    m = math.prod(shape)
    m_pad = max(block_size, -(-m // block_size) * block_size)
    pad = m_pad - m

    def flat(a, fill):
        a = a.reshape((m,) + a.shape[len(shape) :])
        widths = [(0, pad)] + [(0, 0)] * (a.ndim - 1)
        return jnp.pad(a, widths, constant_values=fill)

    lc = flat(population.contour_length, 1.0)
    h = flat(population.hidden_lengths, 0.0)
    nb = flat(population.n_bonds.astype(jnp.int32), 0)
    ex = flat(population.exists, False)
    if thresholds == "deterministic":
        th_s = jnp.ones((m_pad, n_bonds_max))
        th_e = jnp.ones((m_pad,))
    else:
        # drawn in the population's own shape, so padding never changes the numbers
        k_s, k_e = jax.random.split(key)
        th_s = flat(jax.random.exponential(k_s, shape + (n_bonds_max,)), 1.0)
        th_e = flat(jax.random.exponential(k_e, shape), 1.0)
    n_blocks = m_pad // block_size

    def scale(a):  # a Population's factors have its shape already
        return None if a is None else flat(a, 1.0)

    return BondTables(
        contour_length=lc,
        hidden_lengths=h,
        n_bonds=nb,
        exists=ex,
        theta_s=th_s,
        theta_e=th_e,
        shape=shape,
        block_size=block_size,
        max_event_blocks=min(max_event_blocks, n_blocks),
        alpha0_scale=scale(population.alpha0_scale),
        alpha_end_scale=scale(population.alpha_end_scale),
    )


def slot_params(params: PolymerParams, tables: BondTables, index) -> PolymerParams:
    """`params` with the α0 and α_e of the slots at `index` (a slice or an index array):
    arrays of the slots' own rates where the tables carry rate factors, `params` itself
    (the same traced program) where they carry none."""
    s0, se = tables.alpha0_scale, tables.alpha_end_scale
    if s0 is None and se is None:
        return params
    alpha0 = params.alpha0 if s0 is None else params.alpha0 * s0[index]
    alpha_end = params.alpha_end if se is None else params.alpha_end * se[index]
    return eqx.tree_at(lambda p: (p.alpha0, p.alpha_end), params, (alpha0, alpha_end))


def _gather_last(table, index):
    """table[m, index[m]] with index clipped into range (0 for an empty table)."""
    n = table.shape[-1]
    if n == 0:
        return jnp.zeros(index.shape, table.dtype)
    idx = jnp.clip(index, 0, n - 1)[..., None]
    return jnp.take_along_axis(table, idx, axis=-1)[..., 0]


def rate_dtype(precision: str):
    """The dtype of the stored Bell integrands (`BondState.rate_s`, `rate_e`) under
    `precision` ("float64" or "mixed"): the kernel's own."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return jnp.float32 if precision == "mixed" else jnp.float64


def init_bonds(
    tables: BondTables, params: PolymerParams, extension=0.0, precision: str = "float64"
) -> BondState:
    """All bonds intact, integrals zero, at `extension` (nm; scalar or [M]).

    `precision` ("float64" or "mixed") is the kinetics kernel's (`SolverParams.precision`):
    the integrands are evaluated and stored in it, as every step does.

    Args:
        tables: The bond tables (`make_tables`).
        params: Polymer parameters (force law and Bell rates).
        extension: Extension (nm) of every slot, scalar or [M], at which the initial
            forces and integrands are evaluated.
        precision: "float64" or "mixed" (float32 integrands).

    Returns:
        The initial `BondState`: La = L0, every bond intact, the attached slots
        those that exist, I_s = I_e = 0, the event log NaN.

    Raises:
        ValueError: `precision` is neither "float64" nor "mixed".
    """
    kernel = rate_dtype(precision)
    params = slot_params(params, tables, slice(None))
    lc = tables.contour_length
    la = lc - jnp.sum(tables.hidden_lengths, axis=-1)
    n_intact = tables.n_bonds
    attached = tables.exists
    x = jnp.broadcast_to(jnp.asarray(extension, dtype=lc.dtype), lc.shape)
    force = jnp.where(attached, wlc_force(x, la, params), 0.0).astype(kernel)
    k = tables.hidden_lengths.shape[-1] + 1
    nan = jnp.full(lc.shape + (k,), jnp.nan)
    g_s = sacrificial_rate(force, n_intact, lc.astype(kernel), params)
    return BondState(
        available_length=la,
        n_intact=n_intact,
        attached=attached,
        integral_s=jnp.zeros_like(lc),
        integral_e=jnp.zeros_like(lc),
        rate_s=jnp.where(attached, g_s, 0.0).astype(kernel),
        rate_e=jnp.where(attached, k_end(force, params), 0.0).astype(kernel),
        theta_now=_gather_last(tables.theta_s, jnp.zeros_like(n_intact)),
        event_time=nan,
        event_extension=nan,
    )


WORD_BITS = 32  # flags per uint32 word of the event compaction (the largest block_size)


def _pack_bits(flags):
    """[n] bool -> [ceil(n / 32)] uint32: flag i is bit i % 32 of word i // 32."""
    n = flags.shape[0]
    w = -(-n // WORD_BITS)
    padded = jnp.zeros((w * WORD_BITS,), jnp.uint32).at[:n].set(flags.astype(jnp.uint32))
    shifts = jnp.arange(WORD_BITS, dtype=jnp.uint32)
    return jnp.sum(padded.reshape(w, WORD_BITS) << shifts, axis=1, dtype=jnp.uint32)


def _first_set_bits(words, size: int, fill: int, bits: int = WORD_BITS):
    """(the flat indices r·bits + i of the first `size` set bits of `words` ([W] uint32;
    bit i of word r, i < bits), in order, `fill` past the last one; their total count).

    `jnp.nonzero(flags, size=size)` without its cumulative sum and scatter over every
    flag (on CPU, 60 us a step for the 8 192 flags of 256 event rows): a prefix sum over
    the W word counts, then, for each output, its word by counting the sums not above
    it and its bit by a five-step popcount bisection."""
    n_words = words.shape[0]
    count = jax.lax.population_count(words).astype(jnp.int32)
    upto = jnp.cumsum(count, dtype=jnp.int32)  # set bits in words 0..r
    j = jnp.arange(size, dtype=jnp.int32)
    # the word holding the j-th set bit: how many prefix sums are <= j, counted over
    # groups of 16 sums, then within the group (two short reductions: XLA rewrites a
    # long one through reduce-window, slow on CPU)
    g = 16
    n_groups = -(-n_words // g)
    upto_g = jnp.concatenate(
        [upto, jnp.full((n_groups * g - n_words,), jnp.iinfo(jnp.int32).max, jnp.int32)]
    ).reshape(n_groups, g)
    hi = jnp.sum(upto_g[None, :, -1] <= j[:, None], axis=1, dtype=jnp.int32)
    hi = jnp.minimum(hi, n_groups - 1)
    lo = jnp.sum(upto_g[hi] <= j[:, None], axis=1, dtype=jnp.int32)
    r = jnp.minimum(hi * g + lo, n_words - 1)
    rank = j - (upto[r] - count[r])  # the wanted bit is the rank-th set bit of word r
    word = words[r]
    pos = jnp.zeros((size,), jnp.uint32)
    for width in (16, 8, 4, 2, 1):  # bisect: set bits in the lower half of the window
        low = jax.lax.population_count((word >> pos) & jnp.uint32((1 << width) - 1))
        upper = rank >= low.astype(jnp.int32)
        pos = pos + jnp.where(upper, jnp.uint32(width), jnp.uint32(0))
        rank = rank - jnp.where(upper, low.astype(jnp.int32), 0)
    total = upto[-1]
    return jnp.where(j < total, r * bits + pos.astype(jnp.int32), fill), total


def polymer_forces(extension, state: BondState, params: PolymerParams):
    """Force (pN) of each slot at `extension` (scalar or [M]) with its current La.

    Args:
        extension: Extension (nm), scalar or [M].
        state: The bond state (its `available_length` and `attached` are read).
        params: Polymer parameters (force law).

    Returns:
        [M] pN, Eq. (1) at `extension` and the slot's La; 0 where detached.
    """
    f = wlc_force(extension, state.available_length, params)
    return jnp.where(state.attached, f, 0.0)


def _rates(f, nb, att, lc, params: PolymerParams, kernel):
    """(g_s, g_e) in the kernel's precision from forces f (pN): the integrands of
    Eqs. (A1.7-A1.8), zero where detached."""
    fk = f.astype(kernel)
    g_s = sacrificial_rate(fk, nb, lc.astype(kernel), params)
    g_e = k_end(fk, params)
    return jnp.where(att, g_s, 0.0).astype(kernel), jnp.where(att, g_e, 0.0).astype(kernel)


class _Advance(eqx.Module):
    """The dense part of a trial step, over its P advanced slots, events not yet applied."""

    force: jax.Array  # [P] pN at the new extension, current La
    rate_s: jax.Array  # [P] 1/s, integrands at the new extension (kernel precision)
    rate_e: jax.Array
    integral_s: jax.Array  # [P] I_s and I_e advanced by the trapezoid
    integral_e: jax.Array
    event: jax.Array  # [P] bool: I_s >= θ (a bond left) or I_e >= θ_e, while loading
    integration_error: jax.Array  # max |g1 - g0| dt/2 over the slots without events
    force_before: jax.Array  # scalar pN, total force
    n_regularised: jax.Array  # attached slots past z_reg
    finite: jax.Array  # bool: the total force and every integral finite


def _advance(state: BondState, tables, x, active, dt, force, lc, params, kernel) -> _Advance:
    """Every advanced slot's force, Bell integrands and trapezoid integrals (Eqs.
    A1.7-A1.8), one event flag, the error estimate: the work of every slot every step
    (kept lean: it sets the throughput)."""
    la = state.available_length
    dtype, m = la.dtype, la.shape[0]
    if force is None:
        # the force law in the kernel's precision too (a float32 WLC is exact to 1e-6
        # relative below z_reg); totals and integrals are float64 either way
        f1 = wlc_force(x.astype(kernel), la.astype(kernel), params).astype(dtype)
        f1 = jnp.where(state.attached, f1, 0.0)
    else:
        f1 = jnp.broadcast_to(jnp.asarray(force, dtype), la.shape)
    g1_s, g1_e = _rates(f1, state.n_intact, state.attached, lc, params, kernel)
    # the trapezoids in float64 (a float32 sum of the two integrands would round)
    g0_s, g0_e = state.rate_s.astype(dtype), state.rate_e.astype(dtype)
    g1_s64, g1_e64 = g1_s.astype(dtype), g1_e.astype(dtype)
    i_s = jnp.where(active, state.integral_s + 0.5 * (g0_s + g1_s64) * dt, state.integral_s)
    i_e = jnp.where(active, state.integral_e + 0.5 * (g0_e + g1_e64) * dt, state.integral_e)
    # one dense event flag: which of the two it is gets worked out on the event slots
    # alone (a flag per kind would be two more polymer-sized passes)
    ev = active & (((state.n_intact > 0) & (i_s >= state.theta_now)) | (i_e >= tables.theta_e[:m]))
    corr = jnp.maximum(jnp.abs(g1_s64 - g0_s), jnp.abs(g1_e64 - g0_e)) * (0.5 * dt)
    corr = jnp.where(active & ~ev, corr, 0.0)
    # a non-finite integral makes the error infinite, and a non-finite force the total
    # force: two reductions the step needs anyway say whether everything is finite (a
    # separate check was one more polymer-sized pass)
    corr = jnp.where(jnp.isfinite(i_s) & jnp.isfinite(i_e), corr, jnp.inf)
    integration_error = jnp.max(corr, initial=0.0)
    force_before = jnp.sum(f1)
    # past z_reg <=> |F| > F(z_reg): the WLC force depends on z = x/La alone and grows
    # with it, so the count reads the step's forces (counted from x/La it was a pass of
    # its own, with a division per slot and an integer reduction)
    f_reg = wlc_force(params.z_reg, 1.0, params)
    past = state.attached & (jnp.abs(f1) > f_reg)
    n_reg = jnp.sum(jnp.where(past, 1.0, 0.0)).astype(jnp.int32)  # exact in float64
    return _Advance(
        force=f1,
        rate_s=g1_s,
        rate_e=g1_e,
        integral_s=i_s,
        integral_e=i_e,
        event=ev,
        integration_error=integration_error,
        force_before=force_before,
        n_regularised=n_reg,
        finite=jnp.isfinite(force_before) & jnp.isfinite(integration_error),
    )


class EventSlots(eqx.Module):
    """Where a step's events are: the slots it applies them at, and how many it had."""

    slots: jax.Array  # [E] int32 flat slot indices, increasing; P (the slot count): none
    n_event_blocks: jax.Array  # blocks holding an event, all of them
    n_events: jax.Array  # events in the first E of those blocks


def event_slots(flags, block_size: int, budget: int) -> EventSlots:
    """The first `budget` set `flags` ([P] bool, P whole blocks of `block_size` slots)
    of the first `budget` blocks holding one, in slot order; E = `budget` entries.

    Compacted in two levels so that no pass scans every slot serially: each block's
    flags are the bits of one word (a reduction the dense pass fuses), the blocks with
    events and then the events in them the first set bits of those words
    (`_first_set_bits`: no cumulative sum or scatter over slots). Events past either
    budget are not found: the caller defers them."""
    c = block_size
    m = flags.shape[0]
    n_blocks = m // c
    block_words = jnp.sum(
        flags.reshape(n_blocks, c).astype(jnp.uint32) << jnp.arange(c, dtype=jnp.uint32),
        axis=1,
        dtype=jnp.uint32,
    )
    rows, n_ev_blocks = _first_set_bits(_pack_bits(block_words != 0), budget, n_blocks)
    row_words = jnp.where(rows < n_blocks, block_words[jnp.minimum(rows, n_blocks - 1)], 0)
    pick, n_ev_slots = _first_set_bits(row_words, budget, budget * c, bits=c)
    row = jnp.minimum(pick // c, budget - 1)
    slot = jnp.where(pick < budget * c, rows[row] * c + pick % c, m)
    # materialised once (a scatter is not fused into its consumers): fused into each
    # gather of the event slots, XLA would redo the search per array (an optimization
    # barrier is removed before fusion on CPU)
    slot = jnp.zeros_like(slot).at[jnp.arange(budget)].set(slot, unique_indices=True)
    return EventSlots(slots=slot, n_event_blocks=n_ev_blocks, n_events=n_ev_slots)


class _Events(eqx.Module):
    """The events of a trial step, worked out on its E event slots alone."""

    values: BondState  # [E] post-event values (log fields: [E, 2] fractions and extensions)
    valid: jax.Array  # [E] bool, the entry is a slot
    hit_s: jax.Array  # [E] bool, a loop released
    hit_e: jax.Array  # [E] bool, the end bond broke
    broken_before: jax.Array  # [E] int32, loops released before the step
    released_events: jax.Array  # [E] pN, force drops f1 - f2
    released_force: jax.Array  # pN, their sum
    dissipated: jax.Array  # pN·nm, energy released
    work_shift: jax.Array  # pN·nm, 0: the external work's moving-boundary term
    max_overshoot: jax.Array  # max I - θ (-inf if none)
    double_event: jax.Array  # bool: some polymer owed two sacrificial events


def _crossing(i0, i1, theta):
    """Where within the step an integral crossed `theta`, as a fraction of the step
    (linear in the integral, whose trapezoid error `integration_tol` bounds)."""
    rise = i1 - i0
    return jnp.clip((theta - i0) / jnp.where(rise > 0, rise, 1.0), 0.0, 1.0)


def materialized(x):
    """`x`, computed once into a buffer of its own. XLA does not fuse a scatter's output
    into its consumers, so loops over [k, m] tangents that read `x` do not each redo the
    work that made it (an optimization barrier does not survive XLA's CPU pipeline)."""
    flat = jnp.reshape(x, (-1,))
    idx = jnp.arange(flat.shape[0])
    out = jnp.zeros_like(flat).at[idx].set(flat, unique_indices=True, indices_are_sorted=True)
    return out.reshape(jnp.shape(x))


def moving_boundary(v):
    """Zero, with the tangent of `v` (MODEL.md, "Derivatives").

    An event is applied at the end of the step it falls in, but it happened at the
    interpolated crossing t*, and t* moves with the parameters. `v` is what the event's
    lateness changes to first order (a rate or force jump times the time or extension
    from t* to the step's end); adding `moving_boundary(v)` to a quantity leaves its
    value bit for bit and gives its derivative the moving-boundary term, as if the event
    had been applied at t*."""
    v = jnp.where(jnp.isfinite(v), v, 0.0)
    return v - jax.lax.stop_gradient(v)


def rate_slopes(
    state: BondState, tables: BondTables, x, params: PolymerParams, exact=False, slots=None
):
    """(dg_s/dx, dg_e/dx), each [m] (1/(s·nm)), of the first m = len(x) slots at
    extensions x (nm) with their La: how each integrand of Eqs. (A1.7-A1.8) moves when
    its polymer is stretched (zero where detached). A chain's derivatives use it for the
    load that a rupture passes on to the other polymers (`study.derivatives`). `slots`
    [m] (int): `state` holds those slots alone (a step's event values), not the first m.

    Bell's rates (`params.kinetics` "bell") are read from the state, which holds them at
    x (`state.rate_s`, `rate_e`: the integrands where the last step ended): d ln k/dF is
    Δx/kT, so dg_e/dx = g_e (Δx_e/kT) k and dg_s/dx = (k_b N_b Δx_b/kT + k_f N_f Δx_f/kT) k
    with k = dF/dx, in the state's precision and one exponential (k_f) a slot, where the
    derivative through the rate law took three, and float64. `exact` (static), and the DHS
    law: forward mode through the force law and the rates, float64 (the reference)."""
    m = x.shape[0]
    la, nb, att = state.available_length[:m], state.n_intact[:m], state.attached[:m]
    index = slice(0, m) if slots is None else jnp.minimum(slots, tables.n_slots - 1)
    lc = tables.contour_length[index]
    params = slot_params(params, tables, index)
    if exact or params.kinetics != "bell":

        def rates(x):
            f = jnp.where(att, wlc_force(x, la.astype(x.dtype), params), 0.0)
            return _rates(f, nb, att, lc, params, x.dtype)

        # the rates are elementwise in x: a tangent of ones gives the Jacobian's diagonal
        return jax.jvp(rates, (x,), (jnp.ones_like(x),))[1]
    kernel = state.rate_s.dtype
    f, k = wlc_force_tangent(x.astype(kernel), la.astype(kernel), params)
    cap = MAX_BELL_EXPONENT_F32 if kernel == jnp.float32 else MAX_BELL_EXPONENT

    def per_force(distance, sign):
        # d ln k / dF where the exponent sign·F·Δx/kT is not clipped, else 0
        beta = jnp.asarray(distance / params.kT, kernel)
        return jnp.where(sign * f * beta < cap, beta, 0.0)

    g_s, g_e = state.rate_s[:m], state.rate_e[:m]  # g_s = k_b N_b - k_f N_f
    formed = 0.0  # k_f N_f
    if params.formation:
        n_free = jnp.asarray(lc / params.persistence_length, kernel) - 2.0 * nb.astype(kernel)
        formed = k_form(f, params) * n_free
    d_s = (g_s + formed) * per_force(params.dx_break, 1.0) + formed * per_force(
        params.dx_form, -1.0
    )
    slope_s = jnp.where(att & (nb > 0), d_s * k, 0.0)
    slope_e = jnp.where(att, g_e * per_force(params.dx_end, 1.0) * k, 0.0)
    return slope_s.astype(x.dtype), slope_e.astype(x.dtype)


def _event_boundaries(hits, fracs, xs, released, rates, integrals, dt, jump):
    """The derivatives' moving boundaries of the event slots (values unchanged, see
    `moving_boundary`): (x_s, x_e, energy shift, I_s, I_e).

    The force drops at the crossing x* rather than at the step's end, so the work up to
    the step's end and the energy the event released change by the drop times x* - x
    (dW/dx = f); the reset integral has run at the new rate since t*, and the end bond's
    at the new rate rather than the old. Where the slots were moved by `jump` (nm) at the
    step's start (a chain's settlement after the last step's ruptures), the crossing lies
    on the path from x0 + jump to x, not from x0: its extension gains the tangent of
    (1 - frac) jump."""
    sg = jax.lax.stop_gradient
    (ev_s, ev_e, att_new), (frac_s, frac_e), (x_s, x_e, x) = hits, fracs, xs
    (g2_s, g2_e, g1_e), (i_s, i_e) = rates, integrals
    if jump is not None:
        x_s = x_s + moving_boundary((1.0 - frac_s) * jump)
        x_e = x_e + moving_boundary((1.0 - frac_e) * jump)
    dtype = i_s.dtype
    x_star = jnp.where(ev_e, x_e, x_s)
    late_s = (1.0 - frac_s) * dt  # s from the loop's release to the step's end
    shift = jnp.where(ev_s | ev_e, moving_boundary(sg(released) * (x_star - x)), 0.0)
    since_s = moving_boundary(sg(g2_s.astype(dtype)) * late_s)
    end_rate_jump = moving_boundary(sg(g2_e.astype(dtype) - g1_e.astype(dtype)) * late_s)
    integral_s = jnp.where(ev_s, since_s, i_s)
    integral_e = i_e + jnp.where(ev_s & att_new, end_rate_jump, 0.0)
    return x_s, x_e, shift, integral_s, integral_e


def _apply_events(
    state,
    tables,
    dense: _Advance,
    slot,
    x,
    x0,
    dt,
    active,
    lc,
    params,
    kernel,
    boundaries,
    jump=None,
):
    """The work of a rupture, on the event slots `slot` ([E], P: none) alone: a sacrificial
    bond breaks (N_b -= 1, La += the next hidden loop, the integral reset, the next
    threshold), the end bond breaks (detached), the new force and rates, the force
    drop, the dissipated energy W(x, La) - W(x, La'), and the log's crossings.
    `boundaries` (static): add the derivatives' moving-boundary terms, which need the
    step's length `dt` (s); without them the traced program is the primal's alone.
    `jump` ([M] nm or None): how far each slot was moved at the step's start by the last
    step's ruptures (a chain's settlement), which the interpolation from x0 spreads over
    the step; with `boundaries`, the crossings' extensions get the tangent of a start
    past the jump."""
    m = state.available_length.shape[0]
    valid = slot < m

    def take(a):
        return jnp.take(a, jnp.minimum(slot, m - 1), axis=0)

    params = slot_params(params, tables, jnp.minimum(slot, m - 1))  # the event slots' rates

    e_la, e_nb, e_att = take(state.available_length), take(state.n_intact), take(state.attached)
    e_lc, e_x, e_x0, e_f1 = take(lc), take(x), take(x0), take(dense.force)
    e_is0, e_ie0 = take(state.integral_s), take(state.integral_e)
    e_is, e_ie = take(dense.integral_s), take(dense.integral_e)
    e_theta, e_theta_e = take(state.theta_now), take(tables.theta_e[:m])
    e_active = take(active) & valid
    e_ev_s = e_active & (e_nb > 0) & (e_is >= e_theta)  # the dense flag's two halves
    e_ev_e = e_active & (e_ie >= e_theta_e)
    e_broken = take(tables.n_bonds) - e_nb
    e_loop = _gather_last(take(tables.hidden_lengths), e_broken)
    e_theta_next = _gather_last(take(tables.theta_s), e_broken + 1)

    la_new = jnp.where(e_ev_s, e_la + e_loop, e_la)
    nb_new = jnp.where(e_ev_s, e_nb - 1, e_nb)
    att_new = e_att & ~e_ev_e
    f2 = jnp.where(att_new, wlc_force(e_x, la_new, params), 0.0)
    g2_s, g2_e = _rates(f2, nb_new, att_new, e_lc, params, kernel)
    e_any = e_ev_s | e_ev_e

    e_released = jnp.where(e_any, e_f1 - f2, 0.0)
    released = jnp.sum(e_released)
    frac_s = _crossing(e_is0, e_is, e_theta)
    frac_e = _crossing(e_ie0, e_ie, e_theta_e)
    x_s, x_e = e_x0 + frac_s * (e_x - e_x0), e_x0 + frac_e * (e_x - e_x0)
    u_old = wlc_energy(e_x, e_la, params)
    u_new = jnp.where(att_new, wlc_energy(e_x, la_new, params), 0.0)
    released_energy = u_old - u_new
    integral_s = jnp.where(e_ev_s, 0.0, e_is)
    integral_e = e_ie
    work_shift = jnp.zeros((), e_is.dtype)
    if boundaries:
        x_s, x_e, shift, integral_s, integral_e = _event_boundaries(
            (e_ev_s, e_ev_e, att_new), (frac_s, frac_e), (x_s, x_e, e_x),
            e_released, (g2_s, g2_e, take(dense.rate_e)), (e_is, e_ie), dt,
            None if jump is None else take(jump),
        )  # fmt: skip
        released_energy = released_energy + shift
        work_shift = jnp.sum(shift)
    dissipated = jnp.sum(jnp.where(e_any, released_energy, 0.0))
    over = jnp.maximum(
        jnp.where(e_ev_s, e_is - e_theta, -jnp.inf), jnp.where(e_ev_e, e_ie - e_theta_e, -jnp.inf)
    )
    max_overshoot = jnp.max(over, initial=-jnp.inf)
    double = jnp.any(e_ev_s & (nb_new > 0) & (e_is - e_theta >= e_theta_next))
    values = BondState(
        available_length=la_new,
        n_intact=nb_new,
        attached=att_new,
        integral_s=integral_s,
        integral_e=integral_e,
        rate_s=g2_s,
        rate_e=g2_e,
        theta_now=jnp.where(e_ev_s, e_theta_next, e_theta),
        # [E, 2]: (sacrificial, end) crossing as a fraction of the step, and its extension
        event_time=jnp.stack([frac_s, frac_e], axis=-1),
        event_extension=jnp.stack([x_s, x_e], -1),
    )
    return _Events(
        values=values,
        valid=valid,
        hit_s=e_ev_s,
        hit_e=e_ev_e,
        broken_before=e_broken,
        released_events=e_released,
        released_force=released,
        dissipated=dissipated,
        work_shift=work_shift,
        max_overshoot=max_overshoot,
        double_event=double,
    )


def _advanced_slots(state: BondState, tables: BondTables, precision: str, n_active) -> int:
    """The number P of slots a trial step advances, its arguments checked."""
    if precision not in PRECISIONS:
        raise ValueError(f"trial_step: precision must be one of {PRECISIONS}, got {precision!r}")
    c = tables.block_size
    m = tables.n_slots if n_active is None else n_active
    if m % c or not 0 < m <= tables.n_slots:
        raise ValueError(f"trial_step: n_active ({m}) must be whole event blocks of {c} slots")
    kernel = rate_dtype(precision)
    if state.rate_s.dtype != kernel or state.rate_e.dtype != kernel:
        raise ValueError(
            f"trial_step: the state's integrands are {state.rate_s.dtype}, precision "
            f"{precision!r} keeps them {jnp.dtype(kernel)} (make the state with "
            f"init_bonds(..., precision={precision!r}))"
        )
    return m


def trial_step(
    state: BondState,
    tables: BondTables,
    extension,
    dt,
    loading,
    params: PolymerParams,
    *,
    force=None,
    extension_start=None,
    precision: str = "float64",
    n_active: int | None = None,
    boundaries: bool = False,
    extension_jump=None,
) -> Trial:
    """Advance the rate integrals over one step ending at `extension` (nm; scalar or [P]).

    `loading` (bool, scalar or [M]) says where the extension grew during the
    step; elsewhere the integrals are frozen. `force` [M] (pN), if given, is
    every slot's force at `extension` with its current La, already computed by
    the caller (the last Newton evaluation): the kernel then evaluates no WLC.
    `extension_start` (nm) is the extension at the step's start, for the event
    log's interpolation. `precision` ("float64" or "mixed") is the arithmetic of
    the Bell factors, and the dtype the state's integrands are kept in (`init_bonds`
    with the same `precision` makes the state); the rate integrals are float64 either
    way. `n_active` (static, a multiple of the event block size): only the first P = n_active
    slots are advanced, the caller guaranteeing that every slot past them is
    detached (whose integrals and rates are frozen anyway, so the result is the
    same); per-slot arguments and the candidate's dense fields are then [P]. The
    candidate is accepted with `commit` or dropped by the caller.

    Args:
        state: The bond state at the step's start (`BondState`).
        tables: The bond tables (`BondTables`).
        extension: Extension (nm) at the step's end, scalar or [P].
        dt: Step length (s).
        loading: Bool, scalar or [M]: where the extension grew during the step.
        params: Polymer parameters (force law and Bell rates).
        force: Optional [M] pN, each slot's force at `extension` with its current La;
            None: evaluated here.
        extension_start: Optional extension (nm) at the step's start, for the event
            log's interpolation; None: `extension`.
        precision: "float64" or "mixed", as the state was made with.
        n_active: Static slot count P, a multiple of the block size; None: every slot.
        boundaries: Static: give the derivatives the moving-boundary terms of events
            applied at the step's end rather than at their crossings (MODEL.md,
            "Derivatives"); the values are the same either way.
        extension_jump: Optional [P] nm, how far each slot was moved at the step's
            start by the last step's ruptures (a chain's settlement); with
            `boundaries`, a crossing's extension gets the tangent of its share of it.

    Returns:
        A `Trial`: the candidate state (integrals and rates advanced, events not yet
        applied), the post-event values of the event slots, and what the step
        controller reads (forces before and after events (pN), the largest threshold
        overshoot, the trapezoid correction, the released force (pN) and dissipated
        energy (pN·nm), event counts, and whether events were deferred).

    Raises:
        ValueError: `precision` is neither mode, `n_active` is not a whole number of
            event blocks within the slot count, or the state's integrands are not
            in `precision`'s dtype.
    """
    m = _advanced_slots(state, tables, precision, n_active)
    c, kernel = tables.block_size, rate_dtype(precision)
    budget = tables.max_event_blocks  # the same budget whatever P: the same step control
    lc = tables.contour_length[:m]
    state_full = state
    state = jax.tree.map(lambda a: a[:m], state)
    dtype, shape = state.available_length.dtype, state.available_length.shape
    x = jnp.broadcast_to(jnp.asarray(extension, dtype), shape)
    x0 = (
        x
        if extension_start is None
        else jnp.broadcast_to(jnp.asarray(extension_start, dtype), shape)
    )
    active = state.attached & jnp.broadcast_to(loading, shape)
    dense = _advance(
        state, tables, x, active, dt, force, lc, slot_params(params, tables, slice(0, m)), kernel
    )
    found = event_slots(dense.event, c, budget)
    jump = None if extension_jump is None else jnp.broadcast_to(extension_jump, shape)
    ev = _apply_events(
        state, tables, dense, found.slots, x, x0, dt, active, lc, params, kernel, boundaries, jump
    )
    # the dense fields (integrals and rates) are the P advanced slots; the rest is the
    # state's. Events beyond the budgets are not applied: the candidate keeps their
    # integrals over threshold, so they fire next step
    cand = eqx.tree_at(
        lambda s: (s.integral_s, s.integral_e, s.rate_s, s.rate_e),
        state_full,
        (dense.integral_s, dense.integral_e, dense.rate_s, dense.rate_e),
    )
    return Trial(
        state=cand,
        event_values=ev.values,
        force_before=dense.force_before,
        force_after=dense.force_before - ev.released_force,
        max_overshoot=ev.max_overshoot,
        double_event=ev.double_event,
        deferred=(found.n_event_blocks > budget) | (found.n_events > budget),
        released_force=ev.released_force,
        integration_error=dense.integration_error,
        dissipated=ev.dissipated,
        work_shift=ev.work_shift,
        n_events=jnp.sum(ev.hit_s, dtype=jnp.int32) + jnp.sum(ev.hit_e, dtype=jnp.int32),
        n_regularised=dense.n_regularised,
        finite=dense.finite,
        slots=jnp.where(ev.valid, found.slots, tables.n_slots),
        hit_s=ev.hit_s,
        hit_e=ev.hit_e,
        broken_before=ev.broken_before,
        n_event_blocks=jnp.maximum(found.n_event_blocks, found.n_events),
        released_events=ev.released_events,
    )


def hold_time(state: BondState, tables: BondTables, force_low, force_high, params, tol, index=None):
    """How long (s, per slot [M]) the bonds of `state` can be held, unchanged, while each
    slot's force stays within [`force_low`, `force_high`] (pN, [M]; with `index`, an
    index array of slots, those slots' alone, [K] each): a bound on the time
    before its rate integrals could reach their thresholds, and on the step whose
    trapezoid correction |g1 - g0| Δt/2 (`integration_tol`-like `tol`, units of I) stays
    within `tol`.

    The breaking rates grow with the force and the forming rate falls (Bell's law, and
    DHS's, held at its peak past it), so on the range each integrand is at most its value
    at one end: a rate integral rises by at most that times the time held, and one
    trapezoid over the whole time errs by at most half that. Detached slots, and
    sacrificial integrals of polymers without bonds, never limit it (inf); a slot at its
    threshold gives 0."""
    at = slice(None) if index is None else index
    p = slot_params(params, tables, at)
    dtype = state.integral_s.dtype
    lo, hi = (jnp.asarray(f, dtype) for f in (force_low, force_high))
    attached, n_intact = state.attached[at], state.n_intact[at]
    has_bonds = attached & (n_intact > 0)
    n_b = n_intact.astype(dtype)
    g_s = k_break(hi, p) * n_b  # I_s rises at most this fast
    g_abs = g_s
    if params.formation:
        n_free = tables.contour_length[at] / params.persistence_length - 2.0 * n_b
        g_abs = g_s + k_form(lo, p) * jnp.maximum(n_free, 0.0)
    g_e = k_end(hi, p)
    tiny = jnp.finfo(dtype).tiny

    def limit(room, rate, where):
        return jnp.where(where, room / jnp.maximum(rate, tiny), jnp.inf)

    room_s = jnp.maximum(state.theta_now[at] - state.integral_s[at], 0.0)
    room_e = jnp.maximum(tables.theta_e[at] - state.integral_e[at], 0.0)
    g_any = jnp.maximum(jnp.where(has_bonds, g_abs, 0.0), g_e)
    return jnp.minimum(
        jnp.minimum(limit(room_s, g_s, has_bonds), limit(room_e, g_e, attached)),
        limit(2.0 * tol, g_any, attached),
    )


def bond_prefix(bonds: BondState, p: int) -> BondState:
    """The first `p` slots of every bond array: the carry of a loop at a narrow level.

    The slots past a level's prefix are detached and never change, and a loop that
    carries the prefix alone keeps its in-place updates and selects to it (carried
    whole, each step's selects went through slow in-place slice updates)."""
    return jax.tree.map(lambda a: a[:p], bonds)


def with_prefix(whole: BondState, part: BondState) -> BondState:
    """`whole` with its leading slots replaced by `part` (a narrow loop's carry written back)."""
    return jax.tree.map(lambda w, q: w.at[: q.shape[0]].set(q), whole, part)


def halving_ladder(count: int, n_levels: int, unit: int, least: int, floor: int) -> tuple:
    """The level sizes a step program is compiled for (static ints): `count`, then each
    half the last rounded up to whole `unit`s, `n_levels` in all, halving only a size of
    at least two `least` and stopping before a half below `floor` (MODEL.md, "Slot
    layout"). In slots for both solvers: a pull's prefixes in event blocks
    (`unit = least = block_size`), a chain's widths in polymer columns (`unit` = one
    column of slots, `least` = 8 columns)."""
    out = [count]
    while len(out) < n_levels and out[-1] >= 2 * least:
        half = -(-out[-1] // (2 * unit)) * unit
        if half < floor:
            break
        out.append(half)
    return tuple(out)


def narrowest(attached, bounds: tuple):
    """Index of the last of `bounds` (slot counts, decreasing, static) that still holds
    every attached slot of `attached` (a prefix of the slots: all attached ones lie in it).

    Counted as the bounds past which no slot is attached: reductions over the boolean
    array alone (finding the last attached index took an index array, 8 bytes a slot
    written and read every step)."""
    n = attached.shape[0]
    inside = [b for b in bounds[1:] if b < n]  # bounds past the array's end hold
    level = jnp.asarray(len(bounds) - 1 - len(inside), jnp.int32)
    if inside:
        g = math.gcd(n, *inside)  # one pass over the flags, in groups that no bound splits
        groups = attached.reshape(n // g, g).any(axis=1)
        for b in inside:
            level = level + ~jnp.any(groups[b // g :])
    return level


def after_reads(accept, trial: Trial, *more):
    """`accept`, unchanged, made to depend on every value the trial read from the old
    bond state and that the accept flag does not already depend on (the event slots'
    log and energy; `more`: the caller's own reads). `commit` writes the bond arrays
    in place under this flag; XLA copies an array (400 kB a step at paper scale)
    unless every read of its old values provably comes first, and only a data
    dependency proves it. Nothing exceeds inf, so the flag's value never changes (not
    even for a NaN)."""
    ev = trial.event_values
    reads = (ev.event_time, ev.event_extension, trial.dissipated, trial.n_regularised, *more)
    total = sum(jnp.sum(jnp.asarray(r, jnp.float64)) for r in reads)
    return accept & ~(total > jnp.inf)


def commit(
    state: BondState, trial: Trial, tables: BondTables, time, accept, dt=0.0, boundaries=False
):
    """The new state: the trial's candidate with its events applied and logged, if `accept`.

    Dense arrays are selected by masking (over the trial's P advanced slots, in place);
    each event slot's new values are scattered in place, one scatter of at most
    max_event_blocks entries per array (a rejected step scatters to no slot). `time` (s)
    is the step's end and `dt` its length: the log holds each event's interpolated
    crossing time and extension.

    Args:
        state: The bond state the trial started from (`BondState`).
        trial: The trial step (`trial_step`).
        tables: The bond tables (`BondTables`).
        time: Time (s) at the step's end.
        accept: Bool scalar: apply the trial (False leaves `state` as it was).
        dt: Step length (s), for the log's interpolated crossing times.
        boundaries: Static: the trial was made with `boundaries=True`; the end-bond
            integrals of its event slots then carry their moving-boundary terms.

    Returns:
        The new `BondState`: where `accept`, the trial's integrals and rates, its
        events applied (La, N_b, attachment, thresholds) and logged; else `state`'s
        values.
    """
    m = tables.n_slots
    k = state.event_time.shape[-1]
    ev = trial.event_values
    cand = trial.state
    p = cand.integral_s.shape[0]
    # the flag materialised once: fused into the in-place updates below, its whole scalar
    # computation (the step controller's verdict) was redone for every slot, the loads
    # not hoisted past the aliased writes (200 us a step at 12 512 slots)
    accept = materialized(jnp.stack([accept, accept]))[0]
    slot = jnp.where(accept, trial.slots, m)  # m: dropped

    # the event slots are distinct (the rest are m, dropped): unique_indices lets a
    # tangent be scattered like its value, where a scatter that may collide is
    # differentiated through a scatter of ids and selects over the whole log (8 passes
    # over [P, N+1] a step; 4x the run at 10^4 polymers)
    def put(dense, values, where=None):
        idx = slot if where is None else jnp.where(where, slot, m)
        return dense.at[idx].set(values.astype(dense.dtype), mode="drop", unique_indices=True)

    def put_log(log, column, values, hit):
        idx = jnp.where(hit, slot, m)
        return log.at[idx, column].set(values, mode="drop", unique_indices=True)

    frac, x_ev = ev.event_time, ev.event_extension
    t_s, t_e = time - (1.0 - frac[:, 0]) * dt, time - (1.0 - frac[:, 1]) * dt

    def keep(new, old):  # the P advanced slots take the candidate's values
        return old.at[:p].set(jnp.where(accept, new, old[:p]))

    event_time = put_log(state.event_time, trial.broken_before, t_s, trial.hit_s)
    event_time = put_log(event_time, k - 1, t_e, trial.hit_e)
    event_ext = put_log(state.event_extension, trial.broken_before, x_ev[:, 0], trial.hit_s)
    event_ext = put_log(event_ext, k - 1, x_ev[:, 1], trial.hit_e)
    return BondState(
        available_length=put(state.available_length, ev.available_length),
        n_intact=put(state.n_intact, ev.n_intact),
        attached=put(state.attached, ev.attached),
        integral_s=put(keep(cand.integral_s, state.integral_s), ev.integral_s),
        integral_e=(
            put(keep(cand.integral_e, state.integral_e), ev.integral_e)
            if boundaries
            else keep(cand.integral_e, state.integral_e)  # no event changes its value
        ),
        rate_s=put(keep(cand.rate_s, state.rate_s), ev.rate_s),
        rate_e=put(keep(cand.rate_e, state.rate_e), ev.rate_e),
        theta_now=put(state.theta_now, ev.theta_now),
        event_time=event_time,
        event_extension=event_ext,
    )
