"""Fibril spring law with history (paper Fig. 3b; SPEC 4; after Buehler 2007).

Engineering strain of spring i between blocks i and i+1: ε = (u_i - u_{i+1})/a,
tension positive. Stress σ(ε, history); spring force s = σ A.

- Elastic: σ = E ε for -ε_y <= ε <= ε_y.
- Tension past ε_y: a saw-tooth on the rising envelope
  σ_env(ε) = σ_y [1 + h (ε - ε_y)/(ε_f - ε_y)], σ_y = E ε_y,
  σ = σ_env(ε) (1 - d + d frac((ε - ε_y)/Δε_t)): within each tooth the stress
  climbs to the envelope, then drops by the fraction d (a slip event).
- At ε >= ε_f the spring is broken: σ = 0 for good.
- Unloading from ε_max > ε_y is elastic with slope E about the residual strain
  ε_p = ε_max - σ(ε_max)/E; reloading follows that line back to ε_max.
- Compression: once the stress reaches -σ_y the spring buckles and keeps no
  compressive strength for good (σ = max(σ, 0)).

History per spring: ε_max (largest strain reached), buckled, broken.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validation import (
    check_closed_interval,
    check_int,
    check_number,
    check_positive,
    is_concrete,
    show,
)

#: Unit conversion: 1 GPa = 1e3 pN/nm^2.
GPA = 1e3


def _sawtooth(eps, e_mod, eps_y, eps_f, hardening, drop, tooth):
    """Virgin tensile curve σ(ε) (pN/nm²) for ε >= 0, before failure."""
    sigma_y = e_mod * eps_y
    env = sigma_y * (1.0 + hardening * (eps - eps_y) / (eps_f - eps_y))
    phase = (eps - eps_y) / tooth
    frac = phase - jnp.floor(phase)
    plastic = env * (1.0 - drop + drop * frac)
    return jnp.where(eps <= eps_y, e_mod * eps, plastic)


def _virgin_work(eps, e_mod, eps_y, eps_f, hardening, drop, tooth, xp=jnp):
    """∫_0^ε σ_virgin dε (pN/nm²) in closed form, for 0 <= ε <= ε_f.

    Inside tooth j the integrand σ_y (1 + c(jΔ + τ)) (1 - d + d τ/Δ) is a
    quadratic in τ, c = h/(ε_f - ε_y), so whole teeth sum in closed form.
    `xp` is numpy for the construction-time bisection, jax.numpy otherwise.
    """
    d, dt_ = drop, tooth
    sy = e_mod * eps_y
    c = hardening / (eps_f - eps_y)
    eps = xp.minimum(eps, eps_f)
    s = xp.maximum(eps - eps_y, 0.0)
    k = xp.floor(s / dt_)
    r = s - k * dt_
    whole = (k + c * dt_ * k * (k - 1) / 2) * (1 - d / 2) * dt_ + k * c * dt_**2 * (
        (1 - d) / 2 + d / 3
    )
    base = 1 + c * k * dt_
    part = base * ((1 - d) * r + d * r**2 / (2 * dt_)) + c * (
        (1 - d) * r**2 / 2 + d * r**3 / (3 * dt_)
    )
    elastic = 0.5 * e_mod * xp.minimum(xp.maximum(eps, 0.0), eps_y) ** 2
    return elastic + sy * xp.where(eps > eps_y, whole + part, 0.0)


def energy_to_failure(e_mod, eps_y, eps_f, hardening, drop, tooth):
    """∫_0^ε_f σ dε (pN/nm², work per volume): all of it is dissipated at failure."""
    return float(_virgin_work(eps_f, e_mod, eps_y, eps_f, hardening, drop, tooth, xp=np))


class FibrilParams(eqx.Module):
    """Geometry and constitutive law of the fibril (paper 2.1, 2.3, Fig. 3b; SPEC 4-5).

    `mineralization` φ in [0, 1] interpolates every law parameter linearly
    between the unmineralized (φ = 0) and fully mineralized (φ = 1) limits.
    The mineralized failure strain is solved so that the energy to failure is
    `dissipation_ratio` (5, Buehler 2007) times the unmineralized one.

    Built from keyword arguments only, one per field below.

    Attributes:
        mineralization: φ, in [0, 1].
        length: L_f, fibril length, nm.
        n_blocks: Static: n, blocks of the chain (>= 2); n - 1 springs.
        side: l_s, side of the square section, nm.
        density: ρ, pN·s²/nm⁴ (1500 kg/m³: 1 pN·s²/nm⁴ = 1e24 kg/m³).
        yield_strain: ε_y, in tension and compression.
        modulus_unmineralized: E at φ = 0, pN/nm² (4.3 GPa).
        modulus_mineralized: E at φ = 1, pN/nm² (5.7 GPa).
        hardening_unmineralized: h at φ = 0.
        hardening_mineralized: h at φ = 1.
        drop: d, fraction of stress lost at each slip, in [0, 1], both limits.
        tooth: Δε_t, strain width of a saw tooth, both limits.
        failure_strain_unmineralized: ε_f at φ = 0 (above `yield_strain`).
        dissipation_ratio: Energy to failure at φ = 1 over that at φ = 0.
        failure_strain_mineralized: ε_f at φ = 1; solved from `dissipation_ratio`
            if None.

    Raises:
        TypeError: an unknown field, a non-numeric value, or a non-integer `n_blocks`.
        ValueError: `mineralization` or `drop` is not in [0, 1], `length`, `side`,
            `density`, a modulus, `yield_strain`, `tooth`, `failure_strain_unmineralized`
            or `dissipation_ratio` is not finite and positive, a hardening is
            negative or not finite, `n_blocks` < 2,
            `failure_strain_unmineralized` does not exceed `yield_strain`, or no
            mineralized failure strain meets `dissipation_ratio`.
    """

    mineralization: float = 1.0  # φ
    length: float = 2000.0  # L_f, nm
    n_blocks: int = eqx.field(default=100, static=True)
    side: float = 100.0  # l_s, nm (square section)
    density: float = 1.5e-21  # ρ, pN·s²/nm⁴ (1500 kg/m³: 1 pN·s²/nm⁴ = 1e24 kg/m³)
    yield_strain: float = 0.07  # ε_y, tension and compression
    modulus_unmineralized: float = 4.3 * GPA  # pN/nm²
    modulus_mineralized: float = 5.7 * GPA
    hardening_unmineralized: float = 0.0  # h
    hardening_mineralized: float = 0.5
    drop: float = 0.3  # d, both limits
    tooth: float = 0.02  # Δε_t, both limits
    failure_strain_unmineralized: float = 0.20  # ε_f
    dissipation_ratio: float = 5.0
    failure_strain_mineralized: float = eqx.field(default=None)  # solved if None

    def __check_init__(self):
        check_closed_interval("FibrilParams", "mineralization", self.mineralization, 0.0, 1.0)
        for name in (
            "length",
            "side",
            "density",
            "yield_strain",
            "modulus_unmineralized",
            "modulus_mineralized",
            "tooth",
            "failure_strain_unmineralized",
            "dissipation_ratio",
        ):
            check_positive("FibrilParams", name, getattr(self, name))
        check_closed_interval("FibrilParams", "drop", self.drop, 0.0, 1.0)
        for name in ("hardening_unmineralized", "hardening_mineralized"):
            v = getattr(self, name)
            if is_concrete(v) and not (np.isfinite(float(v)) and float(v) >= 0):
                raise ValueError(f"FibrilParams.{name} must be finite and >= 0, got {show(v)}")
        check_int("FibrilParams", "n_blocks", self.n_blocks, 2)
        if is_concrete(self.failure_strain_unmineralized) and float(
            self.failure_strain_unmineralized
        ) <= float(self.yield_strain):
            raise ValueError(
                "FibrilParams.failure_strain_unmineralized "
                f"({show(self.failure_strain_unmineralized)}) must exceed yield_strain ({show(self.yield_strain)})"
            )

    def __init__(self, **kwargs):
        for k in kwargs:
            if k not in type(self).__dataclass_fields__:
                raise TypeError(f"FibrilParams got an unknown field {k!r}")
        defaults = {
            name: f.default
            for name, f in type(self).__dataclass_fields__.items()
            if name != "failure_strain_mineralized"
        }
        defaults.update(kwargs)
        # types first: the failure-strain bisection below would fail on a string, unnamed
        check_int("FibrilParams", "n_blocks", defaults["n_blocks"], 2)
        for k, v in defaults.items():
            if k != "n_blocks" and not (k == "failure_strain_mineralized" and v is None):
                check_number("FibrilParams", k, v)
            setattr(self, k, v)
        eps_f_min = kwargs.get("failure_strain_mineralized")
        if eps_f_min is None:
            eps_f_min = self._solve_failure_strain()
        self.failure_strain_mineralized = eps_f_min

    def _solve_failure_strain(self):
        """ε_f at φ = 1 with W_f(1) = ratio · W_f(0), by bisection (pure numpy)."""
        vals = {
            k: float(getattr(self, k))
            for k in (
                "yield_strain",
                "modulus_unmineralized",
                "modulus_mineralized",
                "hardening_unmineralized",
                "hardening_mineralized",
                "drop",
                "tooth",
                "failure_strain_unmineralized",
                "dissipation_ratio",
            )
        }
        for k, v in vals.items():
            if not np.isfinite(v):
                raise ValueError(f"FibrilParams.{k} must be finite, got {show(v)}")
        ey = vals["yield_strain"]
        # __check_init__'s rule, here before the bisection divides by their difference
        if vals["failure_strain_unmineralized"] <= ey:
            raise ValueError(
                "FibrilParams.failure_strain_unmineralized "
                f"({show(vals['failure_strain_unmineralized'])}) must exceed yield_strain ({show(ey)})"
            )
        w0 = energy_to_failure(
            vals["modulus_unmineralized"],
            ey,
            vals["failure_strain_unmineralized"],
            vals["hardening_unmineralized"],
            vals["drop"],
            vals["tooth"],
        )
        target = vals["dissipation_ratio"] * w0

        def w1(ef):
            return energy_to_failure(
                vals["modulus_mineralized"],
                ey,
                ef,
                vals["hardening_mineralized"],
                vals["drop"],
                vals["tooth"],
            )

        lo, hi = ey * (1 + 1e-9), ey + 1.0
        while w1(hi) < target:
            hi = ey + 2 * (hi - ey)
            if hi > 100:
                raise ValueError("FibrilParams: no failure strain reaches the dissipation ratio")
        if w1(lo) > target:
            raise ValueError(
                "FibrilParams.dissipation_ratio too small: the mineralized fibril dissipates more "
                "than that even failing at yield"
            )
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if w1(mid) < target else (lo, mid)
        return 0.5 * (lo + hi)

    # law parameters at this mineralization (linear in φ)
    def _lerp(self, a, b):
        return a + (b - a) * self.mineralization

    @property
    def modulus(self):
        """E (pN/nm²): 4.3 + 1.4 φ GPa."""
        return self._lerp(self.modulus_unmineralized, self.modulus_mineralized)

    @property
    def hardening(self):
        return self._lerp(self.hardening_unmineralized, self.hardening_mineralized)

    @property
    def failure_strain(self):
        return self._lerp(self.failure_strain_unmineralized, self.failure_strain_mineralized)

    @property
    def block_length(self):
        """a = L_f / n (nm)."""
        return self.length / self.n_blocks

    @property
    def area(self):
        """A = side² (nm²)."""
        return self.side**2

    @property
    def block_mass(self):
        """m = ρ A a (pN·s²/nm)."""
        return self.density * self.area * self.block_length

    @property
    def stiffness(self):
        """k = E A / a (pN/nm)."""
        return self.modulus * self.area / self.block_length

    @property
    def wave_speed(self):
        """c = sqrt(E/ρ) (nm/s): elastic waves along the fibril."""
        return jnp.sqrt(self.modulus / self.density)

    @property
    def transit_time(self):
        """L_f / c (s): an elastic wave's time along the fibril (a quarter of the
        fixed-free chain's fundamental period)."""
        return self.length / self.wave_speed

    @property
    def yield_force(self):
        """E ε_y A (pN)."""
        return self.modulus * self.yield_strain * self.area


