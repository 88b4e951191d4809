"""Speed of one ae-kf training step (batch 64, 32x32, default model), as ratios in one process.

Two choices made for speed are measured against their alternative, alternating the variants
so that a busy machine slows them alike:

- channels-last input to the spatial broadcast decoder's convolutions (what
  `SpatialBroadcastDecoder.forward` does) against the default contiguous layout;
- flush-to-zero of denormal floats (what `AEKFTrainer.flush_denormal` asks the shared loop for)
  against none, on a trained checkpoint if one is given (denormals appear as training goes on:
  ELU's exp of large negative pre-activations underflows).

    PYTHONPATH=src python bench/aekf_step.py [--checkpoint ae-kf.pt --data FILE] [--rounds 4]
"""

from __future__ import annotations

import argparse
import time

import torch

from latentbench.methods.ae_kf.config import AEKFConfig
from latentbench.methods.ae_kf.model import AEKF
from latentbench.methods.ae_kf.train import AEKFTrainer
from latentbench.training import load_with


def _step_time(model: AEKF, x: torch.Tensor, channels_last: bool, steps: int = 5) -> float:
    """Mean seconds of a forward + backward + Adam step of the autoencoder on frames x."""
    opt = torch.optim.Adam(model.parameters(), lr=1e-5)
    dec = model.decoder

    def step() -> None:
        code = model.encode(x[:, None])[:, 0]
        tiled = code[:, :, None, None].expand(-1, -1, *x.shape[-2:])
        inp = torch.cat([tiled, dec.coords.expand(x.shape[0], -1, -1, -1)], 1)
        if channels_last:
            inp = inp.contiguous(memory_format=torch.channels_last)
        else:
            inp = inp.contiguous()
        loss = (dec.net(inp) - model.standardize(x)).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return (time.perf_counter() - t0) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="", help="a trained ae-kf checkpoint (else untrained)")
    ap.add_argument("--data", default="", help="dataset whose first 64 train frames to use")
    ap.add_argument("--rounds", type=int, default=4, help="alternations of the variants")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    if args.checkpoint:
        model, _ = load_with(AEKFTrainer, args.checkpoint)
    else:
        model = AEKF(AEKFConfig(), (1, 32, 32))
    model.train()
    if args.data:
        from latentbench.data import load_dataset

        x = load_dataset(args.data).split("train").images[:64].float().div(255.0)
    else:
        x = torch.rand(64, 1, 32, 32)
    times: dict[str, list[float]] = {k: [] for k in ("contiguous", "channels-last", "no-ftz")}
    for _ in range(args.rounds):
        torch.set_flush_denormal(True)
        times["contiguous"].append(_step_time(model, x, channels_last=False))
        times["channels-last"].append(_step_time(model, x, channels_last=True))
        torch.set_flush_denormal(False)
        times["no-ftz"].append(_step_time(model, x, channels_last=True))
    torch.set_flush_denormal(False)
    best = {k: min(v) for k, v in times.items()}
    for k, v in best.items():
        print(f"{k:14s} {v * 1000:7.1f} ms/step (best of {args.rounds})")
    cl = best["channels-last"]
    print(f"channels-last speed-up over contiguous: {best['contiguous'] / cl:.2f}x")
    print(f"flush-to-zero speed-up (channels-last): {best['no-ftz'] / cl:.2f}x")


if __name__ == "__main__":
    main()
