"""Linear algebra shared by the PCA and LGSSM references: streamed column means and a
randomized PCA of feature rows served in chunks, and open-loop rolls of linear dynamics."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import torch
from torch import Tensor

from latentbench.filtering import roll_each_start

__all__ = ["chunks", "column_mean", "randomized_pca", "roll_linear"]

CHUNK = 2048  #: rows served at a time
_OVERSAMPLE = 10
_POWER_ITERS = 6


def chunks(n: int) -> Iterator[slice]:
    """Slices of `CHUNK` rows covering range(n)."""
    for a in range(0, n, CHUNK):
        yield slice(a, min(a + CHUNK, n))


def column_mean(rows: Callable[[slice], Tensor], n: int) -> Tensor:
    """(D,) float32 mean of n rows served in chunks by rows(s) -> (len(s), D)."""
    total = sum(rows(s).sum(0, dtype=torch.float64) for s in chunks(n))
    return (torch.as_tensor(total) / n).float()


def randomized_pca(
    rows: Callable[[slice], Tensor], n: int, k: int, *, generator: torch.Generator
) -> tuple[Tensor, Tensor, float]:
    """Top-k principal directions of n centred feature rows served in chunks.

    Arguments:
        rows: rows(s) returns the (len(s), D) float32 centred features of rows s (any device).
        n: number of rows.
        k: components wanted, k <= min(n, D).
        generator: CPU torch.Generator for the random test matrix.

    Returns:
        directions V (D, k) with orthonormal columns in decreasing variance order, the
        variance along each direction (k,), and the total variance (a float), both over n.
    """
    first = rows(slice(0, 1))
    dim, device = first.shape[1], first.device
    q = min(k + _OVERSAMPLE, n, dim)

    def times(m: Tensor) -> Tensor:  # X (n, D) @ m (D, q) -> (n, q)
        return torch.cat([rows(s) @ m for s in chunks(n)])

    def times_t(m: Tensor) -> Tensor:  # X^T (D, n) @ m (n, q) -> (D, q)
        return sum(rows(s).T @ m[s] for s in chunks(n))  # type: ignore[return-value]

    omega = torch.randn(dim, q, generator=generator).to(device)
    basis = torch.linalg.qr(times(omega)).Q
    for _ in range(_POWER_ITERS):
        basis = torch.linalg.qr(times(torch.linalg.qr(times_t(basis)).Q)).Q
    small = times_t(basis).T  # (q, D) = basis^T X
    _, sing, vh = torch.linalg.svd(small.double(), full_matrices=False)
    total = sum(float(rows(s).double().pow(2).sum()) for s in chunks(n)) / n
    return vh[:k].T.float(), (sing[:k] ** 2 / n).float(), total


def roll_linear(z: Tensor, u: Tensor, a: Tensor, b: Tensor, c: Tensor, k: int) -> Tensor:
    """Open-loop k-step prediction with z' = A z + B u + c from every start t.

    Arguments:
        z: (N, T, d) start latents; u: (N, T, 1) controls; a (d, d), b (d, 1), c (d,).
        k: steps, 0 <= k <= T.

    Returns:
        (N, T - k, d): entry t is z_t rolled with u_t .. u_{t+k-1}.
    """
    return roll_each_start(z, u, k, lambda s, uj: s @ a.T + uj @ b.T + c)
