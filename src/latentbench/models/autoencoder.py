"""A small convolutional autoencoder: frame(s) -> latent z (d) -> frame.

With `frames=2` the encoder sees frame t and the difference x_t - x_{t-1} stacked on the
channel axis (the difference carries the motion; giving it explicitly conditions the first layer
better than the raw pair). The first frame of a sequence has no predecessor and gets a zero
difference. H and W must be divisible by 8.

CartPole frames differ from each other in few pixels and by little, so `calibrate_` sets two
fixed affine maps from training frames: the encoder input is centred on the mean input and
divided by each channel's standard deviation (buffers `in_shift`, `in_scale`), and the encoder
output is standardized (buffers `z_shift`, `z_scale`) so latents start with mean 0 and std 1.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from latentbench.errors import UsageError
from latentbench.models.encoders import FrameEncoder

__all__ = ["ConvDecoder", "FrameAutoencoder", "stack_frames"]


def stack_frames(images: Tensor, frames: int, previous: Tensor | None = None) -> Tensor:
    """Encoder inputs for every frame of a sequence.

    Arguments:
        images: (B, K, C, H, W) float frames.
        frames: 1 (frame t alone) or 2 (frame t and x_t - x_{t-1}).
        previous: (B, C, H, W) the frame before images[:, 0], or None (zero difference).

    Returns:
        (B, K, C * frames, H, W).
    """
    if frames == 1:
        return images
    first = images[:, :1] if previous is None else previous[:, None]
    prev = torch.cat([first, images[:, :-1]], 1)
    return torch.cat([images, images - prev], 2)


class ConvDecoder(nn.Module):
    """Mirror of the autoencoder's `FrameEncoder`: (B, d) -> (B, C, H, W) in [0, 1].

    The output is sigmoid(deconv(z) + base), with `base` a learned logit image that
    `FrameAutoencoder.calibrate_` sets to the logit of the mean frame, so training starts from
    the mean image instead of a grey one.
    """

    def __init__(
        self,
        out_channels: int,
        height: int,
        width: int,
        latent_dim: int,
        width_mult: int = 16,
        hidden: int = 128,
    ) -> None:
        super().__init__()
        c = width_mult
        self.shape = (4 * c, height // 8, width // 8)
        self.head = nn.Sequential(
            nn.Linear(latent_dim, hidden),
            nn.ELU(),
            nn.Linear(hidden, 4 * c * (height // 8) * (width // 8)),
            nn.ELU(),
        )
        self.deconv = nn.Sequential(
            nn.ConvTranspose2d(4 * c, 2 * c, 4, 2, 1),
            nn.ELU(),
            nn.ConvTranspose2d(2 * c, c, 4, 2, 1),
            nn.ELU(),
            nn.ConvTranspose2d(c, out_channels, 4, 2, 1),
        )
        self.base = nn.Parameter(torch.zeros(out_channels, height, width))

    def forward(self, z: Tensor) -> Tensor:
        """(B, d) -> (B, C, H, W)."""
        return torch.sigmoid(self.deconv(self.head(z).view(-1, *self.shape)) + self.base)


class FrameAutoencoder(nn.Module):
    """Encoder of frame(s) to z and decoder of z to the current frame.

    Arguments:
        channels: C of one frame.
        height, width: H, W (divisible by 8).
        latent_dim: d.
        frames: 1 or 2 (see `stack_frames`).
        width_mult: first convolution's channels.
    """

    in_shift: Tensor
    in_scale: Tensor
    z_shift: Tensor
    z_scale: Tensor

    def __init__(
        self,
        channels: int,
        height: int,
        width: int,
        latent_dim: int,
        frames: int = 2,
        width_mult: int = 16,
    ) -> None:
        super().__init__()
        if height % 8 or width % 8 or height < 8 or width < 8:
            raise UsageError(
                f"frames must be at least 8 px with H, W divisible by 8, got {height}x{width}"
            )
        if frames not in (1, 2):
            raise UsageError(f"frames must be 1 or 2, got {frames}")
        self.frames = frames
        c = width_mult
        self.encoder = FrameEncoder(
            (channels * frames, height, width),
            latent_dim,
            conv=(c, 2 * c, 4 * c),
            kernel=4,
            hidden=(128,),
            activation="elu",
        )
        self.decoder = ConvDecoder(channels, height, width, latent_dim, width_mult)
        self.register_buffer("in_shift", torch.zeros(channels * frames, height, width))
        self.register_buffer("in_scale", torch.ones(channels * frames, 1, 1))
        self.register_buffer("z_shift", torch.zeros(latent_dim))
        self.register_buffer("z_scale", torch.ones(latent_dim))

    def encode(self, images: Tensor, previous: Tensor | None = None) -> Tensor:
        """Latents of every frame of a sequence.

        Arguments:
            images: (B, K, C, H, W) float frames in [0, 1].
            previous: (B, C, H, W) frame before the sequence, or None.

        Returns:
            (B, K, d).
        """
        x = (stack_frames(images, self.frames, previous) - self.in_shift) / self.in_scale
        b, k = x.shape[:2]
        raw = self.encoder(x.flatten(0, 1)).view(b, k, -1)
        return (raw - self.z_shift) / self.z_scale

    @torch.no_grad()
    def calibrate_(self, images: Tensor, previous: Tensor | None = None) -> None:
        """Set z_shift, z_scale so that encode(images) has per-dimension mean 0, std 1, and the
        decoder's base to the logit of the mean frame.

        Arguments:
            images: (B, K, C, H, W) float frames; previous: (B, C, H, W) or None.
        """
        mean = images.mean((0, 1)).clamp(0.01, 0.99)
        self.decoder.base.copy_(torch.log(mean / (1 - mean)))
        x = stack_frames(images, self.frames, previous).flatten(0, 1)
        self.in_shift.copy_(x.mean(0))
        self.in_scale.copy_(
            (x - x.mean(0)).pow(2).mean((0, 2, 3)).sqrt().clamp(min=1e-6)[:, None, None]
        )
        z = self.encode(images, previous).flatten(0, 1)
        self.z_shift += self.z_scale * z.mean(0)
        self.z_scale *= z.std(0).clamp(min=1e-8)

    def decode(self, z: Tensor) -> Tensor:
        """(..., d) -> (..., C, H, W) frames in [0, 1]."""
        lead = z.shape[:-1]
        out = self.decoder(z.reshape(-1, z.shape[-1]))
        return out.view(*lead, *out.shape[1:])
