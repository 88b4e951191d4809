"""The checks and tables of `bench/gpu_smoke.sh` (see there), from the files it wrote.

Run: `.venv/bin/python bench/gpu_smoke_check.py OUT DEVICE`; exit status 1 if a check fails.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd

from latentbench.data import load_dataset

R2 = ["r2_x", "r2_x_dot", "r2_theta", "r2_theta_dot"]
EXACT_TOL = 1e-4  # the exact Kalman filter of one model on two devices
PF_TOL = 0.03  # a particle filter's R^2 on two devices: other random streams


def _runs(out: Path, step: str, device: str, failures: list[str]) -> dict[str, pd.DataFrame]:
    """Each device's runs.csv of `step` (indexed by method); a run not ok is a failure."""
    runs = {}
    for d in ("cpu", device):
        r = runs[d] = pd.read_csv(out / f"{step}-{d}" / "runs.csv").set_index("method")
        bad = r[r["status"] != "ok"]
        failures += [
            f"{step} on {d}: {m} {row['status']}: {row['reason']}" for m, row in bad.iterrows()
        ]
    return runs


def main() -> int:
    out, device = Path(sys.argv[1]), sys.argv[2]
    failures: list[str] = []
    times = dict(line.split() for line in (out / "times.txt").read_text().splitlines())

    a = load_dataset(out / "quick-cpu.h5").images
    b = load_dataset(out / f"quick-{device}.h5").images
    moved = np.abs(a.astype(np.int16) - b.astype(np.int16))
    print(
        f"1. collect: cpu {float(times['collect-cpu']):.1f} s, {device} "
        f"{float(times[f'collect-{device}']):.1f} s; pixels that differ "
        f"{float((moved > 0).mean()):.2e}, by at most {int(moved.max())} grey levels"
    )
    if moved.max() > 1:
        failures.append(f"collect: a pixel differs by {int(moved.max())} grey levels")

    runs = _runs(out, "compare", device, failures)
    print(
        f"\n2. compare --preset quick, seed 0 (wall: cpu {float(times['compare-cpu']):.0f} s, "
        f"{device} {float(times[f'compare-{device}']):.0f} s)"
    )
    cols = ["fit_s", "filter_ms_per_step", "ctrl_ms_per_step", *R2]
    table = pd.DataFrame({f"{c} {d}": runs[d][c] for c in cols for d in runs})
    print(table.round(3).to_string())
    speed = runs["cpu"]["fit_s"] / runs[device]["fit_s"]
    print("fit speed-up on " + device + ": " + ", ".join(f"{m} {v:.2f}x" for m, v in speed.items()))

    same = _runs(out, "filter", device, failures)
    print(
        f"\n3. one model filtered on both devices (models trained on {device}: ae-kf "
        f"{float(times[f'train-ae-kf-{device}']):.0f} s, nfpf "
        f"{float(times[f'train-nfpf-{device}']):.0f} s)"
    )
    for method, tol in (("ae-kf", EXACT_TOL), ("nfpf", PF_TOL)):
        x, y = same["cpu"].loc[method, R2], same[device].loc[method, R2]
        gap = float((x - y).abs().max(skipna=False))  # NaN (a failed run) fails the check
        verdict = "ok" if gap <= tol else "FAILED"
        print(
            f"{method}: R^2 cpu {x.round(4).tolist()}, {device} {y.round(4).tolist()}: "
            f"largest gap {gap:.2e} (tolerance {tol}) {verdict}"
        )
        if not gap <= tol:
            failures.append(f"{method}: R^2 gap {gap:.2e} between cpu and {device}")
    print("\n" + ("all checks passed" if not failures else "FAILED:\n  " + "\n  ".join(failures)))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
