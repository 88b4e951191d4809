"""The spatial broadcast decoder (Watters, Matthey, Burgess & Lerchner 2019): code -> frame.

The code is tiled over the H x W grid, two coordinate channels (x and y in [-1, 1]) are
appended, and `layers` 3x3 convolutions of `channels` channels with ELU (padding 1, so the grid
keeps its size) are followed by a 1x1 convolution to the frame's C channels. The output is
unbounded (a method decodes to standardized pixels, or applies its own squashing).

A conv decoder that upsamples a dense layer must learn where things are from scratch; here every
pixel sees its own coordinates and the code, so an object's position is one linear map of the
code away from the coordinates. That is why a 2-d code of a broadcast autoencoder holds the cart
position and the pole angle of CartPole where a mirrored conv decoder's does not (docs/ae_kf.md
and docs/sindy_ae.md, "Before"). Used by `ae-kf`; meant for NFPF's base mean and SINDy-AE's
decoder as well.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from latentbench.errors import UsageError

__all__ = ["SpatialBroadcastDecoder"]


class SpatialBroadcastDecoder(nn.Module):
    """(..., code_dim) codes to (..., C, H, W) frames.

    Arguments:
        code_dim: size of the code.
        image_shape: (C, H, W) of one frame.
        channels: channels of every hidden convolution.
        layers: number of hidden 3x3 convolutions (ELU after each).
    """

    coords: Tensor

    def __init__(
        self,
        code_dim: int,
        image_shape: tuple[int, int, int],
        channels: int = 32,
        layers: int = 4,
    ) -> None:
        super().__init__()
        if code_dim < 1 or channels < 1 or layers < 1:
            raise UsageError(
                f"broadcast decoder: code_dim, channels and layers must be positive, got "
                f"{code_dim}, {channels}, {layers}"
            )
        c, h, w = (int(s) for s in image_shape)
        self.code_dim, self.image_shape = code_dim, (c, h, w)
        ys = torch.linspace(-1.0, 1.0, h)[:, None].expand(h, w)
        xs = torch.linspace(-1.0, 1.0, w)[None, :].expand(h, w)
        self.register_buffer("coords", torch.stack([xs, ys]), persistent=False)
        convs: list[nn.Module] = []
        width = code_dim + 2
        for _ in range(layers):
            convs += [nn.Conv2d(width, channels, 3, padding=1), nn.ELU()]
            width = channels
        convs.append(nn.Conv2d(width, c, 1))
        self.net = nn.Sequential(*convs)

    def forward(self, code: Tensor) -> Tensor:
        """(..., code_dim) -> (..., C, H, W)."""
        if code.shape[-1] != self.code_dim:
            raise UsageError(f"codes must be (..., {self.code_dim}), got {tuple(code.shape)}")
        lead = code.shape[:-1]
        flat = code.reshape(-1, self.code_dim)
        _, h, w = self.image_shape
        tiled = flat[:, :, None, None].expand(-1, -1, h, w)
        grid = self.coords.to(flat.dtype).expand(flat.shape[0], -1, -1, -1)
        # channels-last input: oneDNN's convolutions run ~1.2x faster on it on the CPU
        x = torch.cat([tiled, grid], 1).contiguous(memory_format=torch.channels_last)
        out = self.net(x)
        return out.reshape(*lead, *out.shape[1:])
