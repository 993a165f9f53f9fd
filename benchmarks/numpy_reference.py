"""An independent NumPy/SciPy implementation of the quasistatic chain (SPEC 4-7).

Written from the specification, not from sbhl_jax's code: a Python loop over
steps, vectorised over polymers, Newton on the tridiagonal tangent with
`scipy.linalg.solve_banded`, the same adaptive event-stepping rules. Only the
polymer population (Lc, loops) is taken from sbhl_jax, so both see the same
polymers. It serves as a cross-check (tests/test_numpy_reference.py) and as
the speed baseline of benchmarks/bench_chain.py.

Deterministic thresholds only (θ = 1).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_banded


class Ref:
    def __init__(self, lc, hidden, exists, fib, pol, load, sol):
        # polymers: [n_blocks, P]; loops [n_blocks, P, N]
        self.lc, self.h, self.ex = (
            np.asarray(lc, float),
            np.asarray(hidden, float),
            np.asarray(exists, bool),
        )
        self.n, self.P = self.lc.shape
        self.N = self.h.shape[-1]
        f = fib
        self.a = float(f.block_length)
        self.A = float(f.area)
        self.E = float(f.modulus)
        self.ey = float(f.yield_strain)
        self.ef = float(f.failure_strain)
        self.hh = float(f.hardening)
        self.d = float(f.drop)
        self.tooth = float(f.tooth)
        self.kT, self.b = float(pol.kT), float(pol.persistence_length)
        self.a0, self.b0, self.ae = float(pol.alpha0), float(pol.beta0), float(pol.alpha_end)
        self.dxf, self.dxb, self.dxe = float(pol.dx_break), float(pol.dx_form), float(pol.dx_end)
        self.zr = float(pol.z_reg)
        self.formation = bool(pol.formation)
        self.v0, self.T = float(load.speed), float(load.duration)
        self.sol = sol

    # --- polymer law -------------------------------------------------
    def wlc(self, x, la):
        z = x / la
        zs = np.minimum(z, self.zr)
        f_in = 0.25 / (1 - zs) ** 2 - 0.25 + zs
        k_in = 0.5 / (1 - zs) ** 3 + 1
        f_r = 0.25 / (1 - self.zr) ** 2 - 0.25 + self.zr
        k_r = 0.5 / (1 - self.zr) ** 3 + 1
        f = np.where(z > self.zr, f_r + k_r * (z - self.zr), f_in)
        k = np.where(z > self.zr, k_r, k_in)
        return self.kT / self.b * f, self.kT / (self.b * la) * k

    def wlc_energy(self, x, la):
        z = x / la
        zs = np.minimum(z, self.zr)
        u_in = 0.25 * (1 / (1 - zs) - 1) - zs / 4 + zs**2 / 2
        zr = self.zr
        u_r = 0.25 * (1 / (1 - zr) - 1) - zr / 4 + zr**2 / 2
        f_r = 0.25 / (1 - zr) ** 2 - 0.25 + zr
        k_r = 0.5 / (1 - zr) ** 3 + 1
        dz = z - zr
        u = np.where(z > zr, u_r + f_r * dz + 0.5 * k_r * dz**2, u_in)
        return self.kT * la / self.b * u

    def rates(self, f, nb):
        kb = self.a0 * np.exp(np.minimum(f * self.dxf / self.kT, 700.0))
        gs = kb * nb
        if self.formation:
            kf = self.b0 * np.exp(np.minimum(-f * self.dxb / self.kT, 700.0))
            gs = gs - kf * (self.lc / self.b - 2 * nb)
        gs = np.where(nb > 0, gs, 0.0)
        ge = self.ae * np.exp(np.minimum(f * self.dxe / self.kT, 700.0))
        return gs, ge

    # --- fibril law (elastic / saw-tooth / failure; no buckling needed here) --
    def virgin(self, e):
        sy = self.E * self.ey
        env = sy * (1 + self.hh * (e - self.ey) / (self.ef - self.ey))
        ph = (e - self.ey) / self.tooth
        return np.where(e <= self.ey, self.E * e, env * (1 - self.d + self.d * (ph - np.floor(ph))))

    def stress(self, e, emax, broken):
        sig_max = self.virgin(emax)
        ep = emax - sig_max / self.E
        s = np.where(e > emax, self.virgin(np.maximum(e, 0)), self.E * (e - ep))
        slope = np.where(e > emax, np.where(e <= self.ey, self.E, self._saw_slope(e)), self.E)
        gone = broken | (e >= self.ef)
        s = np.maximum(s, -self.E * self.ey)
        return np.where(gone, 0.0, s), np.where(gone, 0.0, slope)

    def _saw_slope(self, e):
        sy = self.E * self.ey
        c = self.hh / (self.ef - self.ey)
        ph = (e - self.ey) / self.tooth
        fr = ph - np.floor(ph)
        env = sy * (1 + c * (e - self.ey))
        return sy * c * (1 - self.d + self.d * fr) + env * self.d / self.tooth

    # --- equilibrium -------------------------------------------------
    def forces(self, u, la, att, emax, broken):
        fp, kp = self.wlc(u[:, None], la)
        fp = np.where(att, fp, 0.0).sum(1)
        kp = np.where(att, kp, 0.0).sum(1)
        e = (u[:-1] - u[1:]) / self.a
        s, ds = self.stress(e, emax, broken)
        return self.A * s, self.A * ds / self.a, fp, kp

    def newton(self, u, la, att, emax, broken):
        k_reg = 1e-12 * self.E * self.A / self.a
        for it in range(self.sol["newton_max_iter"] + 1):
            s, K, fp, kp = self.forces(u, la, att, emax, broken)
            se = np.append(s, 0.0)
            r = se[:-1] - se[1:] - fp[1:]
            scale = max(np.abs(s).max(), np.abs(fp).max(), 1.0)
            if np.abs(r).max() / scale <= self.sol["newton_rtol"]:
                return u, True, it
            if it == self.sol["newton_max_iter"] or not np.all(np.isfinite(r)):
                return u, False, it
            Ke = np.append(K, 0.0)
            diag = -Ke[:-1] - Ke[1:] - kp[1:] - k_reg
            m = self.n - 1
            ab = np.zeros((3, m))
            ab[0, 1:] = K[1:]  # upper: dR_i/du_{i+1}
            ab[1] = diag
            ab[2, :-1] = K[1:]  # lower: dR_{i+1}/du_i
            delta = solve_banded((1, 1), ab, -r)
            dfull = np.concatenate([[0.0], delta])
            deps = np.abs(dfull[:-1] - dfull[1:]).max() / self.a
            shrink = min(1.0, 0.25 * self.tooth / max(deps, 1e-300))
            u = u.copy()
            u[1:] += shrink * delta
        return u, False, it

    # --- the run -----------------------------------------------------
    def run(self, output_interval):
        sol = self.sol
        n, P, N = self.n, self.P, self.N
        cum = np.concatenate([np.zeros((n, P, 1)), np.cumsum(self.h, -1)], -1)
        l0 = self.lc - cum[..., -1]
        la = l0.copy()
        nb = np.full((n, P), N)
        att = self.ex.copy()
        i_s = np.zeros((n, P))
        i_e = np.zeros((n, P))
        f0, _ = self.wlc(np.zeros((n, 1)), la)
        gs, ge = self.rates(np.where(att, f0, 0.0), nb)
        gs, ge = np.where(att, gs, 0), np.where(att, ge, 0)
        u = np.zeros(n)
        vel = np.zeros(n)
        vel[0] = self.v0
        emax = np.zeros(n - 1)
        broken = np.zeros(n - 1, bool)
        t = 0.0
        cap = min(sol["dt_max"], output_interval, sol["max_displacement_step"] / self.v0)
        dt = min(sol["dt_initial"], cap)
        out_t, out_crack, out_f = [0.0], [0.0], [0.0]
        n_out, trials, result = 1, 0, "successful"
        while t < self.T and att.any():
            trials += 1
            t1 = min(t + dt, self.T)
            h = t1 - t
            guess = u + vel * h
            guess[0] = self.v0 * t1
            u1, conv, _ = self.newton(guess, la, att, emax, broken)
            at_floor = h <= sol["dt_min"] * (1 + 1e-9)
            if not conv:
                if at_floor:
                    result = "qs_instability"
                    break
                dt = max(0.5 * h, sol["dt_min"])
                continue
            x = u1[:, None]
            loading = (u1 > u)[:, None] & att
            f1, _ = self.wlc(x, la)
            f1 = np.where(att, f1, 0.0)
            g1s, g1e = self.rates(f1, nb)
            g1s, g1e = np.where(att, g1s, 0), np.where(att, g1e, 0)
            is_new = np.where(loading, i_s + 0.5 * (gs + g1s) * h, i_s)
            ie_new = np.where(loading, i_e + 0.5 * (ge + g1e) * h, i_e)
            ev_s = loading & (nb > 0) & (is_new >= 1.0)
            ev_e = loading & (ie_new >= 1.0)
            k = np.clip(N - nb, 0, max(N - 1, 0))
            loop = np.take_along_axis(self.h, k[..., None], -1)[..., 0] if N else np.zeros((n, P))
            la_new = np.where(ev_s, la + loop, la)
            nb_new = np.where(ev_s, nb - 1, nb)
            att_new = att & ~ev_e
            f2, _ = self.wlc(x, la_new)
            f2 = np.where(att_new, f2, 0.0)
            ev = ev_s | ev_e
            over = np.concatenate([(is_new - 1.0)[ev_s], (ie_new - 1.0)[ev_e], [-np.inf]]).max()
            released = np.where(ev, f1 - f2, 0.0).sum()
            double = np.any(ev_s & (nb_new > 0) & (is_new - 1.0 >= 1.0))
            quiet = loading & ~ev
            corr = np.maximum(np.abs(g1s - gs), np.abs(g1e - ge)) * 0.5 * h
            err = corr[quiet].max() if quiet.any() else 0.0
            release = released / (sol["release_tol"] * abs(f1.sum()))
            bad = (over > sol["event_tol"]) and (release > 1.0)
            # predictive control: each allowance's used fraction, scaled to ~ dt
            used = max(
                release if over > sol["event_tol"] else 0.0, np.sqrt(err / sol["integration_tol"])
            )
            fit = sol["safety"] / max(used, 1e-300)
            if (bad or double or err > sol["integration_tol"]) and not at_floor:
                shrink = min(max(fit, 0.1), 0.5) if sol["predictive"] and used > 1.0 else 0.5
                dt = max(shrink * h, sol["dt_min"])
                continue
            g2s, g2e = self.rates(f2, nb_new)
            gs = np.where(ev, np.where(att_new, g2s, 0), g1s)
            ge = np.where(ev, np.where(att_new, g2e, 0), g1e)
            i_s = np.where(ev_s, 0.0, is_new)
            i_e = ie_new
            la, nb, att = la_new, nb_new, att_new
            e = (u1[:-1] - u1[1:]) / self.a
            broken = broken | (e >= self.ef)
            emax = np.maximum(emax, e)
            vel = (u1 - u) / h
            u, t = u1, t1
            dt = min(h * (min(sol["growth"], fit) if sol["predictive"] else sol["growth"]), cap)
            if t >= n_out * output_interval * (1 - 1e-12) or t >= self.T or not att.any():
                detached = att.sum(1) == 0
                out_t.append(t)
                out_crack.append(self.a * np.cumprod(detached).sum())
                out_f.append(f2.sum())
                n_out += 1
        return {
            "time": np.array(out_t),
            "crack_length": np.array(out_crack),
            "interface_force": np.array(out_f),
            "trial_steps": trials,
            "result": result,
        }


def solver_dict(solver) -> dict:
    keys = (
        "dt_initial",
        "dt_min",
        "dt_max",
        "growth",
        "event_tol",
        "release_tol",
        "integration_tol",
        "max_displacement_step",
        "newton_rtol",
    )
    d = {k: float(getattr(solver, k)) for k in keys}
    d["newton_max_iter"] = int(solver.newton_max_iter)
    d["safety"] = float(solver.safety)
    d["predictive"] = solver.step_control == "predictive"
    return d


def run_reference(config, key):
    """Run the NumPy model on the population sbhl_jax draws for (config, key)."""
    import jax

    from sbhl_jax.chain.config import sample_chain_population

    config = config.resolved()
    if config.thresholds != "deterministic":
        raise ValueError("the NumPy reference implements deterministic thresholds only")
    k_pop, _ = jax.random.split(key)
    pop = sample_chain_population(k_pop, config)
    ref = Ref(
        pop.contour_length,
        pop.hidden_lengths,
        pop.exists,
        config.fibril,
        config.polymer,
        config.loading,
        solver_dict(config.solver),
    )
    return ref.run(float(config.solver.output_interval))
