"""Cost per step of CNFPF's learned proposal against the bootstrap proposal on the same model.

Prints numbers; not a test. Both filters run in the same process on the same test segments,
interleaved (flow, bootstrap, codes, flow, bootstrap, codes, ...), so a busy machine slows them
alike; the ratio of the medians is the number to report. Without --checkpoint an untrained
CNFPF on an untrained staged NFPF model is timed (speed does not depend on the weights).

    python bench/proposal_cost.py --checkpoint models/cnfpf-standard.pt --data data/standard.h5 \
        --particles 100 --threads 1
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from latentbench.data import load_dataset
from latentbench.methods.cnfpf.config import CNFPFConfig
from latentbench.methods.cnfpf.estimator import CNFPFEstimator
from latentbench.methods.cnfpf.model import CNFPFModel
from latentbench.methods.nfpf.config import NFPFConfig
from latentbench.methods.nfpf.model import NFPFModel

__all__ = ["main"]


def _estimator(proposal: str, particles: int, checkpoint: Path | None) -> CNFPFEstimator:
    est = CNFPFEstimator(particles=particles, filter_proposal=proposal)
    if checkpoint is not None:
        est.load_checkpoint(checkpoint, device="cpu")
        return est
    torch.manual_seed(0)
    nfpf = NFPFModel(NFPFConfig(), (1, 32, 32))
    est.model, est.device = CNFPFModel(CNFPFConfig(), nfpf).eval(), torch.device("cpu")
    return est


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--data", type=Path, default=Path("data/quick.h5"))
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--segments", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    test = load_dataset(args.data).split("test").segments(50)
    obs = test.without_states()
    k = min(args.segments, obs.n_traj)
    obs = type(obs)(obs.images[:k], obs.controls[:k])
    proposals = ("flow", "bootstrap", "codes")
    ests = {p: _estimator(p, args.particles, args.checkpoint) for p in proposals}
    times: dict[str, list[float]] = {p: [] for p in proposals}
    for p in proposals:  # warm-up
        ests[p].filter(obs, seed=0)
    for r in range(args.repeats):
        for p in proposals:
            t0 = time.perf_counter()
            ests[p].filter(obs, seed=r)
            times[p].append(1000 * (time.perf_counter() - t0) / (obs.n_traj * obs.n_steps))
    med = {p: statistics.median(v) for p, v in times.items()}
    for p in proposals:
        spread = f"{min(times[p]):.2f}-{max(times[p]):.2f}"
        print(f"{p:>6}: {med[p]:.2f} ms per trajectory-step (median of {args.repeats}; {spread})")
    ratio = med["flow"] / med["bootstrap"]
    print(f"learned / bootstrap at {args.particles} particles: {ratio:.2f}x")
    print(f"learned / codes at {args.particles} particles: {med['flow'] / med['codes']:.2f}x")


if __name__ == "__main__":
    main()
