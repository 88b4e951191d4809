"""Wall time of a grid of compare runs of realistic length with --jobs 1 and --jobs 2, as a ratio.

The grids run in this process, one after the other, on the same dataset (issue target: at least
1.7x on a 2-core machine): --jobs 1 with its default threads (all cores to each run), --jobs 1
with --threads 1, and --jobs 2 (one thread each). The default grid is NFPF and SINDy-AE with
budgets that make every run last at least 20 s on one core (the script prints the mean run time
and warns when runs are shorter), so worker start-up does not dominate as it did on a grid of
2-3 s runs; each run includes training, filtering and scoring.

    python bench/compare_scale.py [--runs 2] [--episodes 40] [--methods SPEC]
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
    ap.add_argument("--runs", type=int, default=2, help="seeds per method")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument(
        "--methods",
        default="nfpf[epochs=8,flow_warmup=2,particles=300],sindy-ae[epochs=6]",
    )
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
            per_run = float(res.runs["fit_s"].mean())
            print(
                f"--jobs {jobs}, {what}: {len(res.runs)} runs in {times[jobs, threads]:.1f} s "
                f"(mean fit {per_run:.1f} s per run)"
            )
            if jobs == 1 and threads == 1 and per_run < 20:
                print("warning: runs shorter than 20 s: start-up weighs on the ratio")
        print(
            f"cores {os.cpu_count()}; speed-up of --jobs 2 over --jobs 1 (default threads): "
            f"{times[1, None] / times[2, None]:.2f}x; over --jobs 1 --threads 1: "
            f"{times[1, 1] / times[2, None]:.2f}x (target >= 1.7x)"
        )


if __name__ == "__main__":
    main()
