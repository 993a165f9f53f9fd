"""The dynamic phase of the fibril-breakage run: paper scale,
unmineralized (φ = 0), D = 25/nm, N = 8. The quasistatic phase runs to the switch
at (1 - δ) ε_y; then the Newmark solver runs through yield and failure to
`settle_time` after it. Prints each phase's wall time (compile apart; the dynamic phase
run `--repeats` times from the same switch, with the median) and the dynamic steps/s.

    python benchmarks/bench_dynamic.py [--repeats 3] [--n-blocks 100] [--density 25] [--settle 5e-9] [--max-steps N]
        [--against-full]

`--against-full` also runs the phase with every step evaluating every polymer
(`DynamicParams(held_rtol=None)`), alternating with the default's runs from the same
switch, and prints both medians.
"""

import argparse
import dataclasses
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.runs import programs  # noqa: E402
from sbhl_jax.runs.driver import Phase, drive, dynamic_done, quasistatic_done  # noqa: E402
from sbhl_jax.runs.result import to_result  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeats", type=int, default=3, help="runs of the dynamic phase")
    ap.add_argument("--n-blocks", type=int, default=100)
    ap.add_argument("--density", type=float, default=25.0)
    ap.add_argument("--settle", type=float, default=5e-9, help="s simulated after the failure")
    ap.add_argument("--max-steps", type=int, default=1_000_000, help="dynamic trial steps at most")
    ap.add_argument(
        "--output-rows",
        type=int,
        default=12000,
        help="DynamicParams.output_rows (one per long step)",
    )
    ap.add_argument("--dt-max", type=float, default=None, help="DynamicParams.dt_max (s)")
    ap.add_argument(
        "--against-full",
        action="store_true",
        help="also time the phase without held segments (held_rtol=None), alternately",
    )
    ap.add_argument("--strain-step", type=float, default=None, help="DynamicParams.strain_step")
    ap.add_argument(
        "--displacement-step", type=float, default=None, help="DynamicParams.displacement_step (nm)"
    )
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats: at least 1, got {args.repeats}")
    cfg = sb.ChainConfig(
        fibril=sb.FibrilParams(
            n_blocks=args.n_blocks, length=20.0 * args.n_blocks, mineralization=0.0
        ),
        population=sb.PopulationParams(density=args.density, n_bonds=8),
        dynamic=sb.DynamicParams(
            settle_time=args.settle,
            max_duration=5e-3,
            output_rows=args.output_rows,
            max_steps=args.max_steps,
            **{
                k: v
                for k, v in (
                    ("dt_max", args.dt_max),
                    ("strain_step", args.strain_step),
                    ("displacement_step", args.displacement_step),
                )
                if v is not None
            },
        ),
    ).resolved()
    key = jax.random.PRNGKey(0)
    n_poly = args.n_blocks * cfg.slots_per_block

    t0 = time.perf_counter()
    tables, state = programs.setup(key, cfg)
    quasistatic = Phase(
        chunk=lambda s: programs.quasistatic_chunk(s, tables, cfg, n_trials=2000),
        done=lambda s: quasistatic_done(s, cfg),
    )
    state = drive(quasistatic, state)
    jax.block_until_ready(state)
    t_qs = time.perf_counter() - t0
    print(
        f"{args.n_blocks} blocks, {n_poly} polymers: quasistatic phase {t_qs:.1f} s incl. compile, "
        f"{int(state.n_trials)} trial steps, ended with result {int(state.result)} at t = {float(state.t):.5f} s"
    )
    if int(state.result) not in (int(sb.RESULTS.switched), int(sb.RESULTS.qs_instability)):
        print("no switch: the interface failed first")
        return
    start = programs.start_dynamic(state, tables, cfg)
    t0 = time.perf_counter()
    # compiled ahead to time it apart; the chunks below find it compiled (`programs.py`)
    programs.dynamic_chunk.compile(start, tables, cfg, n_trials=2000)
    t_compile = time.perf_counter() - t0
    full = dataclasses.replace(cfg, dynamic=dataclasses.replace(cfg.dynamic, held_rtol=None))
    variants = {"default": cfg, "full": full} if args.against_full else {"default": cfg}
    if args.against_full:
        programs.dynamic_chunk.compile(start, tables, full, n_trials=2000)
    walls = {k: [] for k in variants}
    counts = {k: set() for k in variants}
    for r in range(args.repeats):  # the same program from the same state: the same steps
        for name, c in variants.items():  # alternately, so that drift hits both alike
            t0 = time.perf_counter()
            dynamic = Phase(
                chunk=lambda s, c=c: programs.dynamic_chunk(s, tables, c, n_trials=2000),
                done=dynamic_done,
                show=lambda s, started, stream, final=False: stream.write(
                    f"\r[dynamic] {float(s.t - s.t_switch):.3e} s after the switch, "
                    f"{int(s.n_trials)} steps"
                ),
            )
            out = drive(dynamic, start, progress=r == 0 and name == "default")
            jax.block_until_ready(out)
            walls[name].append(time.perf_counter() - t0)
            counts[name].add(int(out.n_trials))
            if name == "default":
                dyn = out
    for name, seen in counts.items():
        if len(seen) != 1:
            raise RuntimeError(f"the {name} repeats took different step counts: {sorted(seen)}")
    if args.against_full:
        t_full = float(np.median(walls["full"]))
        print(
            f"\nwithout held segments (held_rtol=None): {t_full:.1f} s (median of "
            f"{args.repeats}: {', '.join(f'{w:.1f}' for w in walls['full'])}), "
            f"{counts['full'].pop()} trial steps"
        )
    walls = walls["default"]
    t_dyn = float(np.median(walls))
    res = to_result(state, cfg, dyn)
    steps = int(dyn.n_trials)
    print(
        f"\ndynamic phase: {t_dyn:.1f} s (goal <= 4 s; median of {args.repeats}: "
        f"{', '.join(f'{w:.1f}' for w in walls)}), compile {t_compile:.1f} s, "
        f"{steps} trial / {int(dyn.n_accepted)} accepted steps, {steps / t_dyn:.0f} steps/s, "
        f"{n_poly * steps / t_dyn:.3e} polymer-steps/s; result {int(dyn.result)}; "
        f"{int(dyn.n_held)} held steps in {int(dyn.n_segments)} segments"
    )
    print(
        f"switch {float(res.switch_time):.6f} s, spring failure {float(res.break_time):.6f} s "
        f"({(float(res.break_time) - float(res.switch_time)) * 1e3:.3f} ms later)"
    )
    k = int(res.n_outputs)
    print(f"dynamic outputs every {float(res.stats['dynamic_output_interval']):.3g} s at the end")
    s = np.asarray(res.spring_force[:k])
    print(f"detached blocks: {int(np.sum(np.isfinite(np.asarray(res.block_detach_time))))}")
    print(
        "largest spring forces (µN):",
        np.round(s.max(axis=0)[:6] * 1e-6, 3),
        f"yield {float(cfg.fibril.yield_force) * 1e-6:.3f}",
    )
    e = res.energy
    print(
        f"energy balance error {float(e['balance_error'][k - 1]) / float(e['external_work'][k - 1]):.2e} of W"
    )


if __name__ == "__main__":
    main()