class SpringHistory(eqx.Module):
    """History of every spring: fixed-shape arrays [n - 1].

    Attributes:
        max_strain: [n - 1] largest strain reached (>= 0).
        buckled: [n - 1] bool: compressive strength lost.
        broken: [n - 1] bool: ε_f reached.
    """

    max_strain: jax.Array  # largest strain reached (>= 0)
    buckled: jax.Array  # bool: compressive strength lost
    broken: jax.Array  # bool: ε_f reached


def init_history(n_springs: int, dtype=jnp.float64) -> SpringHistory:
    return SpringHistory(
        max_strain=jnp.zeros((n_springs,), dtype),
        buckled=jnp.zeros((n_springs,), bool),
        broken=jnp.zeros((n_springs,), bool),
    )


def _virgin(eps, p: FibrilParams):
    return _sawtooth(eps, p.modulus, p.yield_strain, p.failure_strain, p.hardening, p.drop, p.tooth)


def spring_stress(strain, history: SpringHistory, p: FibrilParams):
    """σ (pN/nm²) at `strain` given the history (before updating it)."""
    e_mod = p.modulus
    eps_max = history.max_strain
    # elastic line through (ε_max, σ(ε_max)); for ε_max <= ε_y it is σ = E ε
    sigma_max = _virgin(eps_max, p)
    eps_p = eps_max - sigma_max / e_mod
    on_line = e_mod * (strain - eps_p)
    beyond = strain > eps_max
    sigma = jnp.where(beyond, _virgin(jnp.maximum(strain, 0.0), p), on_line)
    sigma = jnp.where(strain >= p.failure_strain, 0.0, sigma)
    # compression: limited by buckling at -σ_y, none at all once buckled
    sigma_y = e_mod * p.yield_strain
    sigma = jnp.where(history.buckled, jnp.maximum(sigma, 0.0), jnp.maximum(sigma, -sigma_y))
    return jnp.where(history.broken, 0.0, sigma)


