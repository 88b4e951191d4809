"""Tests of latentbench.linalg: the randomized PCA against an exact SVD."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from latentbench.linalg import column_mean, randomized_pca


def test_randomized_pca_matches_exact_svd() -> None:
    gen = torch.Generator().manual_seed(0)
    u, _ = torch.linalg.qr(torch.randn(3000, 40, generator=gen))
    v, _ = torch.linalg.qr(torch.randn(200, 40, generator=gen))
    x = (u * torch.logspace(1, -2, 40)) @ v.T + 0.3
    mean = column_mean(lambda s: x[s], 3000)
    np.testing.assert_allclose(mean.numpy(), x.mean(0).numpy(), atol=1e-6)
    xc = x - mean
    basis, var, total = randomized_pca(lambda s: xc[s], 3000, 8, generator=gen)
    _, sing, vh = torch.linalg.svd(xc.double(), full_matrices=False)
    overlap = (basis.double().T @ vh[:8].T).abs()
    np.testing.assert_allclose(overlap.numpy(), np.eye(8), atol=1e-4)
    np.testing.assert_allclose(var.numpy(), (sing[:8] ** 2 / 3000).numpy(), rtol=1e-4)
    assert total == pytest.approx(float((sing**2).sum()) / 3000, rel=1e-6)
