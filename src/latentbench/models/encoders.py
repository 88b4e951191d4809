"""The one frame encoder: optional stride-2 convolutions, then an MLP, (B, C, H, W) -> (B, E).

Every learned method's image encoder is this module with its own settings:

- SINDy-AE's autoencoder: `conv=(16, 32, 64), kernel=4, hidden=(128,), activation="elu"`;
- CNFPF's proposal embedding: `conv=(16, 32, 32), kernel=3, activation="silu",
  out_activation=True`;
- NFPF's training proposal: no convolution, `hidden=(256,), activation="silu",
  out_activation=True` (an MLP on the flattened frame).

Layers are created in the order they run, so a seeded construction gives the same weights for
the same settings.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["FrameEncoder", "stack_frames"]

_ACTIVATIONS: dict[str, type[nn.Module]] = {"elu": nn.ELU, "silu": nn.SiLU}


class FrameEncoder(nn.Module):
    """Convolutions of stride 2 (padding 1), flatten, then linear layers.

    Arguments:
        in_shape: (C, H, W) of the input (C counts every stacked channel).
        out_dim: E, the size of the output.
        conv: output channels of each stride-2 convolution (empty: no convolution).
        kernel: kernel size of the convolutions (3 or 4).
        hidden: widths of the hidden linear layers.
        activation: "elu" or "silu", after every layer but the last.
        out_activation: also apply the activation to the output.
    """

    def __init__(
        self,
        in_shape: tuple[int, int, int],
        out_dim: int,
        *,
        conv: tuple[int, ...] = (),
        kernel: int = 4,
        hidden: tuple[int, ...] = (),
        activation: str = "elu",
        out_activation: bool = False,
    ) -> None:
        super().__init__()
        act = _ACTIVATIONS[activation]
        layers: list[nn.Module] = []
        channels = in_shape[0]
        for ch in conv:
            layers += [nn.Conv2d(channels, ch, kernel, 2, 1), act()]
            channels = ch
        layers.append(nn.Flatten())
        with torch.no_grad():
            width = int(nn.Sequential(*layers)(torch.zeros(1, *in_shape)).shape[1])
        for h in hidden:
            layers += [nn.Linear(width, h), act()]
            width = h
        layers.append(nn.Linear(width, out_dim))
        if out_activation:
            layers.append(act())
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        """(B, C, H, W) -> (B, E)."""
        return self.net(x)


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
