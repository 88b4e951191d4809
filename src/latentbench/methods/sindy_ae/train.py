"""Training of the SINDy autoencoder: its `Trainer` for the shared loop (`latentbench.training`).

Each step takes windows of `window + 1` frames (the first is only the predecessor of the
second for `frames=2`), encodes them to z (B, K, d), and minimizes

    w_recon * mean W |dec(z) - x|^2                             reconstruction
  + w_dz    * |z_hat - z|^2 / |z - z_0|^2                       latent dynamics consistency
  + w_dx    * mean W |dec(z_hat) - x|^2                         consistency through the decoder
  + w_l1    * mean |Xi|  (not in refinement)                    sparsity
  + w_norm  * sum_i (mean z_i)^2 + (log var z_i)^2              latent scale

with W the per-pixel weights 1 / (var_p + mean_p var_p) (or 1 / mean_p var_p without
`pixel_weighting`), and z_hat the SINDy model rolled open loop from z_0 with the recorded
controls. Every `threshold_every` epochs the unmasked Xi is re-estimated by ridge least squares
on the current latents, and from `threshold_start` on, coefficients with |Xi| < `threshold` are
then masked (sequential thresholding); the last `refine_epochs` epochs keep the mask fixed,
without the L1 term. Finally pysindy (SINDy + STLSQ on forward differences) refits the sparse
model on the encoded training latents. See docs/sindy_ae.md.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from latentbench.checkpoint import Checkpoint, config_from_dict
from latentbench.datatypes import Observations, SplitData
from latentbench.errors import UsageError
from latentbench.methods.sindy_ae.config import SindyAEConfig
from latentbench.methods.sindy_ae.model import SindyAE
from latentbench.models.sindy import refit_pysindy
from latentbench.training import Generators, Trainer, fit, load_trained, seeded

__all__ = ["KIND", "SindyAETrainer", "train_sindy_ae", "load_sindy_ae", "encode_split"]

KIND = "sindy-ae"


def _losses(
    model: SindyAE, obs_images: Tensor, u: Tensor, cfg: SindyAEConfig, refine: bool
) -> dict[str, Tensor]:
    """All loss terms on one batch: images (B, K+1, C, H, W) float, u (B, K+1, 1)."""
    x, u = obs_images[:, 1:], u[:, 1:]
    z = model.ae.encode(x, obs_images[:, 0])  # (B, K, d)
    pw = model.pixel_weight
    recon = ((model.ae.decode(z) - x).pow(2) * pw).mean()
    z_hat = model.sindy.rollout(z[:, 0], u[:, :-1])  # (B, K-1, d)
    inc = (z[:, 1:] - z[:, :1]).pow(2).sum().detach().clamp(min=1e-2 * z_hat.numel())
    dz = (z_hat - z[:, 1:]).pow(2).sum() / inc
    dx = ((model.ae.decode(z_hat) - x[:, 1:]).pow(2) * pw).mean()
    flat = z.reshape(-1, z.shape[-1])
    norm = (flat.mean(0).pow(2) + flat.var(0).log().pow(2)).sum()
    l1 = torch.zeros(()) if refine else model.sindy.l1()
    total = cfg.w_recon * recon + cfg.w_dz * dz + cfg.w_dx * dx + cfg.w_norm * norm + cfg.w_l1 * l1
    return {"loss": total, "recon": recon, "dz": dz, "dx": dx, "norm": norm, "l1": l1}


@torch.no_grad()
def encode_split(model: SindyAE, split: SplitData, device: Any = "cpu") -> list[Tensor]:
    """Latents of every episode of a split: a list of (T_e, d) CPU tensors."""
    out = []
    for i in range(split.n_episodes):
        ep = split.episode(i)
        out.append(model.ae.encode(ep.float_images(device)).squeeze(0).cpu())
    return out


@torch.no_grad()
def _validate(model: SindyAE, val: SplitData, cfg: SindyAEConfig, device: Any) -> dict[str, float]:
    """Mean loss terms over the (fixed-cut) val windows; {} if val has none."""
    if not len(val.window_starts(cfg.window + 1)):
        return {}
    sums: dict[str, float] = {}
    n = 0
    for obs in val.windows(cfg.window + 1, 256, generator=torch.Generator().manual_seed(0)):
        terms = _losses(model, obs.float_images(device), obs.controls.to(device), cfg, True)
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + float(v) * obs.n_traj
        n += obs.n_traj
    return {f"val_{k}": v / n for k, v in sums.items()}


def _pixel_weight(train: SplitData, weighting: bool, generator: torch.Generator) -> Tensor:
    """(C, H, W) weights of squared pixel errors from (at most 4096) train frames."""
    idx = torch.randperm(train.n_frames, generator=generator)[:4096]
    var = train.images[idx].float().div(255.0).var(0)
    mean = var.mean().clamp(min=1e-6)
    return 1.0 / (var + mean) if weighting else torch.full_like(var, 1.0 / float(mean))


def _calibrate(
    model: SindyAE, train: SplitData, cfg: SindyAEConfig, gen: torch.Generator, device: Any
) -> None:
    """Standardize the initial encoder's latents on up to 64 train windows."""
    obs = next(train.windows(cfg.window + 1, 64, generator=gen))
    x = obs.float_images(device)
    model.ae.calibrate_(x[:, 1:], x[:, 0])


