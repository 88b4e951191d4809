"""Uniform dequantization of 8-bit images: the continuous density every image likelihood
(NFPF's flow, the LGSSM's Gaussian) is evaluated on, so that bits/dim compare across methods."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["dequantize"]


def dequantize(images: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Uniform dequantization: uint8 (...) -> float32 (pixel + U[0, 1)) / 256 in [0, 1)."""
    noise = torch.rand(images.shape, generator=generator, device=images.device)
    return (images.float() + noise) / 256.0
