"""Benchmark: `sbhl fit` on all 104 CNGA1 curves, as a user runs it.

1. the default (b per curve about a log-normal population and a force offset per curve,
   sandwich ±, 5-fold cross-validated PIT): target <= 2 minutes;
2. `--uncertainty bootstrap --n-bootstrap 200 --cv-folds 0`: target <= 10 minutes;
3. `--variant shared` (one b, otherwise the defaults).
Wall times include loading, preprocessing, compilation and the report. Each in a fresh
process (no compilation shared). `python benchmarks/bench_afm_uncertainty.py [which]`,
which = default | bootstrap | shared | both (default both: the first two).
"""

import pathlib
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data" / "afm" / "fodis" / "CNGA1_104_selected.txt"
WHICH = sys.argv[1] if len(sys.argv) > 1 else "both"
RUNS = {
    "default": [],
    "bootstrap": ["--uncertainty", "bootstrap", "--n-bootstrap", "200", "--cv-folds", "0"],
    "shared": ["--variant", "shared"],
}

for name, extra in RUNS.items():
    if WHICH != name and not (WHICH == "both" and name != "shared"):
        continue
    with tempfile.TemporaryDirectory() as d:
        cmd = [sys.executable, "-m", "sbhl_jax.cli", "fit", str(DATA), "--out", f"{d}/fit", *extra]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        dt = time.perf_counter() - t0
        print(proc.stdout[-3000:])
        if proc.returncode:
            print(proc.stderr[-3000:])
        print(f"== {name}: {dt:.1f} s (exit {proc.returncode})\n", flush=True)
