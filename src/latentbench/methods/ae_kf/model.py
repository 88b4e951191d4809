"""The ae-kf model: a frame encoder to a code a_t, a spatial broadcast decoder of the code, and
the linear-Gaussian state-space model of the codes (its parameters are float64 buffers, so they
travel in the checkpoint's tensors with the weights).

Pixels are standardized by fixed per-pixel statistics of the train frames, (x - mean) /
(std + PIXEL_EPS) (buffers `pix_mean`, `pix_scale`): CartPole's pole changes few pixels, and
standardizing makes those pixels count in the MSE as much as the cart. The codes are
standardized after training (buffers `code_shift`, `code_scale`, folded into `encode` and
undone in `decode`), so the state-space model sees codes of mean 0 and variance 1.

The filter starts a trajectory from the latent's spread over the train frames (buffers
`start_mean`, `start_cov`, `set_segment_start`), not from EM's (mu0, P0): those describe episode
starts, where CartPole is near rest, and the harness cuts test segments from anywhere in an
episode (docs/ae_kf.md, "Filter").
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from latentbench.datatypes import SplitData
from latentbench.errors import UsageError
from latentbench.kalman import LGSSMParams
from latentbench.methods.ae_kf.config import AEKFConfig
from latentbench.methods.ae_kf.ssm import window_prior
from latentbench.models.broadcast import SpatialBroadcastDecoder
from latentbench.models.encoders import FrameEncoder, stack_frames

__all__ = ["AEKF", "SSM_FIELDS", "encode_split"]

#: the LGSSMParams fields stored as buffers `ssm_<name>`
SSM_FIELDS = ("A", "B", "Q", "C", "c", "R_diag", "mu0", "P0", "drift")
#: the filter's start (buffers written after the model of the codes; zeros in older checkpoints)
START_FIELDS = ("start_mean", "start_cov")
_CHUNK = 512  # frames encoded at a time outside training


class AEKF(nn.Module):
    """Encoder, broadcast decoder and the state-space model of the codes.

    Arguments:
        cfg: the config.
        image_shape: (C, H, W) of one frame (H, W at least 8).
    """

    pix_mean: Tensor
    pix_scale: Tensor
    code_shift: Tensor
    code_scale: Tensor
    ssm_R_diag: Tensor

    def __init__(self, cfg: AEKFConfig, image_shape: tuple[int, int, int]) -> None:
        super().__init__()
        c, h, w = (int(s) for s in image_shape)
        if h < 8 or w < 8:
            raise UsageError(f"{cfg.method}: frames must be at least 8x8 px, got {h}x{w}")
        self.cfg, self.image_shape = cfg, (c, h, w)
        k = cfg.enc_width
        self.encoder = FrameEncoder(
            (c * cfg.frames, h, w),
            cfg.code_dim,
            conv=(k, k, 2 * k),
            kernel=4,
            hidden=(128,),
            activation="elu",
        )
        self.decoder = SpatialBroadcastDecoder(
            cfg.code_dim, (c, h, w), cfg.dec_channels, cfg.dec_layers
        )
        self.register_buffer("pix_mean", torch.zeros(c, h, w))
        self.register_buffer("pix_scale", torch.ones(c, h, w))
        self.register_buffer("code_shift", torch.zeros(cfg.code_dim))
        self.register_buffer("code_scale", torch.ones(cfg.code_dim))
        p, d = cfg.code_dim, 2 * cfg.code_dim
        shapes = {"A": (d, d), "B": (d, 1), "Q": (d, d), "C": (p, d), "c": (p,)}
        shapes.update({"R_diag": (p,), "mu0": (d,), "P0": (d, d), "drift": (d,)})
        for name in SSM_FIELDS:
            self.register_buffer(f"ssm_{name}", torch.zeros(shapes[name], dtype=torch.float64))
        self.register_buffer("start_mean", torch.zeros(d, dtype=torch.float64))
        self.register_buffer("start_cov", torch.zeros(d, d, dtype=torch.float64))

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
        """A checkpoint written before the filter's start existed loads with it unset (zeros:
        `filter_lgssm` is then EM's model, as that checkpoint was filtered)."""
        for name in START_FIELDS:
            state_dict.setdefault(prefix + name, torch.zeros_like(getattr(self, name)))
        super()._load_from_state_dict(state_dict, prefix, *args)

    @property
    def latent_dim(self) -> int:
        """d = 2 * code_dim: the code and its velocity."""
        return 2 * self.cfg.code_dim

    def standardize(self, images: Tensor) -> Tensor:
        """(..., C, H, W) float frames in [0, 1] -> standardized pixels."""
        return (images - self.pix_mean) / self.pix_scale

    def encode(self, images: Tensor, previous: Tensor | None = None) -> Tensor:
        """Codes of every frame of a sequence.

        Arguments:
            images: (B, K, C, H, W) float frames in [0, 1].
            previous: (B, C, H, W) the frame before images[:, 0], or None (frames=2: zero
                difference for the first frame).

        Returns:
            (B, K, code_dim) standardized codes.
        """
        x = self.standardize(images)
        prev = None if previous is None else self.standardize(previous)
        inp = stack_frames(x, self.cfg.frames, prev)
        b, k = inp.shape[:2]
        raw = self.raw_codes(inp.flatten(0, 1)).view(b, k, -1)
        return (raw - self.code_shift) / self.code_scale

    def raw_codes(self, inp: Tensor) -> Tensor:
        """(N, C * frames, H, W) standardized encoder inputs -> (N, code_dim) unstandardized
        codes. With `mirror` the encoder e also reads the left-right mirror image m(inp), and
        the codes are (e(inp) - e(m(inp))) / 2 on the first min(2, code_dim) coordinates (x and
        the pole's side) and (e(inp) + e(m(inp))) / 2 on the rest, so mirroring a frame flips
        the sign of exactly those (`AutoencoderTrainer.initialize` makes the pixel statistics
        mirror-symmetric)."""
        if not self.cfg.mirror:
            return self.encoder(inp)
        raw, mirrored = self.encoder(torch.cat([inp, inp.flip(-1)])).chunk(2)
        n = min(2, self.cfg.code_dim)
        return torch.cat([raw[:, :n] - mirrored[:, :n], raw[:, n:] + mirrored[:, n:]], 1) / 2

    def decode(self, codes: Tensor) -> Tensor:
        """(..., code_dim) standardized codes -> (..., C, H, W) standardized pixels."""
        return self.decoder(codes * self.code_scale + self.code_shift)

    @torch.no_grad()
    def standardize_codes_(self, mean: Tensor, std: Tensor) -> None:
        """Fold an affine map into `encode` (and its inverse into `decode`) so that codes of the
        current mean `mean` and std `std` become mean 0, std 1."""
        self.code_shift += self.code_scale * mean.to(self.code_shift)
        self.code_scale *= std.to(self.code_scale).clamp(min=1e-8)

    def lgssm(self) -> LGSSMParams:
        """The state-space model of the codes (numpy float64; zeros before it is fitted)."""
        arrays = {n: getattr(self, f"ssm_{n}").detach().cpu().numpy().copy() for n in SSM_FIELDS}
        return LGSSMParams(**arrays)

    @torch.no_grad()
    def set_lgssm(self, params: LGSSMParams) -> None:
        """Store `params` in the buffers (shapes must match this model's)."""
        params.validate()
        for name in SSM_FIELDS:
            value = getattr(params, name) if name != "drift" else params.drift_or_zero()
            buf = getattr(self, f"ssm_{name}")
            buf.copy_(torch.from_numpy(np.asarray(value, dtype=np.float64)).reshape(buf.shape))

    def filter_lgssm(self) -> LGSSMParams:
        """The model the filter runs: `lgssm()` started from (`start_mean`, `start_cov`) where
        `set_segment_start` has set them, else from EM's (mu0, P0)."""
        params = self.lgssm()
        cov = self.start_cov.detach().cpu().numpy().copy()
        if not (np.diag(cov) > 0).all():
            return params
        return replace(params, mu0=self.start_mean.detach().cpu().numpy().copy(), P0=cov)

    @torch.no_grad()
    def set_segment_start(self, train: SplitData, device: Any = "cpu") -> None:
        """Set the filter's start to the mean and covariance of the latent filtered (from EM's
        start) over every train frame (`ssm.window_prior`): a segment may begin anywhere in an
        episode. Uses the train split's images, controls and observed masks only."""
        codes = encode_split(self, train, device)
        episodes = [train.episode(i) for i in range(train.n_episodes)]
        controls = [ep.controls[0].double().numpy() for ep in episodes]
        observed = None
        if train.observed is not None:
            observed = [ep.observed[0].numpy() for ep in episodes]  # type: ignore[index]
        mean, cov = window_prior(self.lgssm(), codes, controls, observed)
        self.start_mean.copy_(torch.from_numpy(mean))
        self.start_cov.copy_(torch.from_numpy(0.5 * (cov + cov.T)))

    @property
    def ssm_fitted(self) -> bool:
        """Whether the state-space model has been fitted (R_diag is positive once it has)."""
        return bool((self.ssm_R_diag > 0).all())


@torch.no_grad()
def encode_split(model: AEKF, split: SplitData, device: Any = "cpu") -> list[np.ndarray]:
    """Codes of every episode of a split: a list of (T_e, code_dim) float64 arrays."""
    out = []
    for i in range(split.n_episodes):
        x = split.episode(i).float_images(device)[0]  # (T, C, H, W)
        parts, prev = [], None
        for a in range(0, x.shape[0], _CHUNK):
            chunk = x[a : a + _CHUNK]
            parts.append(model.encode(chunk[None], prev)[0])
            prev = chunk[-1][None]
        out.append(torch.cat(parts).double().cpu().numpy())
    return out
