"""The autoencoder stage that ae-kf, SINDy-AE and NFPF's staged start all begin with: a
`Trainer` for the shared loop (`latentbench.training.fit`), in two parts.

1. The autoencoder: each step takes `batch` train frames (with their predecessors when
   `frames=2`) in a random order, encodes each to a code a_t and decodes it with the spatial
   broadcast decoder; the loss is the mean squared error on standardized pixels. With
   `nested_dropout` (the default) each frame's code is first cut after its first k entries,
   k uniform in 1..code_dim (Rippel et al. 2014), so that the first entry alone draws the frame
   as well as it can.
2. `finish`: the codes of every train episode are standardized and a state-space model of them
   is fitted (`fit_code_model`, the method's own: ae-kf's dense linear-Gaussian one,
   `latentbench.methods.ae_kf.ssm`, or SINDy-AE's sparse one).

Optionally (`finetune_epochs` > 0) the last epochs train the autoencoder jointly: the model of
the codes is fitted as in `finish` when they begin and then held fixed, and each step adds to
the reconstruction error of its random frames `W_KF` times the negative Kalman log-likelihood
per code value (`code_nll`) of batch // window random windows of `window` frames (encoded only)
and `W_NORM` times a penalty keeping the batch's codes standardized (else shrinking them would
raise their likelihood); with `relative_recon` (the default) the reconstruction error is
divided by the val frames' when the joint epochs begin. Windows are drawn besides the frames,
not instead of them: batches of a few windows of correlated frames made the reconstruction 3
times worse on the dot system. `finish` refits the model of the codes afterwards.

Missing frames (the dropout task, `SplitData.observed`) are never trained on: the batches, the
pixel statistics, the code standardization and the validation use the observed frames only;
the model of the codes skips a missing frame's code (no update, no likelihood), in EM and in
the joint epochs' windows alike.

See docs/ae_kf.md.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from latentbench import kalman
from latentbench.checkpoint import Checkpoint, config_from_dict
from latentbench.datatypes import Observations, SplitData
from latentbench.errors import UsageError
from latentbench.methods.ae_kf.config import AEKFConfig
from latentbench.methods.ae_kf.model import AEKF, encode_split
from latentbench.methods.ae_kf.ssm import KFTerms, code_nll, window_prior
from latentbench.metrics import fit_probe, r2_per_dim
from latentbench.training import Generators, Trainer, cosine_factor, seeded

__all__ = ["AutoencoderTrainer"]

_VAL_FRAMES = 1024  # val frames of the per-epoch reconstruction error
_LR_FLOOR = 0.02  # the cosine schedule ends at this fraction of lr
PIXEL_EPS = 0.05  #: pixels are standardized by (x - mean) / (std + PIXEL_EPS)
#: joint fine-tuning's weights of the codes' Kalman NLL and of the code mean/variance penalty
W_KF, W_NORM = 0.3, 0.1


def _frames(split: SplitData, idx: Tensor, prev: Tensor, frames: int) -> Observations:
    """Frames idx (B,) as Observations (B, frames, ...): [predecessor, frame] or [frame]."""
    cols = idx[:, None] if frames == 1 else torch.stack([prev[idx], idx], 1)
    return Observations(
        images=split.images[cols], controls=torch.zeros(cols.shape + (1,), dtype=torch.float32)
    )


def _window_starts(split: SplitData, window: int) -> Tensor:
    """First frames of every window of `window` frames that has a predecessor in its episode
    (missing frames inside a window are masked in its likelihood, `code_nll`)."""
    out = [
        torch.arange(a + 1, a + n - window + 1)
        for a, n in zip(split.starts.tolist(), split.lengths.tolist(), strict=True)
        if n > window
    ]
    return torch.cat(out) if out else torch.zeros(0, dtype=torch.long)


def _recon_loss(
    model: AEKF, images: Tensor, white: Tensor | None = None, keep: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """MSE on standardized pixels of the last frame of each (B, frames, C, H, W) float batch
    (plus, with `white` (D, k), the mean square of the residual's k half-whitened principal
    components: `whitening_basis`), and the codes (B, code_dim). `keep` (B, code_dim) 0/1
    masks the codes the decoder sees (nested dropout); the codes returned are unmasked."""
    cur = images[:, -1:]
    prev = images[:, 0] if images.shape[1] == 2 else None
    code = model.encode(cur, prev)
    seen = code if keep is None else code * keep[:, None].to(code)
    res = model.decode(seen) - model.standardize(cur)
    loss = res.pow(2).mean()
    if white is not None:
        loss = loss + (res.reshape(len(res), -1) @ white).pow(2).mean()
    return loss, code[:, 0]


def _nested_mask(n: int, code_dim: int, generator: torch.Generator) -> Tensor:
    """(n, code_dim) 0/1: row i keeps its first k_i code numbers, k_i uniform in 1..code_dim."""
    k = torch.randint(1, code_dim + 1, (n, 1), generator=generator)
    return (torch.arange(code_dim)[None] < k).float()


@torch.no_grad()
def whitening_basis(model: AEKF, split: SplitData, k: int) -> Tensor:
    """(D, k) the top-k principal directions v_i of (at most 8192, evenly spaced) observed
    standardized frames of `split`, each divided by the square root of the frames' standard
    deviation s_i along it: the residual's component along v_i weighs 1 / s_i in the loss
    (half whitening; full whitening, 1 / s_i^2, collapsed to the mean frame on the full view:
    docs/ae_kf.md, "The full view"), so the directions of little variance, where the pole's
    angle is, count more than in the pixel MSE and the largest ones less."""
    seen = split.observed_frames()
    idx = seen[:: max(1, math.ceil(len(seen) / 8192))]
    dev = model.pix_mean.device
    x = model.standardize(split.images[idx].to(dev).float().div(255.0)).reshape(len(idx), -1)
    x = (x - x.mean(0)).double()
    _, s, vt = torch.linalg.svd(x, full_matrices=False)
    std = (s[:k] / math.sqrt(len(idx))).clamp(min=1e-6)
    return (vt[:k].T / std.sqrt()).float()  # half whitening: component i weighs 1 / std_i


class AutoencoderTrainer(Trainer):
    """The autoencoder stage's part of the shared training loop; a subclass sets `kind` and
    `fit_code_model` (the state-space model of the codes).

    Arguments:
        train, val: splits (true states, if present, are never used). cfg: settings.
        device: torch device.
    """

    model_class: type[AEKF] = AEKF  #: what `build` makes (a subclass's model may add buffers)
    config_type: type[AEKFConfig] = AEKFConfig  #: the settings a checkpoint's config holds
    shared_generator = True  # one CPU stream: pixel statistics and batch order
    # ELU's exp of large negative pre-activations underflows to denormal floats; without
    # flush-to-zero an epoch on the standard preset slowed from 90 s to 260 s as training went on
    flush_denormal = True

    def __init__(self, train: SplitData, val: SplitData, cfg: AEKFConfig, device: str) -> None:
        cfg.validate()
        n_seen = len(train.observed_frames())  # the frames it trains on
        if n_seen < cfg.batch:
            raise UsageError(
                f"{cfg.method}: the train split has {n_seen} observed frames, fewer than --batch "
                f"{cfg.batch}"
            )
        self.train, self.val = train.without_states(), val.without_states()
        # diagnostic only (never a training signal): the val frames' true positions
        self._val_states = val.states
        self.config, self.device = cfg, torch.device(device)
        self.noise_seed = self.data_seed = cfg.seed
        self.image_shape = tuple(int(s) for s in train.images.shape[1:])
        self._prev = self.train.predecessors()
        self._seen = self.train.observed_frames()
        self.em_history: list[float] = []
        self.joint = False
        self._kf: KFTerms | None = None
        self._white: Tensor | None = None  # the whitening basis (config.whiten), made once
        # config.relative_recon: the val reconstruction error when the joint epochs begin
        self._recon_scale: float | None = None
        self.model: AEKF
        self._starts = _window_starts(self.train, cfg.window)
        if cfg.whiten > min(n_seen, math.prod(self.image_shape)):
            raise UsageError(
                f"{cfg.method}: --whiten {cfg.whiten} exceeds the train frames' principal "
                f"directions ({min(n_seen, math.prod(self.image_shape))})"
            )
        if cfg.finetune_epochs and len(self._starts) == 0:
            raise UsageError(
                f"{cfg.method}: the train split has no episode of {cfg.window + 1} frames "
                "(--window)"
            )

    @classmethod
    def model_from_checkpoint(cls, ckpt: Checkpoint, source: Path) -> AEKF:
        """An untrained model of the checkpoint's config (`model_class` of this trainer)."""
        cfg = config_from_dict(cls.config_type, ckpt.config["method"], source=source)
        shape = tuple(int(s) for s in ckpt.config["image_shape"])
        return cls.model_class(cfg, shape)  # type: ignore[arg-type]

    @classmethod
    def check_trained(cls, model: Any, ckpt: Checkpoint, source: Path) -> None:
        """UsageError unless the checkpoint holds a fitted model of the codes."""
        if not model.ssm_fitted:
            raise UsageError(f"{source}: checkpoint has no fitted model of the codes")

    def build(self, checkpoint: Checkpoint | None) -> None:
        with seeded(self.config.seed):
            self.model = self.model_class(self.config, self.image_shape).to(self.device)  # type: ignore[arg-type]
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.config.lr)

    def initialize(self, gens: Generators) -> None:
        """Per-pixel mean and std of (at most 8192) observed train frames (with `mirror`, of
        them and their mirror images, so that standardizing commutes with the mirror)."""
        idx = self._seen[torch.randperm(len(self._seen), generator=gens.data)[:8192]]
        x = self.train.images[idx].float().div(255.0)
        if self.config.mirror:  # the statistics of the frames and their mirror images
            x = torch.cat([x, x.flip(-1)])
        mean, std = x.mean(0), x.std(0)
        if self.config.mirror:  # symmetric to the last bit (a + b is b + a; sums over x are not)
            mean, std = (mean + mean.flip(-1)) / 2, (std + std.flip(-1)) / 2
        self.model.pix_mean.copy_(mean)
        self.model.pix_scale.copy_(std + PIXEL_EPS)

    def steps_per_epoch(self) -> int:
        return math.ceil(len(self._seen) / self.config.batch)

    def lr_factor(self, progress: float) -> float:
        return cosine_factor(progress, _LR_FLOOR)

    def start_epoch(self, epoch: int) -> None:
        """The first joint epoch fits the model of the codes that fine-tuning holds fixed."""
        self.joint = epoch >= self.config.epochs - self.config.finetune_epochs
        if self.joint and self._kf is None:
            codes, controls, observed = self._fit_ssm()
            prior = window_prior(self.model.lgssm(), codes, controls, observed)
            self._kf = KFTerms(self.model.lgssm(), *prior).to(self.device)
            if self.config.relative_recon and self._recon_scale is None:
                frames = self.val.observed_frames()[:_VAL_FRAMES]
                self._recon_scale = self._val_recon(frames)[0] if len(frames) else 1.0
            self.model.train()

    def batches(self, epoch: int, gens: Generators) -> Iterator[Observations]:
        order = self._seen[torch.randperm(len(self._seen), generator=gens.data)]
        for a in range(0, len(order), self.config.batch):
            yield _frames(
                self.train, order[a : a + self.config.batch], self._prev, self.config.frames
            )

    def loss(
        self, batch: Observations, *, epoch: int, frac: float, gens: Generators
    ) -> tuple[Tensor, dict[str, float]]:
        if self.config.whiten and self._white is None:
            self._white = whitening_basis(self.model, self.train, self.config.whiten)
        images = batch.float_images(self.device)
        keep = None  # (drawn only when on: runs with it off keep the stream they had before it)
        if self.config.nested_dropout:
            keep = _nested_mask(len(images), self.config.code_dim, gens.data)
        recon, codes = _recon_loss(self.model, images, self._white, keep)
        if not self.joint:
            return recon, {}
        assert self._kf is not None
        cfg = self.config
        pick = torch.randint(
            len(self._starts), (max(1, cfg.batch // cfg.window),), generator=gens.data
        )
        idx = self._starts[pick, None] + torch.arange(-1, cfg.window)[None]  # predecessor first
        x = self.train.images[idx].to(self.device).float().div_(255.0)
        u = self.train.controls[idx[:, 1:]].to(self.device)
        wcodes = self.model.encode(x[:, 1:], x[:, 0])
        seen = None if self.train.observed is None else self.train.observed[idx[:, 1:]]
        nll = code_nll(self._kf, wcodes, u, seen=None if seen is None else seen.to(self.device))
        nll = nll.float()
        norm = (codes.mean(0).pow(2) + codes.var(0).log().pow(2)).sum()
        scale = self._recon_scale if self.config.relative_recon else None
        total = (recon if scale is None else recon / scale) + W_KF * nll + W_NORM * norm
        logged = {"recon": recon, "kf_nll": nll, "norm": norm}
        return total, {k: float(v.detach()) for k, v in logged.items()}

    @torch.no_grad()
    def end_epoch(self, epoch: int, gens: Generators) -> dict[str, float]:
        """Reconstruction error on (the first 1024 observed) val frames; where val has states,
        the in-sample R^2 of an affine probe of their codes on x and theta (a diagnostic)."""
        frames = self.val.observed_frames()[:_VAL_FRAMES]
        if len(frames) == 0:
            return {}
        mse, codes = self._val_recon(frames)
        out = {"val_mse": mse}
        if self._val_states is not None:  # affine probe of the codes alone, in-sample on val
            z, s = codes, self._val_states[frames].numpy()
            r2 = r2_per_dim(fit_probe(z, s).apply(z), s)
            out.update({"val_code_r2_x": float(r2[0]), "val_code_r2_theta": float(r2[2])})
        return out

    @torch.no_grad()
    def _val_recon(self, frames: Tensor) -> tuple[float, np.ndarray]:
        """The mean reconstruction error of val frames (n,) (no whitening, no mask) and their
        codes (n, code_dim) float64."""
        prev = self.val.predecessors()
        total, codes = 0.0, []
        for a in range(0, len(frames), 256):
            idx = frames[a : a + 256]
            obs = _frames(self.val, idx, prev, self.config.frames)
            loss, code = _recon_loss(self.model, obs.float_images(self.device))
            total += float(loss) * len(idx)
            codes.append(code.double().cpu().numpy())
        return total / len(frames), np.concatenate(codes)

    def finish(self, gens: Generators) -> None:
        """Standardize the codes and fit the state-space model on the encoded train episodes;
        the final model's process noise floored at `q_floor` (`kalman.with_q_floor`; the joint
        epochs train under the model as EM fits it: docs/ae_kf.md); last, the filter's start
        (`AEKF.set_segment_start`)."""
        self._fit_ssm()
        if self.config.q_floor > 0:
            self.model.set_lgssm(kalman.with_q_floor(self.model.lgssm(), self.config.q_floor))
        self.model.set_segment_start(self.train, self.device)

    @torch.no_grad()
    def _fit_ssm(
        self,
    ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray] | None]:
        """Standardize the codes (by the observed frames' statistics), fit the model of them;
        returns the codes, controls and observed masks per episode (None: all observed)."""
        model = self.model.eval()
        codes = encode_split(model, self.train, self.device)
        flat = torch.from_numpy(np.concatenate(codes))[self._seen]
        mean, std = flat.mean(0), flat.std(0)
        model.standardize_codes_(mean.float(), std.float())
        codes = [(a - mean.numpy()) / std.clamp(min=1e-8).numpy() for a in codes]
        episodes = [self.train.episode(i) for i in range(self.train.n_episodes)]
        controls = [ep.controls[0].double().numpy() for ep in episodes]
        observed = None
        if self.train.observed is not None:
            observed = [ep.observed[0].numpy() for ep in episodes]  # type: ignore[index]
        model.set_lgssm(self.fit_code_model(codes, controls, observed))
        return codes, controls, observed

    def fit_code_model(
        self,
        codes: list[np.ndarray],
        controls: list[np.ndarray],
        observed: list[np.ndarray] | None,
    ) -> kalman.LGSSMParams:
        """The state-space model of the standardized codes (per episode (T_e, p) codes and
        (T_e, 1) controls; (T_e,) bool observed masks, or None: a missing frame's code is
        unused); sets `em_history`."""
        raise NotImplementedError

    def extra_state(self) -> dict[str, Any]:
        """The EM log-likelihood history (nats, total over the train episodes) and, with
        `relative_recon` once the joint epochs began, their reconstruction scale."""
        out: dict[str, Any] = {"em_log_lik": list(self.em_history)}
        if self._recon_scale is not None:
            out["recon_scale"] = self._recon_scale
        return out

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.em_history = [float(v) for v in state.get("em_log_lik", [])]
        scale = state.get("recon_scale")
        self._recon_scale = None if scale is None else float(scale)

    def checkpoint_config(self) -> dict[str, Any]:
        return {"method": asdict(self.config), "image_shape": list(self.image_shape)}
