"""Polymer populations: contour lengths, hidden loops, bond counts (paper 2.2-2.3).

A `Population` is a fixed-shape pytree: `P` polymer slots, each with up to
`N_max` hidden loops. Slots that hold no polymer have `exists = False` and carry
no force; polymers with fewer bonds than `N_max` have `n_bonds < N_max` and
zero-length loops past their count. So populations of different size or bond
number pad to one shape and a sweep over D or N is one vmapped batch.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validation import check_count, check_positive, is_concrete, require_x64, show
from ..params import PopulationParams


class Population(eqx.Module):
    """A set of polymers with sacrificial bonds and hidden length.

    Loops are released in the order stored (column 0 first).

    Args:
        contour_length: [P] nm, contour lengths Lc (leading batch axes allowed).
        hidden_lengths: [P, N_max] nm, loop lengths in release order ([P] is taken
            as N_max = 1).
        n_bonds: Intact sacrificial bonds at the start, scalar or [P]; None: N_max.
        exists: Bool, scalar or [P], False for padding slots; None: all True.
        alpha0_scale: [P] (or scalar), each polymer's factor on α0: its sacrificial
            bonds break at α0 · alpha0_scale (rate heterogeneity); None: 1 for all.
        alpha_end_scale: [P] (or scalar), likewise on the end bond's α_e.

    Attributes:
        contour_length: [P] nm, Lc.
        hidden_lengths: [P, N_max] nm, loop lengths in release order.
        n_bonds: [P] int, intact sacrificial bonds at the start (<= N_max).
        exists: [P] bool, False for padding slots.
        alpha0_scale: [P] factor on α0 per polymer, or None (every polymer α0).
        alpha_end_scale: [P] factor on α_e per polymer, or None.

    Raises:
        ValueError: `hidden_lengths` does not match `contour_length`'s shape, or
            (for concrete values) a contour length of an existing slot is not
            positive, a loop is negative or not finite, `n_bonds` exceeds N_max,
            an existing polymer's L0 = Lc - sum(loops) is not positive, or a rate
            scale is not finite and positive.
        TypeError: `n_bonds` is not a number.
    """

    contour_length: jax.Array  # [P] nm, Lc
    hidden_lengths: jax.Array  # [P, N_max] nm, loop lengths in release order
    n_bonds: jax.Array  # [P] int, intact sacrificial bonds at the start (<= N_max)
    exists: jax.Array  # [P] bool, False for padding slots
    # [P] factors on α0 and α_e of each polymer (rate heterogeneity); None: 1 for all,
    # and the compiled programs are those of a population without them
    alpha0_scale: jax.Array | None
    alpha_end_scale: jax.Array | None

    def __init__(
        self,
        contour_length,
        hidden_lengths,
        n_bonds=None,
        exists=None,
        alpha0_scale=None,
        alpha_end_scale=None,
    ):
        lc = jnp.asarray(contour_length, dtype=float)
        h = jnp.asarray(hidden_lengths, dtype=float)
        if h.ndim == lc.ndim:  # [P] given for N = 1: promote
            h = h[..., None]
        if lc.ndim < 1 or h.shape[:-1] != lc.shape:
            raise ValueError(
                "Population.hidden_lengths must have shape [P, N] with "
                f"P = len(contour_length) = {lc.shape}, got {h.shape}"
            )
        n_max = h.shape[-1]
        if n_bonds is None:
            nb = jnp.full(lc.shape, n_max, dtype=jnp.int32)
        else:
            check_count("Population", "n_bonds", n_bonds)
            nb = jnp.broadcast_to(jnp.asarray(n_bonds), lc.shape).astype(jnp.int32)
        ex = (
            jnp.ones(lc.shape, dtype=bool)
            if exists is None
            else jnp.broadcast_to(jnp.asarray(exists, dtype=bool), lc.shape)
        )
        if is_concrete(lc) and is_concrete(h) and is_concrete(nb) and is_concrete(ex):
            _check_population_values(np.asarray(lc), np.asarray(h), np.asarray(nb), np.asarray(ex))
        self.contour_length = lc
        self.hidden_lengths = h
        self.n_bonds = nb
        self.exists = ex
        self.alpha0_scale = _rate_scale("alpha0_scale", alpha0_scale, lc.shape)
        self.alpha_end_scale = _rate_scale("alpha_end_scale", alpha_end_scale, lc.shape)

    @property
    def n_polymers(self) -> int:
        """Number of slots P (padding included)."""
        return self.contour_length.shape[-1]

    @property
    def max_bonds(self) -> int:
        return self.hidden_lengths.shape[-1]

    @property
    def initial_length(self) -> jax.Array:
        """L0 = Lc - sum of the loops (nm)."""
        return self.contour_length - jnp.sum(self.hidden_lengths, axis=-1)

    def available_length_table(self) -> jax.Array:
        """[P, N_max + 1] nm: La after k loops released, k = 0..N_max."""
        cum = jnp.cumsum(self.hidden_lengths, axis=-1)
        zero = jnp.zeros_like(self.contour_length)[..., None]
        return self.initial_length[..., None] + jnp.concatenate([zero, cum], axis=-1)


def _rate_scale(name, value, shape):
    """A per-polymer rate factor as a float array of `shape` (None stays None)."""
    if value is None:
        return None
    a = jnp.asarray(value, dtype=float)
    try:
        a = jnp.broadcast_to(a, shape)
    except ValueError:
        raise ValueError(
            f"Population.{name} must be a scalar or of the shape of contour_length "
            f"{shape}, got {a.shape}"
        ) from None
    if is_concrete(a):
        check_positive("Population", name, np.asarray(a))
    return a


def _check_population_values(lc, h, nb, ex):
    if lc.size == 0:
        return
    check_positive("Population", "contour_length", np.where(ex, lc, 1.0))
    if np.any(~np.isfinite(h)) or np.any(h < 0):
        raise ValueError("Population.hidden_lengths must be finite and >= 0")
    if np.any(nb > h.shape[-1]):
        raise ValueError(
            f"Population.n_bonds must not exceed the loops stored ({h.shape[-1]}), "
            f"got {int(nb.max())}"
        )
    l0 = lc - h.sum(axis=-1)
    bad = ex & (l0 <= 0)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(
            "Population: initial available length L0 = Lc - sum(hidden) must be "
            f"> 0; polymer {i} has L0 = {show(l0.ravel()[i])} nm"
        )


def sample_population(
    key,
    n_polymers,
    n_bonds,
    params: PopulationParams | None = None,
    *,
    max_polymers: int | None = None,
    max_bonds: int | None = None,
    max_redraws: int = 64,
) -> Population:
    """Draw polymers as in paper 2.3: Lc ~ U(lc_min, lc_max), loops ~ U(0, C·Lc/N).

    A polymer whose L0 = Lc - sum(loops) is not above `min_initial_length` is
    redrawn whole. `n_polymers` and `n_bonds` may be traced (e.g. vmapped over a
    density sweep) when the static `max_polymers` / `max_bonds` give the padded
    shape; slots past `n_polymers` have `exists = False`. The same key gives the
    same first polymers whatever the padding.

    Args:
        key: JAX PRNG key.
        n_polymers: Number of polymers P (may be traced with `max_polymers` given).
        n_bonds: Sacrificial bonds per polymer N (may be traced with `max_bonds` given).
        params: Population parameters (`lc_min`, `lc_max`, `hidden_coeff`,
            `min_initial_length` are read); None: the defaults.
        max_polymers: Static padded slot count; None: `n_polymers`.
        max_bonds: Static padded loop count; None: `n_bonds`.
        max_redraws: Most redraws of a polymer whose L0 is too short; one still
            too short after them has its loops scaled so L0 = `min_initial_length`.

    Returns:
        A `Population` of shape [max_polymers] with [max_polymers, max_bonds] loops.

    Raises:
        RuntimeError: float64 is not enabled.
        ValueError: a traced `n_polymers` / `n_bonds` without `max_polymers` /
            `max_bonds`, a negative or non-integer count, or a count above its maximum.
        TypeError: a count is not a number.
    """
    require_x64()
    params = PopulationParams() if params is None else params
    if not isinstance(params, PopulationParams):
        raise TypeError(f"sample_population: params must be a PopulationParams, got {params!r}")
    check_count("sample_population", "n_polymers", n_polymers)
    check_count("sample_population", "n_bonds", n_bonds)
    if max_polymers is None:
        if not is_concrete(n_polymers):
            raise ValueError("sample_population: a traced n_polymers needs max_polymers")
        max_polymers = int(n_polymers)
    if max_bonds is None:
        if not is_concrete(n_bonds):
            raise ValueError("sample_population: a traced n_bonds needs max_bonds")
        max_bonds = int(n_bonds)
    check_count("sample_population", "max_polymers", max_polymers)
    check_count("sample_population", "max_bonds", max_bonds)
    if is_concrete(n_polymers) and int(n_polymers) > max_polymers:
        raise ValueError(
            f"sample_population: n_polymers ({n_polymers}) exceeds max_polymers ({max_polymers})"
        )
    if is_concrete(n_bonds) and int(n_bonds) > max_bonds:
        raise ValueError(f"sample_population: n_bonds ({n_bonds}) exceeds max_bonds ({max_bonds})")
    slot_keys, fields = _sample(
        key, n_polymers, n_bonds, params, max_polymers, max_bonds, max_redraws
    )
    # the rate factors' exponentials outside the draw's program: compiled within it, XLA's
    # exp may round otherwise in the last bit, lane by lane
    return Population(**fields, **_rate_scales(slot_keys, params))


# one program per shape (the draw's ops one by one would each be a program of their own)
@functools.partial(jax.jit, static_argnames=("max_polymers", "max_bonds", "max_redraws"))
def _sample(key, n_polymers, n_bonds, params, max_polymers, max_bonds, max_redraws):
    """(slot keys, the Population's fields but the rate factors) of `sample_population`."""
    n_bonds = jnp.asarray(n_bonds, dtype=jnp.int32)
    # each slot has its own key stream, so slot i is the same whatever max_polymers
    slot_keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(max_polymers))
    bond_index = jnp.arange(max_bonds)

    def draw(k, attempt):
        k = jax.random.fold_in(k, attempt)
        k_lc, k_h = jax.random.split(k)
        lc = jax.random.uniform(k_lc, (), minval=params.lc_min, maxval=params.lc_max)
        u = jax.random.uniform(k_h, (max_bonds,))
        span = params.hidden_coeff * lc / jnp.maximum(n_bonds, 1)
        h = jnp.where(bond_index < n_bonds, u * span, 0.0)
        return lc, h

    def one_slot(k):
        def cond(carry):
            attempt, lc, h = carry
            ok = lc - jnp.sum(h) > params.min_initial_length
            return (~ok) & (attempt < max_redraws)

        def body(carry):
            attempt, _, _ = carry
            lc, h = draw(k, attempt + 1)
            return attempt + 1, lc, h

        lc0, h0 = draw(k, 0)
        _, lc, h = jax.lax.while_loop(cond, body, (0, lc0, h0))
        return lc, h

    lc, h = jax.vmap(one_slot)(slot_keys)
    # a slot that still fails after max_redraws (only for C far above 1) gets
    # its loops scaled so L0 = min_initial_length: L0 > 0 always holds
    excess = jnp.sum(h, axis=-1) - (lc - params.min_initial_length)
    scale = jnp.where(
        excess > 0, (lc - params.min_initial_length) / jnp.maximum(jnp.sum(h, axis=-1), 1e-300), 1.0
    )
    h = h * scale[:, None]
    exists = jnp.arange(max_polymers) < n_polymers
    return slot_keys, dict(
        contour_length=lc,
        hidden_lengths=h,
        n_bonds=jnp.full((max_polymers,), n_bonds, dtype=jnp.int32),
        exists=exists,
    )


#: `fold_in` data of a slot's rate-factor draws (its polymer's draws take 0..max_redraws),
#: so that a spread changes no contour length or loop.
RATE_STREAMS = {"alpha0_scale": 2**30, "alpha_end_scale": 2**30 + 1}


def _rate_scales(slot_keys, params: PopulationParams) -> dict:
    """Each slot's factors exp(σ z), z ~ N(0, 1), on α0 and α_e (`PopulationParams.
    alpha0_spread`, `alpha_end_spread`, static); None for a spread of 0, so that a
    population without heterogeneity runs the programs it always did."""
    out = {}
    for name, spread in (
        ("alpha0_scale", params.alpha0_spread),
        ("alpha_end_scale", params.alpha_end_spread),
    ):
        if float(spread) == 0.0:
            out[name] = None
            continue
        stream = RATE_STREAMS[name]
        z = jax.vmap(lambda k, s=stream: jax.random.normal(jax.random.fold_in(k, s)))(slot_keys)
        out[name] = jnp.exp(spread * z)
    return out
