"""Speed of the errors-in-variables base's log-density: the hidden-space form against the direct.

Prints numbers; not a test (tests/test_flow.py checks both against the dense Gaussian). The base
is NFPF's `position_noise` base at the standard preset's size (D = 1024 outputs, mu_phi
2 -> Fourier(6) -> 128 -> 256 -> D), evaluated for N trajectories x M particles as the filter
does once per step. The direct form builds the D-sized mean and its Jacobian for every particle
(three D-sized outputs: the value and two forward-mode tangents) and reduces them; the
hidden-space form (the one in
`StateGaussianBase.log_prob`) takes every quadratic form in the 256-d hidden layer. Both run in
the same process, alternating, best of `--repeats`. A third form, `multiplied_log_prob`, is the
hidden-space form before the session of 2026-12-22: the k tangents along the axes, multiplied
by S^1/2 afterwards (a (H, k) x (k, k) product and a transposed copy per particle), and SiLU's
derivative in five elementwise passes, where the model now seeds the tangents with S^1/2's
columns and takes the derivative in one (`silu_backward`).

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

__all__ = ["main", "direct_log_prob", "multiplied_log_prob"]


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


def _axes_hidden_and_jacobian(base: StateGaussianBase, p: Tensor) -> tuple[Tensor, Tensor]:
    """`hidden_and_jacobian` before 2026-12-22: tangents along the axes, SiLU's derivative in
    five passes."""
    k = p.shape[-1]
    v, tan = p, torch.eye(k, dtype=p.dtype).expand(*p.shape[:-1], k, k)
    for layer in list(base.decoder.children())[1:-1]:
        if isinstance(layer, torch.nn.Linear):
            v, tan = layer(v), tan @ layer.weight.T
        elif isinstance(layer, torch.nn.SiLU):
            sig = torch.sigmoid(v)
            tan = tan * (sig * (1 + v * (1 - sig)))[..., None, :]
            v = v * sig
        else:  # the Fourier features
            arg = (v[..., :, None] * layer.freqs).flatten(-2)
            d_arg = (tan[..., :, :, None] * layer.freqs).flatten(-2)
            tan = torch.cat(
                [tan, torch.cos(arg)[..., None, :] * d_arg, -torch.sin(arg)[..., None, :] * d_arg],
                -1,
            )
            v = layer(v)
    return v, tan.transpose(-1, -2)


def multiplied_log_prob(base: StateGaussianBase, z: Tensor, x: Tensor) -> Tensor:
    """The hidden-space form before 2026-12-22: the Jacobian along the axes, times S^1/2
    afterwards."""
    sigma = base.sigma()
    const = base.n_dims * LOG2PI + 2.0 * torch.log(sigma).expand(base.n_dims).sum()
    last = base.decoder[-1]
    hidden, dh = _axes_hidden_and_jacobian(base, base.decoder[0](x))
    n, m, width = hidden.shape
    k = dh.shape[-1]
    W, inv_var, L, eps = base._hidden_metric(last.weight, sigma)
    centred = z.double() - last.bias.double()
    c = (centred * inv_var) @ W
    best = torch.cholesky_solve(c.T, L).T
    r_best = (centred.square() * inv_var).sum(-1) - (c * best).sum(-1)
    L32 = L.to(hidden.dtype)
    v = ((hidden - best[:, None].to(hidden.dtype)).reshape(-1, width) @ L32).reshape(n, m, width)
    dl = dh @ torch.tril(base.position_chol)
    a = (dl.transpose(-1, -2).reshape(-1, width) @ L32).reshape(n, m, k, width)
    r2 = r_best[:, None].to(hidden.dtype) + v.square().sum(-1) - eps * hidden.square().sum(-1)
    ur = -(a @ v[..., None])
    g = torch.eye(k, dtype=a.dtype) + a @ a.transpose(-1, -2)
    chol = torch.linalg.cholesky(g)
    quad = r2 - (ur * torch.cholesky_solve(ur, chol)).sum((-1, -2))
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
        err_mult = (base.log_prob(z, x) - multiplied_log_prob(base, z, x)).abs().max().item()
        fast = slow = mult = float("inf")
        for _ in range(2):  # alternate, so none gets a warmer cache
            slow = min(slow, _time(lambda: direct_log_prob(base, z, x), args.repeats))
            mult = min(mult, _time(lambda: multiplied_log_prob(base, z, x), args.repeats))
            fast = min(fast, _time(lambda: base.log_prob(z, x), args.repeats))
    n = args.traj * args.particles
    print(
        f"{n} particles, {args.threads} thread(s): direct {slow * 1e3:.2f} ms, hidden-space "
        f"{fast * 1e3:.2f} ms, speed-up {slow / fast:.2f}x; max |difference| {err:.2e} nats"
    )
    print(
        f"  before 2026-12-22 (tangents times S^1/2 afterwards) {mult * 1e3:.2f} ms: "
        f"{mult / fast:.2f}x the time of today's; max |difference| {err_mult:.2e} nats"
    )


if __name__ == "__main__":
    main()
