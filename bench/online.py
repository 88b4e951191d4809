"""Cost of one online step of the Kalman rows: the constant-cost step against filtering the
whole prefix at every step (the old `PrefixOnline`), in the same process.

Run: `.venv/bin/python bench/online.py [--steps 500] [--threads 1]`. An lgssm fitted on small
synthetic frames and an ae-kf model (untrained: the cost does not depend on the weights) step
through one episode of `--steps` 32x32 frames both ways; the script prints ms per step for
each, their ratio, and the largest difference of the means (the two are the same filter).
"""

from __future__ import annotations

import argparse
import time

import torch

from latentbench.datatypes import Observations, SplitData
from latentbench.estimators.lgssm import LGSSMEstimator
from latentbench.methods.ae_kf.config import AEKFConfig
from latentbench.methods.ae_kf.estimator import AEKFEstimator
from latentbench.methods.ae_kf.model import AEKF
from latentbench.online import PrefixOnline, step_through


def blobs(frames: int, seed: int, size: int = 32) -> tuple[torch.Tensor, torch.Tensor]:
    """(frames, 1, size, size) uint8 frames of a dark blob on a random walk, and +-1 controls."""
    gen = torch.Generator().manual_seed(seed)
    cols = torch.arange(float(size))
    u = torch.where(torch.rand(frames, generator=gen) < 0.5, -1.0, 1.0)
    pos = (size / 2 + 0.3 * torch.cumsum(u, 0)).clamp(3, size - 4)
    img = 255 * (1 - torch.exp(-0.5 * (cols[None, :] - pos[:, None]) ** 2))
    images = img[:, None, None, :].expand(frames, 1, size, size).round().to(torch.uint8)
    return images.contiguous(), u[:, None]


def timed(online, obs: Observations) -> tuple[float, torch.Tensor]:
    t0 = time.perf_counter()
    means = step_through(online, obs)
    return 1000 * (time.perf_counter() - t0) / obs.n_steps, means


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    images, u = blobs(2000, 0)
    train = SplitData(images, u, torch.full((20,), 100))
    lgssm = LGSSMEstimator(latent_dim=4, em_iters=3)
    lgssm.fit(train, train, seed=0, device="cpu")
    aekf = AEKFEstimator()
    aekf.model = AEKF(AEKFConfig(), (1, 32, 32)).eval()
    aekf.model.ssm_R_diag.fill_(0.1)  # a valid code model (it is fitted after training)
    ep_images, ep_u = blobs(args.steps, 1)
    obs = Observations(ep_images[None], ep_u[None])
    print(f"{args.steps} steps of 32x32 frames, {args.threads} torch thread(s)")
    head = ("method", "prefix ms/step", "online ms/step", "ratio", "max |diff|")
    print("{:<8} {:>15} {:>15} {:>7} {:>11}".format(*head))
    for name, est in (("lgssm", lgssm), ("ae-kf", aekf)):
        with torch.no_grad():
            old_ms, old = timed(PrefixOnline(est, 5), obs)
            new_ms, new = timed(est.online(5), obs)
        diff = float((old.double() - new.double()).abs().max())
        print(f"{name:<8} {old_ms:>15.2f} {new_ms:>15.3f} {old_ms / new_ms:>6.0f}x {diff:>11.2e}")


if __name__ == "__main__":
    main()
