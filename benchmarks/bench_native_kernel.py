"""What a hand-fused native kernel (XLA FFI) would buy the pull's step,
measured instead of estimated.

Builds `native_kernel/dense.cc` with g++ (skips, saying so, without one), checks it
against the XLA passes of `kinetics.trial_step`'s dense part on one state, then
times in one process, alternating: the kernel on one thread, the kernel on two
(half the slots on XLA's intra-op pool), and the XLA passes (this process's
threads). Each inside a `lax.scan` of --steps steps, at full width.

    python benchmarks/bench_native_kernel.py [--n-polymers 100000] [--steps 400] [--repeats 5]
"""

import argparse
import ctypes
import pathlib
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.polymer.kinetics import k_end, sacrificial_rate  # noqa: E402
from sbhl_jax.polymer.wlc import wlc_force, wlc_regularised  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
FLAGS = ["-O3", "-march=native", "-fopenmp-simd", "-fno-math-errno", "-fno-trapping-math"]


def build(out_dir: pathlib.Path) -> pathlib.Path:
    lib = out_dir / "libsbhl_dense.so"
    cmd = ["g++", *FLAGS, "-shared", "-fPIC", "-std=c++17", "-w", f"-I{jax.ffi.include_dir()}"]
    subprocess.run([*cmd, str(HERE / "native_kernel" / "dense.cc"), "-o", str(lib)], check=True)
    return lib


def dense_xla(st, tables, params, x, dt):
    """The dense part of `trial_step` (mixed precision, every slot
    loading; the regularised count still from x/La, as the native kernel does)."""
    la, f32 = st.available_length, jnp.float32
    xx = jnp.broadcast_to(x, la.shape)
    f1 = jnp.where(st.attached, wlc_force(xx.astype(f32), la.astype(f32), params), 0.0)
    fk = f1.astype(f32)
    g_s = sacrificial_rate(fk, st.n_intact, tables.contour_length.astype(f32), params)
    g_s = jnp.where(st.attached, g_s, 0.0).astype(f32)
    g_e = jnp.where(st.attached, k_end(fk, params), 0.0).astype(f32)
    g_s64, g_e64 = g_s.astype(jnp.float64), g_e.astype(jnp.float64)
    r_s, r_e = st.rate_s.astype(jnp.float64), st.rate_e.astype(jnp.float64)
    on = st.attached
    i_s = jnp.where(on, st.integral_s + 0.5 * (r_s + g_s64) * dt, st.integral_s)
    i_e = jnp.where(on, st.integral_e + 0.5 * (r_e + g_e64) * dt, st.integral_e)
    ev = on & (((st.n_intact > 0) & (i_s >= st.theta_now)) | (i_e >= tables.theta_e))
    corr = jnp.maximum(jnp.abs(g_s64 - r_s), jnp.abs(g_e64 - r_e)) * (0.5 * dt)
    corr = jnp.where(on & ~ev, corr, 0.0)
    corr = jnp.where(jnp.isfinite(i_s) & jnp.isfinite(i_e), corr, jnp.inf)
    n_reg = jnp.sum(on & wlc_regularised(xx, la, params))
    red = jnp.stack(
        [jnp.max(corr, initial=0.0), jnp.sum(f1.astype(jnp.float64)), n_reg.astype(float)]
    )
    return i_s, i_e, g_s, g_e, ev, red


def dense_native(target, st, tables, params, x, dt):
    p, m = params, tables.n_slots
    scalars = jnp.array(
        [x, dt, 1.0, p.kT / p.persistence_length, p.z_reg, p.alpha0, p.beta0, p.alpha_end]
        + [p.dx_break / p.kT, p.dx_form / p.kT, p.dx_end / p.kT, 1.0 / p.persistence_length],
        jnp.float64,
    )
    f64, f32 = (jax.ShapeDtypeStruct((m,), t) for t in (jnp.float64, jnp.float32))
    out = (
        f64,
        f64,
        f32,
        f32,
        jax.ShapeDtypeStruct((m,), jnp.bool_),
        jax.ShapeDtypeStruct((3,), jnp.float64),
    )
    return jax.ffi.ffi_call(target, out)(
        scalars, st.available_length, st.n_intact, st.attached, st.integral_s, st.integral_e,
        st.rate_s, st.rate_e, st.theta_now, tables.theta_e, tables.contour_length,
    )  # fmt: skip


def looped(fn, n_steps):
    """`fn` for n_steps steps in one scan, each step's integrals fed to the next."""

    @jax.jit
    def run(st):
        def body(carry, k):
            st, acc = carry
            i_s, i_e, g_s, g_e, ev, red = fn(st, 20.0 + 1e-3 * k, 1e-6)
            st = eqx.tree_at(
                lambda s: (s.integral_s, s.integral_e, s.rate_s, s.rate_e),
                st,
                (i_s * 1e-9, i_e * 1e-9, g_s, g_e),
            )
            return (st, acc + red[0] + red[1] + jnp.sum(ev) + g_s[0] + g_e[0]), None

        (st, acc), _ = jax.lax.scan(body, (st, 0.0), jnp.arange(n_steps, dtype=jnp.float64))
        return acc

    return run


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--n-polymers", type=int, default=100_000)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    if shutil.which("g++") is None:
        print("skipped: no g++ on this machine to build native_kernel/dense.cc")
        return
    tmp = pathlib.Path(tempfile.mkdtemp())
    lib = ctypes.cdll.LoadLibrary(str(build(tmp)))
    for name in ("Dense", "Dense2"):
        jax.ffi.register_ffi_target(
            f"sbhl_{name.lower()}", jax.ffi.pycapsule(getattr(lib, name)), platform="cpu"
        )
    params = sb.PolymerParams()
    pop = sb.sample_population(jax.random.PRNGKey(0), args.n_polymers, 8)
    tables = sb.make_tables(pop)
    st = sb.init_bonds(tables, params, 0.0, "mixed")

    def native(target):
        return lambda s, x, dt: dense_native(target, s, tables, params, x, dt)

    def xla(s, x, dt):
        return dense_xla(s, tables, params, x, dt)

    variants = {
        "native, 1 thread": native("sbhl_dense"),
        "native, 2 threads": native("sbhl_dense2"),
    }
    variants["XLA passes"] = xla
    # agreement at an extension where every kind of slot occurs (regularised, capped)
    ref = jax.jit(xla)(st, 60.0, 1e-4)
    for name in list(variants)[:2]:
        got = jax.jit(variants[name])(st, 60.0, 1e-4)
        rel = max(
            float(np.max(np.abs(np.asarray(a) - np.asarray(b)) / (np.abs(np.asarray(b)) + 1e-300)))
            for a, b in zip(got[:4], ref[:4], strict=True)
        )
        flags = int(np.sum(np.asarray(got[4]) != np.asarray(ref[4])))
        print(f"{name}: max relative difference from XLA {rel:.1e}, event flags differing {flags}")
    runs = {k: looped(f, args.steps) for k, f in variants.items()}
    for r in runs.values():
        jax.block_until_ready(r(st))
    times = {k: [] for k in runs}
    for _ in range(args.repeats):
        for k, r in runs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(r(st))
            times[k].append((time.perf_counter() - t0) / args.steps * 1e6)
    print(f"devices: {jax.devices()}; {tables.n_slots} slots, {args.steps} steps a scan")
    base = statistics.median(times["XLA passes"])
    for k, ts in times.items():
        med = statistics.median(ts)
        print(
            f"{k:18s} {med:8.1f} us a step (median of {args.repeats}; min {min(ts):.1f}), "
            f"{base / med:.2f}x the XLA passes"
        )
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