@torch.no_grad()
def _lstsq_xi(
    model: SindyAE,
    train: SplitData,
    cfg: SindyAEConfig,
    gen: torch.Generator,
    device: Any,
    max_windows: int = 512,
) -> None:
    """Re-estimate the unmasked Xi by ridge least squares of one-step latent increments."""
    obs = next(train.windows(cfg.window + 1, max_windows, generator=gen))
    x = obs.float_images(device)
    z = model.ae.encode(x[:, 1:], x[:, 0])
    theta = model.library(z[:, :-1], obs.controls[:, 1:-1].to(device)).flatten(0, 1)
    target = ((z[:, 1:] - z[:, :-1]) / cfg.dt).flatten(0, 1)
    xi = torch.zeros_like(model.sindy.xi)
    for j in range(xi.shape[1]):
        cols = model.sindy.mask[:, j] > 0
        if cols.any():
            a = theta[:, cols].double()
            gram = a.T @ a + 1e-3 * a.shape[0] * torch.eye(a.shape[1], dtype=a.dtype)
            xi[cols, j] = torch.linalg.solve(gram, a.T @ target[:, j].double()).float()
    model.sindy.xi.copy_(xi)


def _refit(model: SindyAE, train: SplitData, cfg: SindyAEConfig, device: Any) -> None:
    """Refit the sparse model with pysindy on the encoded train latents."""
    zs = encode_split(model, train, device)
    us = [train.episode(i).controls[0] for i in range(train.n_episodes)]
    xi, _ = refit_pysindy(
        [z.double().numpy() for z in zs],
        [u.numpy() for u in us],
        model.library,
        cfg.dt,
        threshold=cfg.refit_threshold,
        alpha=cfg.refit_alpha,
    )
    model.refit.set_coefficients(torch.from_numpy(xi).float().to(device))


