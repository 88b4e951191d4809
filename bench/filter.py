"""Speed of NFPF filtering: steps per second, and the gain of running the flow once per frame.

Prints numbers; not a test. The model is a default-config NFPF model with its Glow blocks active
(untrained unless --checkpoint is given: speed does not depend on the weights). The "naive"
filter evaluates log p(y_t | x) by running the flow on y_t once for every particle, as
normflows' ``MultiscaleFlow.log_prob`` would; both filters run in the same process.

    python bench/filter.py --particles 1000 --threads 2
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from torch import Tensor

from latentbench.datatypes import Observations
from latentbench.dequant import dequantize
from latentbench.filtering import particle_filter
from latentbench.methods.nfpf.config import NFPFConfig
from latentbench.methods.nfpf.model import NFPFModel
from latentbench.methods.nfpf.train import NFPFTrainer
from latentbench.training import load_with

__all__ = ["main"]


def _observations(steps: int, size: int) -> Observations:
    gen = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (1, steps, 1, size, size), generator=gen, dtype=torch.uint8)
    controls = torch.randint(0, 2, (1, steps, 1), generator=gen).float() * 2 - 1
    return Observations(images=images, controls=controls)


def _naive(model: NFPFModel, obs: Observations, m: int) -> float:
    """Seconds per step of a bootstrap PF that runs the flow once per particle."""
    y = dequantize(obs.images, torch.Generator().manual_seed(0))[0]
    flow = model.flow

    def log_lik(x: Tensor, t: int) -> Tensor:
        z, log_det = flow.encode(y[t].expand(m, *y.shape[1:]))  # M flow evaluations
        return (flow.base.log_prob(z, x[0][:, None])[:, 0] + log_det)[None]

    gen = torch.Generator().manual_seed(1)
    t0 = time.perf_counter()
    with torch.no_grad():
        particle_filter(
            log_likelihood=log_lik,
            transition=model.dynamics.transition(gen),
            initial=model.dynamics.initial(gen),
            controls=obs.controls,
            n_steps=obs.n_steps,
            n_particles=m,
            generator=gen,
            keep_particles=False,
        )
    return (time.perf_counter() - t0) / obs.n_steps


def _fast(model: NFPFModel, obs: Observations, m: int) -> float:
    """Seconds per step of the NFPF filter (flow once per frame, mu_phi per particle)."""
    t0 = time.perf_counter()
    with torch.no_grad():
        model.evidence(
            obs, particles=m, generator=torch.Generator().manual_seed(1), proposal=False, keep=True
        )
    return (time.perf_counter() - t0) / obs.n_steps


def main(argv: list[str] | None = None) -> None:
    """Parse arguments, time both filters, print steps/s and the ratio."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=100, help="steps of the NFPF filter")
    ap.add_argument("--naive-steps", type=int, default=5, help="steps of the naive filter")
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--checkpoint", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    if args.checkpoint is not None:
        model, _ = load_with(NFPFTrainer, args.checkpoint)
    else:
        torch.manual_seed(0)
        model = NFPFModel(NFPFConfig(flow_warmup=0), (1, args.size, args.size))
        model.flow.initialize(dequantize(_observations(64, args.size).images[0]))
    model.eval()
    m = args.particles
    _fast(model, _observations(5, args.size), m)  # warm-up
    fast = _fast(model, _observations(args.steps, args.size), m)
    naive = _naive(model, _observations(args.naive_steps, args.size), m)
    print(
        f"image {args.size}x{args.size}, {m} particles, {args.threads} threads, "
        f"glow levels {model.cfg.levels} x blocks {model.cfg.blocks}"
    )
    print(
        f"nfpf filter  (flow once per frame):    {1 / fast:9.1f} steps/s ({1e3 * fast:.2f} ms/step)"
    )
    print(
        f"naive filter (flow once per particle): {1 / naive:9.2f} steps/s "
        f"({1e3 * naive:.1f} ms/step)"
    )
    print(f"speed-up: {naive / fast:.1f}x")


if __name__ == "__main__":
    main()
