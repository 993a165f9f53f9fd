"""Bundle-mean force from the master equation of the bond states (paper A1.5-A1.6), with diffrax.

For curves averaged over many molecules the quantity to fit is the mean force,
not one sawtooth. With formation off and stochastic thresholds each polymer is
a Markov chain over its states k = 0..N (k loops released, end bond intact)
plus "detached": p_k(t), the probability of state k, obeys
  dp_k/dt = r_{k-1} p_{k-1} - (r_k + e_k) p_k,
  r_k = (N - k) k_break(F_k),  e_k = k_end(F_k),  F_k = F(v t; La_k)   (Eq. 1),
the probabilistic form of Eqs. (A1.5-A1.6) with the sacrificial sites of
Eq. (A1.7) counted by N_b = N - k. The mean force of a bundle is
Σ_polymers Σ_k p_k F_k: the exact expectation, over the thresholds, of what
`sb.pull(..., thresholds="stochastic")` returns for the same population.
The rates span many decades (stiff), so the solver is implicit (Kvaerno5),
and rates are capped at `max_rate` (1e9 /s): a state whose rate reaches it
empties within nanoseconds, i.e. within 1e-6 nm of extension at 10³ nm/s,
while uncapped Bell factors (up to e^700) leave the Newton iterations of the
implicit solver with a singular Jacobian.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._validation import check_positive, require_x64
from ..params import PolymerParams
from ..polymer.kinetics import k_break, k_end
from ..polymer.population import Population
from ..polymer.wlc import wlc_force


def _state_forces(x, la_table, params):
    return wlc_force(x, la_table, params)


#: 1/s, the largest rate the master equation sees (see the module docstring)
MAX_RATE = 1e9


def _one_polymer(la_table, n_bonds, exists, params, speed, times, rtol, atol):
    """p_k at `times` for one polymer: [T, N+1], by an implicit, L-stable solver
    (Kvaerno5: the rates are stiff)."""
    # imported here, not with the package: diffrax brings lineax and optimistix, half a
    # second of every process's start-up, and only this function needs them
    import diffrax

    n_states = la_table.shape[0]
    k = jnp.arange(n_states)
    n_intact = jnp.maximum(n_bonds - k, 0).astype(float)
    valid = k <= n_bonds

    def rhs(t, p, args):
        params = args
        f = _state_forces(speed * t, la_table, params)
        r = jnp.where(valid, jnp.minimum(n_intact * k_break(f, params), MAX_RATE), 0.0)
        e = jnp.where(valid, jnp.minimum(k_end(f, params), MAX_RATE), 0.0)
        gain = jnp.concatenate([jnp.zeros((1,)), (r * p)[:-1]])
        return gain - (r + e) * p

    p0 = jnp.zeros((n_states,)).at[0].set(jnp.where(exists, 1.0, 0.0))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(rhs),
        diffrax.Kvaerno5(),
        t0=0.0,
        t1=times[-1],
        dt0=None,
        y0=p0,
        args=params,
        saveat=diffrax.SaveAt(ts=times),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        max_steps=100_000,
    )
    return sol.ys


def bundle_state_probabilities(
    population: Population, params: PolymerParams, speed, extension, *, rtol=1e-8, atol=1e-10
):
    """p[P, T, N+1]: probability that polymer m is attached with k loops released at each
    extension; each polymer with its own α0 and α_e where the population has rate factors."""
    extension = jnp.asarray(extension, dtype=float)
    times = extension / speed
    table = population.available_length_table()
    s0, se = population.alpha0_scale, population.alpha_end_scale
    if s0 is None and se is None:
        solve = jax.vmap(_one_polymer, in_axes=(0, 0, 0, None, None, None, None, None))
        return solve(table, population.n_bonds, population.exists, params, speed, times, rtol, atol)

    def one(table, n_bonds, exists, alpha0, alpha_end):
        own = eqx.tree_at(lambda p: (p.alpha0, p.alpha_end), params, (alpha0, alpha_end))
        return _one_polymer(table, n_bonds, exists, own, speed, times, rtol, atol)

    shape = population.contour_length.shape
    alpha0 = params.alpha0 * (jnp.ones(shape) if s0 is None else s0)
    alpha_end = params.alpha_end * (jnp.ones(shape) if se is None else se)
    return jax.vmap(one)(table, population.n_bonds, population.exists, alpha0, alpha_end)


def bundle_mean_force(
    population: Population, params: PolymerParams, speed, extension, *, rtol=1e-8, atol=1e-10
):
    """Expected total force (pN) of the bundle at each extension (nm, increasing from 0).

    Constant pulling `speed` (nm/s), stochastic thresholds, formation off
    (`params.formation` must be False: the k_form term of Eq. A1.7 is no rate).
    Returns (mean [T], variance [T]) of the total force, the variance summed over
    independent polymers.
    """
    require_x64()
    if params.formation:
        raise ValueError(
            "bundle_mean_force: params.formation must be False (the master equation "
            "needs the integrand of Eq. A1.7 to be a rate)"
        )
    check_positive("bundle_mean_force", "speed", speed)
    extension = jnp.asarray(extension, dtype=float)
    p = bundle_state_probabilities(population, params, speed, extension, rtol=rtol, atol=atol)
    table = population.available_length_table()
    f = wlc_force(extension[None, :, None], table[:, None, :], params)  # [P, T, N+1]
    f = jnp.where(population.exists[:, None, None], f, 0.0)
    mean_m = jnp.sum(p * f, axis=-1)
    var_m = jnp.sum(p * f**2, axis=-1) - mean_m**2
    return jnp.sum(mean_m, axis=0), jnp.sum(var_m, axis=0)


def bundle_mean_loss(params: PolymerParams, population: Population, speed, extension, force, noise):
    """½ Σ ((mean model force - averaged data)/σ)²: the loss of a curve averaged over molecules."""
    mean, _ = bundle_mean_force(population, params, speed, extension)
    return 0.5 * jnp.sum(((mean - force) / noise) ** 2)
