"""Which reading of the paper's parameters would put the crack at the paper's 0.106 s?
(reported in the model pages, docs/model/timing.md; the defaults are not changed)

    python experiments/timing_sensitivity.py [--seeds 2] [--step 0.1] [--out results/sensitivity]

The paper puts the dynamic instability at 0.1063-0.1075 s; this model starts the
crack near 0.17 s. For each parameter p, paper-scale runs at p·(1 + step) and
p/(1 + step) give the elasticities e = d ln y / d ln p (central differences, mean
over seeds) of the initiation time and the peak interface force, and the factor
on p alone that the linearised elasticity says would move the initiation time to
0.106 s: exp(ln(0.106 / t0) / e); readings within a factor 2 are then run to check
the linearisation. Runs are stored in the shared cache
(`sbhl_jax.runs.runcache`), one worker per core.
"""

import argparse
import dataclasses
import json
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.runs import runcache  # noqa: E402

TARGET = 0.106  # s, the paper's time to instability

#: (group, field, what it is) of the readings the paper leaves open
PARAMETERS = (
    ("population", "lc_min", "contour length, lower bound (nm)"),
    ("population", "lc_max", "contour length, upper bound (nm)"),
    ("population", "hidden_coeff", "hidden-loop size C (loops ~ U(0, C Lc/N))"),
    ("polymer", "persistence_length", "persistence length b (nm)"),
    ("polymer", "alpha0", "sacrificial-bond Bell rate α0 (1/s)"),
    ("polymer", "alpha_end", "end-bond Bell rate α_e (1/s)"),
    ("polymer", "dx_break", "sacrificial-bond Δx_f (nm)"),
    ("polymer", "dx_end", "end-bond Δx_e (nm)"),
    ("loading", "speed", "loading speed (nm/s)"),
    ("fibril", "modulus_mineralized", "mineralized fibril modulus (pN/nm²)"),
)


def scaled(config, group, field, factor):
    part = getattr(config, group)
    value = float(getattr(part, field)) * factor
    return dataclasses.replace(config, **{group: dataclasses.replace(part, **{field: value})})


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--step", type=float, default=0.1, help="relative perturbation (default 0.1)")
    ap.add_argument("--out", default="results/sensitivity")
    ap.add_argument("--cache", default=None, help="stored runs (default: OUT/../cache)")
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    cache = pathlib.Path(args.cache or out.parent / "cache")
    base = sb.ChainConfig()
    up, down = 1.0 + args.step, 1.0 / (1.0 + args.step)
    cases = {"base": base}
    for group, field, _ in PARAMETERS:
        cases[f"{field}+"] = scaled(base, group, field, up)
        cases[f"{field}-"] = scaled(base, group, field, down)
    t0 = time.perf_counter()
    runs = [(c, s) for c in cases.values() for s in range(args.seeds)]
    runcache.ensure_runs(cache, runs, workers=args.workers)
    wall = time.perf_counter() - t0

    def measure(config):
        rows = []
        for s in range(args.seeds):
            m = sb.crack_metrics(runcache.load_run(cache, config, s))
            rows.append((m["initiation_time"], m["peak_f_avg"]))
        return np.array(rows)  # [seeds, 2]

    ref = measure(base)
    table = []
    for group, field, label in PARAMETERS:
        hi, lo = measure(cases[f"{field}+"]), measure(cases[f"{field}-"])
        elastic = np.mean((np.log(hi) - np.log(lo)) / (np.log(up) - np.log(down)), axis=0)
        e_t, e_f = float(elastic[0]), float(elastic[1])
        t_ref = float(np.mean(ref[:, 0]))
        factor = float(np.exp(np.log(TARGET / t_ref) / e_t)) if abs(e_t) > 1e-3 else float("inf")
        table.append(
            {
                "parameter": f"{group}.{field}",
                "meaning": label,
                "default": float(getattr(getattr(base, group), field)),
                "elasticity_initiation": e_t,
                "elasticity_peak_force": e_f,
                "factor_for_0.106_s": factor,
            }
        )
    # the readings the linearisation calls plausible (within a factor 2), run to check it
    checks = [r for r in table if 0.5 <= r["factor_for_0.106_s"] <= 2.0]
    for r in checks:
        group, field = r["parameter"].split(".")
        # quasistatic: a reading that makes the interface stronger than the fibril's yield
        # force would otherwise hand over to a dynamic phase that follows the yielding
        # fibril slip by slip (about a minute a run at paper scale); the initiation time is
        # the question, and it is the same either way (the 4 µm chain: 0.1715 s, 8 seeds),
        # so a run that then runs out of trial steps still answers it (throw=False)
        cfg = scaled(base, group, field, r["factor_for_0.106_s"])
        cfg = dataclasses.replace(cfg, dynamic=sb.DynamicParams(mode="quasistatic"))
        got = [sb.simulate(cfg, jax.random.PRNGKey(s), throw=False) for s in range(args.seeds)]
        r["checked_value"] = r["default"] * r["factor_for_0.106_s"]
        r["checked_initiation_s"] = float(
            np.mean([sb.crack_metrics(g)["initiation_time"] for g in got])
        )
        r["checked_peak_interface_force_over_yield"] = max(
            float(np.max(g.interface_force)) / float(cfg.fibril.yield_force) for g in got
        )
        r["checked_results"] = [sb.RESULTS(int(g.result)).name for g in got]
    wall = time.perf_counter() - t0
    result = {
        "target_s": TARGET,
        "base_initiation_s": float(np.mean(ref[:, 0])),
        "base_peak_f_avg": float(np.mean(ref[:, 1])),
        "seeds": args.seeds,
        "step": args.step,
        "wall_s": wall,
        "parameters": table,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "sensitivity.json").write_text(json.dumps(result, indent=2))
    print(
        f"base: initiation {result['base_initiation_s']:.5f} s, peak f_avg "
        f"{result['base_peak_f_avg']:.1f} pN/nm ({args.seeds} seeds); target {TARGET} s\n"
    )
    print(
        "| parameter | default | d ln t_init / d ln p | d ln peak / d ln p | factor on p for 0.106 s |"
    )
    print("|---|---|---|---|---|")
    for r in table:
        print(
            f"| {r['parameter']} | {r['default']:.4g} | {r['elasticity_initiation']:+.3f} | "
            f"{r['elasticity_peak_force']:+.3f} | {r['factor_for_0.106_s']:.3g} |"
        )
    for r in checks:
        print(
            f"\nchecked: {r['parameter']} = {r['checked_value']:.4g} gives initiation at "
            f"{r['checked_initiation_s']:.5f} s (peak F_int "
            f"{r['checked_peak_interface_force_over_yield']:.2f} of the fibril's yield force; "
            f"runs: {', '.join(r['checked_results'])})"
        )
    print(f"\nwall time {wall:.0f} s")


if __name__ == "__main__":
    main()
