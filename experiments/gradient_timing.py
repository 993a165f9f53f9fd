"""The paper's timing by gradients: the elasticity table of docs/model/timing.md from one
`sensitivity` run per seed, beside central differences, and the calibrations of
`population.lc_max` and `loading.speed` that put the crack's initiation at 0.106 s.

    python experiments/gradient_timing.py [--seeds 2] [--step 0.01] [--out results/gradients]

For each seed, one run whose edge block carries the tangents of five parameters gives the
elasticities d ln t_init / d ln p; paper-scale runs at p (1 ± step) with the same key give
the central differences. Then `calibrate` (Newton in the logarithms, one sensitivity run a step)
finds the contour-length bound and, separately, the loading speed for 0.106 s (seed 0,
quasistatic as in the model pages), each checked by a plain run. Writes OUT/gradients.json.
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
from sbhl_jax.study.derivatives import TIMING_PATHS, with_values  # noqa: E402

TARGET = 0.106  # s, the paper's time to instability


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--step", type=float, default=0.01, help="relative step (default 0.01)")
    ap.add_argument("--out", default="results/gradients")
    args = ap.parse_args(argv)
    base = sb.ChainConfig().resolved()
    rows = {p: {"tangent": [], "central": []} for p in TIMING_PATHS}
    walls = []
    for seed in range(args.seeds):
        key = jax.random.PRNGKey(seed)
        t0 = time.perf_counter()
        sens = sb.sensitivity(base, key, wrt=TIMING_PATHS, metrics=("initiation_time",))
        walls.append(time.perf_counter() - t0)
        for p in TIMING_PATHS:
            theta = sens.parameters[p]
            up, down = (
                sb.crack_metrics(
                    sb.simulate(with_values(base, (p,), [theta * (1 + s * args.step)]), key)
                )["initiation_time"]
                for s in (1, -1)
            )
            rows[p]["tangent"].append(sens.elasticities["initiation_time"][p])
            rows[p]["central"].append(
                (np.log(up) - np.log(down)) / (np.log1p(args.step) - np.log1p(-args.step))
            )
    quasistatic = dataclasses.replace(base, dynamic=sb.DynamicParams(mode="quasistatic"))
    calibrations = {}
    for path in ("population.lc_max", "loading.speed"):
        t0 = time.perf_counter()
        fit = sb.calibrate(
            quasistatic, jax.random.PRNGKey(0), {"initiation_time": TARGET}, [path], rtol=1e-3
        )
        check = sb.crack_metrics(sb.simulate(fit.config, jax.random.PRNGKey(0), throw=False))
        calibrations[path] = {
            "value": fit.parameters[path],
            "runs": fit.runs,
            "converged": fit.converged,
            "history": fit.history,
            "checked_initiation_s": check["initiation_time"],
            "wall_s": time.perf_counter() - t0,
        }
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = {
        "step": args.step,
        "seeds": args.seeds,
        "sensitivity_wall_s": walls,
        "elasticities": rows,
        "calibrations": calibrations,
    }
    (out / "gradients.json").write_text(json.dumps(result, indent=2))
    print("| parameter | d ln t_init / d ln p, one run carrying tangents | central differences |")
    print("|---|---|---|")
    for p in TIMING_PATHS:
        t, c = np.mean(rows[p]["tangent"]), np.mean(rows[p]["central"])
        print(f"| {p} | {t:+.4f} | {c:+.4f} |")
    print(f"\nsensitivity runs (5 parameters): {', '.join(f'{w:.1f} s' for w in walls)}")
    for p, c in calibrations.items():
        print(
            f"calibrated {p} = {c['value']:.5g} in {c['runs']} runs "
            f"(converged: {c['converged']}); a plain run starts the crack at "
            f"{c['checked_initiation_s']:.5f} s ({c['wall_s']:.0f} s)"
        )


if __name__ == "__main__":
    main()