def spring_tangent(strain, history: SpringHistory, p: FibrilParams):
    """dσ/dε (pN/nm²) of `spring_stress` at fixed history."""
    return (
        jax.vmap(jax.grad(lambda e, h: spring_stress(e, h, p)))(strain, history)
        if strain.ndim
        else jax.grad(lambda e: spring_stress(e, history, p))(strain)
    )


def law_jumps(strain0, strain1, history: SpringHistory, p: FibrilParams):
    """(strain past, strain travelled): per spring, how far a step from `strain0` to
    `strain1` ends beyond the first jump of its law that it crosses (0 where it crosses
    none), and |strain1 - strain0|.

    The jumps are where the force drops at fixed strain: the slip at yield and at each
    tooth above it and failure at ε_f, on the virgin curve (above ε_max), and buckling,
    where the current elastic line reaches -σ_y, or at ε = 0 where that lies in tension
    (after which the spring keeps no compressive strength). A broken spring has none.
    A dynamic step that ends far past a jump books the force it drops as if it had been
    carried across the whole step (the energy balance errs by about force × strain past
    × a); `dynamic.step` lands there.
    """
    e_mod, eps_y, tooth = p.modulus, p.yield_strain, p.tooth
    above = jnp.maximum(strain0, history.max_strain)
    tooth_ahead = eps_y + (jnp.floor((above - eps_y) / tooth) + 1.0) * tooth
    ahead = jnp.minimum(jnp.where(above < eps_y, eps_y, tooth_ahead), p.failure_strain)
    past_tension = jnp.where(strain1 > ahead, strain1 - ahead, 0.0)
    # the elastic line through (ε_max, σ(ε_max)) reaches -σ_y at ε_p - ε_y; the spring
    # buckles there, or at ε = 0 where that lies in tension (`update_history`)
    eps_p = history.max_strain - _virgin(history.max_strain, p) / e_mod
    buckle = jnp.minimum(eps_p - eps_y, 0.0)
    crossing = ~history.buckled & (strain0 > buckle) & (strain1 < buckle)
    past_buckling = jnp.where(crossing, buckle - strain1, 0.0)
    past = jnp.where(history.broken, 0.0, jnp.maximum(past_tension, past_buckling))
    return past, jnp.abs(strain1 - strain0)


