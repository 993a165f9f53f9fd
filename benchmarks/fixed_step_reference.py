"""The plain fixed-step scan of the chain (the chain benchmark's baseline; notes/performance.md).

Fixed dt, a fixed number of Newton iterations a step, float64, events applied
densely by masking, no event rules and no step control: a reference to time
the adaptive solver against, not a design. It reuses the library's force law,
Bell rates and Newton evaluation so that both solve the same model.

    python benchmarks/fixed_step_reference.py [--dt 1e-5] [--newton 6]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.chain.equilibrium import evaluate, strains  # noqa: E402
from sbhl_jax.chain.fibril import init_history, update_history  # noqa: E402
from sbhl_jax.chain.layout import attached_per_block, chain_tables, per_slot  # noqa: E402
from sbhl_jax.polymer.kinetics import _gather_last, init_bonds, k_end, sacrificial_rate  # noqa: E402
from sbhl_jax.polymer.wlc import wlc_force  # noqa: E402


def fixed_step_run(config: sb.ChainConfig, key, dt: float = 1e-5, newton_iters: int = 6):
    """Interface force [steps] (pN), crack length [steps] (nm) and times of a fixed-step run."""
    config = config.resolved()
    tables = chain_tables(key, config)
    fib, pol = config.fibril, config.polymer
    n = fib.n_blocks
    n_steps = int(round(float(config.loading.duration) / dt))
    bonds0 = init_bonds(tables, pol, 0.0)
    lc = tables.contour_length

    def newton(u, history, bonds):
        def body(_, u):
            r, _, (lo, di, up), _ = evaluate(u, history, bonds, tables, config)
            d = jax.lax.linalg.tridiagonal_solve(lo, di, up, -r[:, None])[:, 0]
            return u.at[1:].add(d)

        return jax.lax.fori_loop(0, newton_iters, body, u)

    def step(carry, i):
        u, history, b = carry
        t1 = (i + 1) * dt
        u1 = newton((u + 0.0).at[0].set(config.loading.speed * t1), history, b)
        x = per_slot(u1, tables)
        act = b.attached & (x > per_slot(u, tables))
        f1 = jnp.where(b.attached, wlc_force(x, b.available_length, pol), 0.0)
        g_s = jnp.where(b.attached, sacrificial_rate(f1, b.n_intact, lc, pol), 0.0)
        g_e = jnp.where(b.attached, k_end(f1, pol), 0.0)
        i_s = jnp.where(act, b.integral_s + 0.5 * (b.rate_s + g_s) * dt, b.integral_s)
        i_e = jnp.where(act, b.integral_e + 0.5 * (b.rate_e + g_e) * dt, b.integral_e)
        ev_s = act & (b.n_intact > 0) & (i_s >= b.theta_now)
        ev_e = act & (i_e >= tables.theta_e)
        broken = tables.n_bonds - b.n_intact
        la = jnp.where(
            ev_s,
            b.available_length + _gather_last(tables.hidden_lengths, broken),
            b.available_length,
        )
        nb = jnp.where(ev_s, b.n_intact - 1, b.n_intact)
        att = b.attached & ~ev_e
        f2 = jnp.where(att, wlc_force(x, la, pol), 0.0)
        b = dataclasses.replace(
            b,
            available_length=la,
            n_intact=nb,
            attached=att,
            integral_s=jnp.where(ev_s, 0.0, i_s),
            integral_e=i_e,
            rate_s=jnp.where(att, sacrificial_rate(f2, nb, lc, pol), 0.0),
            rate_e=jnp.where(att, k_end(f2, pol), 0.0),
            theta_now=jnp.where(ev_s, _gather_last(tables.theta_s, broken + 1), b.theta_now),
        )
        history = update_history(strains(u1, fib), history, fib)
        att_block = attached_per_block(b, tables)
        crack = fib.block_length * jnp.sum(jnp.cumprod(att_block == 0))
        return (u1, history, b), (jnp.sum(f2), crack)

    run = jax.jit(
        lambda: jax.lax.scan(
            step,
            (jnp.zeros((n,)), init_history(n - 1, jnp.float64), bonds0),
            jnp.arange(n_steps),
        )[1]
    )
    return run, dt * (jnp.arange(n_steps) + 1)


def summary(force, crack, times):
    """Peak interface force (pN), the time the crack starts (s), and when all was detached."""
    import numpy as np

    force, crack, times = np.asarray(force), np.asarray(crack), np.asarray(times)
    started = np.nonzero(crack > 0)[0]
    done = np.nonzero(force == 0)[0]
    return {
        "peak_force": float(force.max()),
        "crack_start": float(times[started[0]]) if len(started) else float("nan"),
        "all_detached": float(times[done[0]]) if len(done) else float("nan"),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--dt", type=float, default=1e-5)
    ap.add_argument("--newton", type=int, default=6)
    ap.add_argument("--duration", type=float, default=0.2)
    args = ap.parse_args(argv)
    cfg = sb.ChainConfig(loading=sb.LoadingParams(duration=args.duration))
    run, times = fixed_step_run(cfg, jax.random.PRNGKey(0), args.dt, args.newton)
    t0 = time.perf_counter()
    compiled = run.lower().compile()
    print(f"compile {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    force, crack = jax.block_until_ready(compiled())
    print(
        f"run {time.perf_counter() - t0:.1f} s, {len(times)} steps:", summary(force, crack, times)
    )


if __name__ == "__main__":
    main()
