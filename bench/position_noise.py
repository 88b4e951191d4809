"""Speed of the errors-in-variables base's log-density: the hidden-space form against the direct.

Prints numbers; not a test (tests/test_flow.py checks both against the dense Gaussian). The base
is NFPF's `position_noise` base at the standard preset's size (D = 1024 outputs, mu_phi
2 -> Fourier(6) -> 128 -> 256 -> D), evaluated for N trajectories x M particles as the filter
does once per step. The direct form builds the D-sized mean and its Jacobian for every particle
(three D-sized outputs: the value and two forward-mode tangents) and reduces them; the
hidden-space form (the one in
`StateGaussianBase.log_prob`) takes every quadratic form in the 256-d hidden layer. Both run in
the same process, alternating, best of `--repeats`.

    python bench/position_noise.py --particles 1000 --threads 1
"""

from __future__ import annotations

import argparse
import math
import time

import torch
from torch import Tensor

from latentbench.models.flow import StateGaussianBase

LOG2PI = math.log(2.0 * math.pi)

__all__ = ["main", "direct_log_prob"]


def direct_log_prob(base: StateGaussianBase, z: Tensor, x: Tensor) -> Tensor:
    """The direct form: mu and J (D, k) per particle, Woodbury on D-sized residuals."""
    sigma = base.sigma()
    const = base.n_dims * LOG2PI + 2.0 * torch.log(sigma).expand(base.n_dims).sum()
    mu, jac = base.mean_and_jacobian(base.decoder[0](x))
    r = (z[:, None, :] - mu) / sigma
    u = (jac / sigma[:, None]) @ torch.tril(base.position_chol)
    k = u.shape[-1]
    g = torch.eye(k, dtype=u.dtype) + u.transpose(-1, -2) @ u
    chol = torch.linalg.cholesky(g)
    b = u.transpose(-1, -2) @ r[..., None]
    quad = r.square().sum(-1) - (b * torch.cholesky_solve(b, chol)).sum((-1, -2))
    log_det = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * (quad + log_det + const)


def _time(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--traj", type=int, default=1)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    base = StateGaussianBase(4, 1024, position_dim=2, fourier=6, position_noise=True)
    with torch.no_grad():
        base.position_chol.copy_(torch.tensor([[0.05, 0.0], [0.01, 0.04]]))
        base.sigma_raw.normal_(-2.0, 0.5)
    z = torch.randn(args.traj, 1024)
    x = torch.randn(args.traj, args.particles, 4)
    with torch.no_grad():
        err = (base.log_prob(z, x) - direct_log_prob(base, z, x)).abs().max().item()
        fast = slow = float("inf")
        for _ in range(2):  # alternate, so neither gets a warmer cache
            slow = min(slow, _time(lambda: direct_log_prob(base, z, x), args.repeats))
            fast = min(fast, _time(lambda: base.log_prob(z, x), args.repeats))
    n = args.traj * args.particles
    print(
        f"{n} particles, {args.threads} thread(s): direct {slow * 1e3:.2f} ms, hidden-space "
        f"{fast * 1e3:.2f} ms, speed-up {slow / fast:.2f}x; max |difference| {err:.2e} nats"
    )


if __name__ == "__main__":
    main()