class SindyAETrainer(Trainer):
    """SINDy-AE's part of the shared training loop.

    Arguments:
        train, val: splits (true states, if present, are never used). cfg: settings.
        device: torch device.
    """

    kind = KIND
    shared_generator = True  # one CPU stream: pixel weights, calibration, windows, lstsq

    def __init__(self, train: SplitData, val: SplitData, cfg: SindyAEConfig, device: str) -> None:
        cfg.validate()
        if len(train.window_starts(cfg.window + 1)) == 0:
            raise UsageError(f"train split has no episode of {cfg.window + 1} frames (--window)")
        self.train, self.val = train.without_states(), val.without_states()
        self.config, self.device = cfg, torch.device(device)
        self.noise_seed = self.data_seed = cfg.seed
        self.image_shape = tuple(int(s) for s in train.images.shape[1:])
        self.refine = self._refitted = False
        self.model: SindyAE

    def build(self, checkpoint: Checkpoint | None) -> None:
        with seeded(self.config.seed):
            self.model = SindyAE(self.config, self.image_shape).to(self.device)  # type: ignore[arg-type]
        self.optimizer = torch.optim.Adam(
            [
                {"params": self.model.ae.parameters(), "lr": self.config.lr},
                {"params": [self.model.sindy.xi], "lr": self.config.lr_xi},
            ]
        )

    def initialize(self, gens: Generators) -> None:
        """Pixel weights and the encoder's standardization from train frames."""
        cfg = self.config
        self.model.pixel_weight.copy_(_pixel_weight(self.train, cfg.pixel_weighting, gens.data))
        _calibrate(self.model, self.train, cfg, gens.data, self.device)

    def steps_per_epoch(self) -> int:
        n = len(self.train.window_starts(self.config.window + 1))
        return math.ceil(n / self.config.batch_size)

    def batches(self, epoch: int, gens: Generators) -> Iterator[Observations]:
        cfg = self.config
        return self.train.windows(cfg.window + 1, cfg.batch_size, generator=gens.data)

    def start_epoch(self, epoch: int) -> None:
        self.refine = epoch >= self.config.epochs - self.config.refine_epochs

    def loss(
        self, batch: Observations, *, epoch: int, frac: float, gens: Generators
    ) -> tuple[Tensor, dict[str, float]]:
        terms = _losses(
            self.model, batch.float_images(self.device), batch.controls, self.config, self.refine
        )
        return terms["loss"], {k: float(v.detach()) for k, v in terms.items() if k != "loss"}

    def after_step(self) -> None:
        with torch.no_grad():
            self.model.sindy.xi.mul_(self.model.sindy.mask)

    def end_epoch(self, epoch: int, gens: Generators) -> dict[str, float]:
        """Least-squares Xi and thresholding on schedule, then the validation loss terms."""
        cfg, model, row = self.config, self.model, {}
        if not self.refine and (epoch + 1) % cfg.threshold_every == 0:
            _lstsq_xi(model, self.train, cfg, gens.data, self.device)
            if epoch + 1 >= cfg.threshold_start:
                row["removed"] = float(model.sindy.threshold_(cfg.threshold))
        row.update(_validate(model, self.val, cfg, self.device))
        row["active"] = float(model.sindy.n_active)
        return row

    def finish(self, gens: Generators) -> None:
        """The pysindy refit on the encoded train latents."""
        _refit(self.model.eval(), self.train, self.config, self.device)
        self._refitted = True

    def extra_state(self) -> dict[str, Any]:
        """The refit's equations, once it has run."""
        return {"refit_equations": self.model.refit.equations() if self._refitted else []}

    def checkpoint_config(self) -> dict[str, Any]:
        return {"method": asdict(self.config), "image_shape": list(self.image_shape)}

    def summary(self) -> str:
        """The discovered equations (the pysindy refit) and the jointly trained ones."""
        refit, joint = self.model.refit, self.model.sindy
        lines = [f"discovered equations ({refit.n_active} active terms, pysindy refit):"]
        lines += [f"  {eq}" for eq in refit.equations()]
        lines += [f"jointly trained model ({joint.n_active} active terms):"]
        lines += [f"  {eq}" for eq in joint.equations()]
        return "\n".join(lines)


def train_sindy_ae(
    train: SplitData,
    val: SplitData,
    cfg: SindyAEConfig,
    *,
    out: Path | None = None,
    resume: bool = False,
    device: str = "cpu",
    progress: bool = False,
    dataset_checksum: str = "",
) -> SindyAETrainer:
    """Train the SINDy autoencoder with the shared loop; returns the trainer (`.model`,
    `.history`, `.summary()`)."""
    trainer = SindyAETrainer(train, val, cfg, device)
    fit(trainer, out=out, resume=resume, progress=progress, dataset_checksum=dataset_checksum)
    return trainer


def load_sindy_ae(path: Path, device: str = "cpu") -> tuple[SindyAE, Checkpoint]:
    """A trained model from its checkpoint: (model in eval mode on `device`, checkpoint)."""

    def build(ckpt: Checkpoint) -> SindyAE:
        cfg = config_from_dict(SindyAEConfig, ckpt.config["method"], source=path)
        shape = tuple(int(s) for s in ckpt.config["image_shape"])
        return SindyAE(cfg, shape)  # type: ignore[arg-type]

    model, ckpt = load_trained(path, kind=KIND, build=build, device=device)
    assert isinstance(model, SindyAE)
    return model, ckpt
