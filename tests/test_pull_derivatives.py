"""Pathwise derivatives of pulls (MODEL.md, "Derivatives"): `jax.jacfwd`, `jax.jvp` and
`jax.grad` of functions of `sb.pull` against central differences with the same thresholds,
at tolerances tight enough that the differences are not step-control noise."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tree_allclose

import sbhl_jax as sb
from sbhl_jax.afm.losses import bond_hazards

#: Every float field of `PolymerParams` that Bell's law reads (the DHS fields act only
#: with kinetics="dhs"); the speed comes after them.
DHS_FIELDS = ("nu", "barrier_break", "barrier_end")
NAMES = tuple(
    f.name
    for f in dataclasses.fields(sb.PolymerParams)
    if isinstance(f.default, float) and f.name not in DHS_FIELDS
)


def tight(tol=1e-6):
    return sb.SolverParams(
        event_tol=tol, release_tol=tol, integration_tol=tol, max_steps=100_000, max_trials=200_000
    )


def finite(a):
    return jnp.where(jnp.isfinite(a), a, 0.0).ravel()


def observables(res):
    """Every event's time (s), extension (nm) and force (pN), 0 where none happened, then the
    energy dissipated and the work done (pN·nm) by the end of the pull."""
    ev = res.events
    return jnp.concatenate(
        [
            finite(ev.time),
            finite(ev.extension),
            finite(ev.force),
            res.dissipated[-1:],
            res.work[-1:],
        ]
    )


def pulled(pop, thresholds, x_max, solver):
    """The observables as a function of x = (the fields `NAMES`, the speed in nm/s)."""

    def f(x):
        params = sb.PolymerParams(**{name: x[i] for i, name in enumerate(NAMES)})
        key = jax.random.PRNGKey(3)
        res = sb.pull(pop, params, x[-1], x_max, thresholds=thresholds, key=key, solver=solver)
        return observables(res)

    return f


def x_default(speed):
    p = sb.PolymerParams()
    return jnp.array([*(float(getattr(p, name)) for name in NAMES), speed])


#: Relative steps of the central differences: 1e-3 (at 1e-4 the energies, read at a step's
#: end, still differ by 1-2 % of step-control noise; at 1e-3 and 1e-2 they agree within
#: 0.1 %), and 1e-2 where 1e-3 moves the events by less than that noise: the forming rate
#: barely acts (β0 = 0.003/s), and kT cancels from the event times and extensions (the
#: Bell exponents F Δx/kT, with F ∝ kT).
STEPS = {"beta0": 1e-2, "dx_form": 1e-2, "kT": 1e-2}


def central(f, x):
    """Central differences, one column per entry of x, relative steps `STEPS` (else 1e-3):
    the 2k pulls as one vmapped program."""
    dx = jnp.array([STEPS.get(name, 1e-3) for name in (*NAMES, "speed")]) * x
    y = jax.vmap(f)(jnp.concatenate([x + jnp.diag(dx), x - jnp.diag(dx)]))
    k = x.size
    return np.asarray((y[:k] - y[k:]) / (2 * dx[:, None])).T


def assert_derivatives_close(jac, ref, x, rel):
    """Each elasticity x_j ∂y_i/∂x_j within `rel` of the central difference's, or within
    1e-3 of the largest elasticity of y_i (a parameter that barely acts on y_i; z_reg acts
    on none where no polymer passes it)."""
    x = np.asarray(x)
    jac, ref = np.asarray(jac) * x, np.asarray(ref) * x
    floor = 1e-3 * np.abs(ref).max(axis=1, keepdims=True) + 1e-12
    bad = np.abs(jac - ref) > rel * np.maximum(np.abs(ref), floor)
    assert not bad.any(), (
        f"{bad.sum()} of {bad.size} elasticities off by more than {rel:.0%}: "
        f"at {np.argwhere(bad)[:5].tolist()}, jvp {jac[bad][:5]}, differences {ref[bad][:5]}"
    )


def three_polymers():
    """Polymers with 0, 4 and 8 sacrificial bonds, in one bundle: they share the extension
    and nothing else, so each is the one-polymer case (and one program serves all three)."""
    pops = [sb.sample_population(jax.random.PRNGKey(n), 1, n) for n in (0, 4, 8)]
    hidden = (
        jnp.zeros((3, 8))
        .at[1, :4]
        .set(pops[1].hidden_lengths[0])
        .at[2]
        .set(pops[2].hidden_lengths[0])
    )
    lc = jnp.concatenate([p.contour_length for p in pops])
    return sb.Population(contour_length=lc, hidden_lengths=hidden, n_bonds=jnp.array([0, 4, 8]))


@pytest.mark.slow
def test_event_times_forces_and_energies_match_central_differences():
    """One polymer each with N = 0, 4 and 8, deterministic thresholds at 1e2 nm/s and
    stochastic ones at 1e4 nm/s: every event's time, extension and force, the dissipated energy and the work,
    with respect to every float field of the polymer parameters and the speed, within 1 %
    of central differences; `jax.grad` equals `jax.jacfwd` to 1e-8."""
    pop = three_polymers()
    x_max = 1.2 * float(pop.contour_length.max())
    # tolerances of 1e-7: at 1e-6 the energies' central differences still carry 1-2 % of
    # step-control noise (the derivatives themselves move by 1e-5)
    for thresholds, speed in (("deterministic", 1e2), ("stochastic", 1e4)):
        f = pulled(pop, thresholds, x_max, tight(1e-7))
        x = x_default(speed)
        jacobian = jax.jacfwd(f)(x)
        assert_derivatives_close(jacobian, central(f, x), x, rel=1e-2)
    weights = jax.random.normal(jax.random.PRNGKey(0), jacobian.shape[:1])
    grad = jax.grad(lambda y: weights @ f(y))(x)
    np.testing.assert_allclose(grad, weights @ jacobian, rtol=1e-8)


@pytest.mark.slow
def test_bundle_work_and_mean_rupture_force_match_central_differences():
    """100 polymers: a central difference over a step large enough to average over the
    reorderings of events agrees with the pathwise derivative within 2 %; the values that
    come with the tangents are the plain pull's, bit for bit; the entries of events that did
    not happen (NaN) give nothing to a masked sum's tangent; the work is the elastic energy
    left plus the energy dissipated."""
    pop = sb.sample_population(jax.random.PRNGKey(0), 100, 4)
    solver = tight(1e-5)

    def run(b):
        return sb.pull(pop, sb.PolymerParams(persistence_length=b), 1e3, 150.0, solver=solver)

    def work_and_mean_force(res):
        force = res.events.force
        mean = jnp.sum(finite(force)) / jnp.sum(jnp.isfinite(force))
        return jnp.stack([res.work[-1], mean])

    b0 = sb.PolymerParams().persistence_length
    res, tangent = jax.jvp(run, (b0,), (1.0,))
    plain = run(b0)
    k = int(plain.n_steps)
    tree_allclose(jax.tree.map(lambda a: a[:k] if a.ndim == 1 else a, res), plain)
    assert not np.all(np.isfinite(np.asarray(plain.events.force)))  # some events to come
    assert np.all(np.isfinite(np.asarray(tangent.events.force)))
    h = 1e-2 * b0
    ref = (work_and_mean_force(run(b0 + h)) - work_and_mean_force(run(b0 - h))) / (2 * h)
    happened = jnp.isfinite(plain.events.force)
    d_mean = jnp.sum(jnp.where(happened, tangent.events.force, 0.0)) / jnp.sum(happened)
    np.testing.assert_allclose([tangent.work[k - 1], d_mean], ref, rtol=2e-2)

    n_loops = np.isfinite(np.asarray(plain.events.time[:, :-1])).sum(axis=1)
    hidden = np.asarray(pop.hidden_lengths)
    la = np.asarray(pop.contour_length) - hidden.sum(axis=1)
    la = la + np.array([hidden[i, :n].sum() for i, n in enumerate(n_loops)])
    attached = ~np.isfinite(np.asarray(plain.events.time[:, -1]))
    energy = sb.wlc_energy(plain.extension[-1], jnp.asarray(la), sb.PolymerParams())
    stored = float(np.sum(np.where(attached, np.asarray(energy), 0.0)))
    np.testing.assert_allclose(
        float(plain.work[-1]), stored + float(plain.dissipated[-1]), rtol=1e-6
    )


def bell_mean_first_rupture_force(x, n_bonds, available_length, speed):
    """E[F₁] = ∫₀^∞ S(F) dF (pN) of a polymer's first rupture at constant speed, from the
    hazards of the AFM likelihood (`afm.losses.bond_hazards`, formation off): its N
    sacrificial bonds and its end bond survive to force F with S = exp(-(N H_s + H_e)),
    both integrals from F = 0. Gauss-Legendre, 64 nodes on each of 8 pieces of 0-600 pN
    (S(600) < 1e-300 here; 900 pN changes nothing). x = (α0, Δx_f)."""
    params = sb.PolymerParams(formation=False, alpha0=x[0], dx_break=x[1])
    nodes, weights = np.polynomial.legendre.leggauss(64)
    edges = np.linspace(0.0, 600.0, 9)
    mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * (edges[1:] - edges[:-1])
    f = jnp.asarray((mid[:, None] + half[:, None] * nodes).ravel())
    w = jnp.asarray((half[:, None] * weights).ravel())
    h_s, h_e = bond_hazards(jnp.zeros_like(f), f, available_length, params, speed, jnp.inf)
    return jnp.sum(w * jnp.exp(-(n_bonds * h_s + h_e)))


@pytest.fixture
def no_cache_write():
    """No persistent-cache entry for the programs a test compiles. In two full-suite runs
    XLA crashed (a segmentation fault in `put_executable_and_time`, serialising the
    executable) writing the program of the test below, which passes alone and which no
    other test compiles; the cause is not established."""
    option = "jax_persistent_cache_min_compile_time_secs"
    old = getattr(jax.config, option)
    jax.config.update(option, 1e9)
    yield
    jax.config.update(option, old)


@pytest.mark.slow
@pytest.mark.usefixtures("no_cache_write")
def test_mean_first_rupture_force_derivatives_match_the_afm_likelihoods_bell_mean():
    """2 000 identical polymers (one loop of 20 nm, L0 = 80 nm) pulled at 10³ nm/s with
    stochastic thresholds: the mean of their first rupture forces and its pathwise
    derivatives with respect to α0 and Δx_f (`jax.jacfwd` through the pull) agree with the
    analytic Bell mean of the AFM likelihood's hazards and its `jax.grad` within 3 Monte
    Carlo standard errors (the polymers are independent: the error of a mean of their
    derivatives is their standard deviation over √2000). Measured: the mean 102.79 pN
    against 102.31, ∂/∂α0 -72.17 against -72.02 pN·s, ∂/∂Δx_f -430.3 against -427.0 pN/nm
    (z = 0.75, -0.46, -0.99; with 1 000 and 4 000 polymers |z| stays below 1.8)."""
    m, n_bonds, lc, hidden, speed = 2000, 1, 100.0, 20.0, 1e3
    pop = sb.Population(
        contour_length=jnp.full((m,), lc), hidden_lengths=jnp.full((m, n_bonds), hidden)
    )
    x0 = jnp.array([sb.PolymerParams().alpha0, sb.PolymerParams().dx_break])
    # every first rupture lies below 500 pN, where S = 1e-200
    x_max = float(sb.wlc_extension(jnp.asarray(500.0), lc - hidden, sb.PolymerParams()))

    def first_rupture_forces(x):
        params = sb.PolymerParams(formation=False, alpha0=x[0], dx_break=x[1])
        key = jax.random.PRNGKey(0)
        res = sb.pull(pop, params, speed, x_max, thresholds="stochastic", key=key, solver=tight())
        time = jnp.where(jnp.isfinite(res.events.time), res.events.time, jnp.inf)
        first = jnp.argmin(time, axis=1)  # the loop's or the end bond's, whichever came first
        return jnp.take_along_axis(res.events.force, first[:, None], axis=1)[:, 0]

    derivatives, forces = jax.jacfwd(lambda x: (first_rupture_forces(x),) * 2, has_aux=True)(x0)
    derivatives, forces = np.asarray(derivatives), np.asarray(forces)  # [m, 2], [m]
    assert np.all(np.isfinite(forces))
    mean, grad = jax.value_and_grad(bell_mean_first_rupture_force)(x0, n_bonds, lc - hidden, speed)
    sim = np.concatenate([[forces.mean()], derivatives.mean(axis=0)])
    se = np.concatenate([[forces.std()], derivatives.std(axis=0)]) / np.sqrt(m)
    z = (sim - np.concatenate([[mean], grad])) / se
    assert np.all(np.abs(z) < 3.0), (sim, np.concatenate([[mean], grad]), z)


@pytest.mark.slow
def test_derivatives_in_the_dhs_barrier_match_central_differences():
    """kinetics="dhs": d(rupture forces)/d(ν, ΔG_break) of one polymer (N = 4, 10³ nm/s,
    tolerances 1e-6) by jax.jacfwd against central differences (h = 1e-3 relative), within
    1e-3 relative (measured: 4e-5 at worst); the end bond's force moves with ΔG_break too,
    through the loading history the loops leave it."""
    pop = sb.sample_population(jax.random.PRNGKey(3), 1, 4)
    solver = dataclasses.replace(tight(), precision="float64")

    def forces(theta):
        p = sb.PolymerParams(
            formation=False, kinetics="dhs", nu=theta[0], barrier_break=theta[1], barrier_end=25.0
        )
        return finite(sb.pull(pop, p, 1e3, 400.0, solver=solver).events.force)

    theta = jnp.array([0.5, 20.0])
    jac = np.asarray(jax.jacfwd(forces)(theta))
    assert np.all(np.asarray(forces(theta)) > 0.0)  # every loop and the end bond broke
    for i in range(2):
        h = 1e-3 * float(theta[i])
        fd = (forces(theta.at[i].add(h)) - forces(theta.at[i].add(-h))) / (2.0 * h)
        np.testing.assert_allclose(jac[:, i], np.asarray(fd), rtol=1e-3)
