"""Wall time of a grid of small compare runs with --jobs 1 and --jobs 2, as a ratio.

Both grids run in this process, one after the other, on the same dataset (issue target: at
least 1.7x on a 2-core machine). Each run is a PCA fit + filter + scoring of a few seconds, so
process start-up is part of what is measured.

    python bench/compare_scale.py [--runs 12] [--episodes 60]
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
    ap.add_argument("--runs", type=int, default=12, help="runs per grid (seeds x methods)")
    ap.add_argument("--episodes", type=int, default=60)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "bench.h5"
        collect(replace(PRESETS["quick"].collect, episodes=args.episodes, max_steps=150), data)
        specs = parse_methods("pca[components=24,stack=2]")
        seeds = list(range(args.runs))
        times = {}
        for jobs in (1, 2):
            t0 = time.perf_counter()
            res = run_compare(
                data=data,
                specs=specs,
                seeds=seeds,
                out=Path(tmp) / f"j{jobs}",
                preset=PRESETS["quick"],
                jobs=jobs,
                progress=False,
            )
            times[jobs] = time.perf_counter() - t0
            assert (res.runs["status"] == "ok").all(), res.runs[["status", "reason"]]
            print(f"--jobs {jobs}: {len(seeds)} runs in {times[jobs]:.1f} s")
        print(
            f"cores {os.cpu_count()}; speed-up --jobs 2 over --jobs 1: "
            f"{times[1] / times[2]:.2f}x (target >= 1.7x)"
        )


if __name__ == "__main__":
    main()
