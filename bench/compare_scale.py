"""Wall time of a grid of small compare runs with --jobs 1 and --jobs 2, as a ratio.

Both grids run in this process, one after the other, on the same dataset (issue target: at
least 1.7x on a 2-core machine), with compare's defaults: --jobs 1 gives each run all cores as
torch threads, --jobs 2 one thread each. The grid mixes the oracle EKF (a Python loop over
filterpy), PCA (BLAS-heavy) and a one-epoch NFPF training (small-op torch), each run with
filtering and scoring; worker start-up is part of what is measured.

    python bench/compare_scale.py [--runs 8] [--episodes 40] [--methods SPEC]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from latentbench.collect import collect
from latentbench.compare import run_compare
from latentbench.presets import PRESETS
from latentbench.registry import parse_methods


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=4, help="seeds per method")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--methods", default="ekf,pca,nfpf[epochs=1,flow_warmup=0,particles=200]")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "bench.h5"
        collect(replace(PRESETS["quick"].collect, episodes=args.episodes, max_steps=150), data)
        specs = parse_methods(args.methods)
        seeds = list(range(args.runs))
        times = {}
        for jobs, threads in ((1, None), (1, 1), (2, None)):
            t0 = time.perf_counter()
            res = run_compare(
                data=data,
                specs=specs,
                seeds=seeds,
                out=Path(tmp) / f"j{jobs}t{threads}",
                preset=PRESETS["quick"],
                jobs=jobs,
                threads=threads,
                progress=False,
            )
            times[jobs, threads] = time.perf_counter() - t0
            assert (res.runs["status"] == "ok").all(), res.runs[["status", "reason"]]
            what = f"--threads {threads}" if threads else "default threads (cores / jobs)"
            print(f"--jobs {jobs}, {what}: {len(res.runs)} runs in {times[jobs, threads]:.1f} s")
        print(
            f"cores {os.cpu_count()}; speed-up of --jobs 2 over --jobs 1 (default threads): "
            f"{times[1, None] / times[2, None]:.2f}x; over --jobs 1 --threads 1: "
            f"{times[1, 1] / times[2, None]:.2f}x (target >= 1.7x)"
        )


if __name__ == "__main__":
    main()
