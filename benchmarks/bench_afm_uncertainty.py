"""Benchmark: `sbhl fit` on all 104 CNGA1 curves, as a user runs it.

1. "default": the defaults (hierarchical+offset, sandwich ±, 5-fold cross-validated PIT):
   target <= 30 s;
2. "nocv": the same with `--cv-folds 0`: target <= 15 s;
3. "bootstrap": `--uncertainty bootstrap --n-bootstrap 200 --cv-folds 0`: target <= 120 s;
4. "shared": `--variant shared` (one b, otherwise the defaults).
Wall times of fresh processes, end to end: import, loading, preprocessing, the fit (its
programs from the compilation cache, warmed by a first run that is not counted), the
report and the overlay. Median of `REPEATS` (3) runs each.
`python benchmarks/bench_afm_uncertainty.py [which]`, which = default | nocv | bootstrap |
shared | all (default: the first three).
"""

import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data" / "afm" / "fodis" / "CNGA1_104_selected.txt"
WHICH = sys.argv[1] if len(sys.argv) > 1 else "first three"
REPEATS = 3
RUNS = {
    "default": ([], 30.0),
    "nocv": (["--cv-folds", "0"], 15.0),
    "bootstrap": (["--uncertainty", "bootstrap", "--n-bootstrap", "200", "--cv-folds", "0"], 120.0),
    "shared": (["--variant", "shared"], None),
}


def run(extra):
    """Seconds of one `sbhl fit` in a fresh process, and its last lines."""
    with tempfile.TemporaryDirectory() as d:
        cmd = [sys.executable, "-m", "sbhl_jax.cli", "fit", str(DATA), "--out", f"{d}/fit", *extra]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        dt = time.perf_counter() - t0
    if proc.returncode:
        sys.exit(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return dt, proc.stdout[-600:]


for name, (extra, target) in RUNS.items():
    if not (WHICH in (name, "all") or (WHICH == "first three" and name != "shared")):
        continue
    run(extra)  # warms the compilation cache for this configuration
    times, tail = [], ""
    for _ in range(REPEATS):
        dt, tail = run(extra)
        times.append(dt)
    med = statistics.median(times)
    verdict = (
        "" if target is None else f"; target {target:.0f} s: {'met' if med <= target else 'MISSED'}"
    )
    print(tail)
    print(
        f"== {name}: median {med:.1f} s of {', '.join(f'{t:.1f}' for t in times)}{verdict}\n",
        flush=True,
    )