def update_history(strain, history: SpringHistory, p: FibrilParams) -> SpringHistory:
    """History after a converged step at `strain`."""
    sigma_y = p.modulus * p.yield_strain
    sigma = spring_stress(strain, history, p)
    compressive_limit = (sigma <= -sigma_y * (1 - 1e-12)) & (strain < 0)
    return SpringHistory(
        max_strain=jnp.maximum(history.max_strain, strain),
        buckled=history.buckled | compressive_limit,
        broken=history.broken | (strain >= p.failure_strain),
    )


def stored_energy(strain, history: SpringHistory, p: FibrilParams):
    """Recoverable elastic energy per volume (pN/nm²): ½ σ²/E on the current elastic line.

    Zero for a broken spring; in compression after buckling only the tensile part.
    """
    sigma = spring_stress(strain, history, p)
    return 0.5 * sigma**2 / p.modulus


def virgin_work(strain, p: FibrilParams):
    """∫_0^ε σ_virgin dε (pN/nm²) in closed form, for 0 <= ε <= ε_f."""
    return _virgin_work(
        strain, p.modulus, p.yield_strain, p.failure_strain, p.hardening, p.drop, p.tooth
    )


def dissipated_energy(history: SpringHistory, p: FibrilParams):
    """Energy per volume (pN/nm²) each spring has dissipated, from its history.

    Plastic work W_virgin(ε_max) - ½σ(ε_max)²/E once yielded; all of
    W_virgin(ε_f) once broken; ½σ_y²/E lost at buckling (the compressive
    elastic energy at the buckling stress).
    """
    e_mod = p.modulus
    sigma_max = _virgin(history.max_strain, p)
    plastic = jnp.where(
        history.max_strain > p.yield_strain,
        virgin_work(history.max_strain, p) - 0.5 * sigma_max**2 / e_mod,
        0.0,
    )
    plastic = jnp.where(history.broken, virgin_work(p.failure_strain, p), plastic)
    buckling = jnp.where(history.buckled, 0.5 * (e_mod * p.yield_strain) ** 2 / e_mod, 0.0)
    return plastic + buckling
