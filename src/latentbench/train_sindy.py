"""Training of the SINDy autoencoder (Champion, Lusch, Kutz & Brunton 2019), adapted to frames.

One library function, `train_sindy_ae`, used by `latentbench train sindy-ae` and by the
estimator. Each step takes windows of `window + 1` frames (the first is only the predecessor
of the second for `frames=2`), encodes them to z (B, K, d), and minimizes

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
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from latentbench.checkpoint import config_from_dict, load_checkpoint, save_checkpoint
from latentbench.data import SplitData
from latentbench.errors import UsageError, WorkError
from latentbench.models.autoencoder import FrameAutoencoder
from latentbench.models.sindy import SindyLibrary, SindyModel, refit_pysindy

__all__ = [
    "KIND",
    "SindyAEConfig",
    "SindyAE",
    "SindyAEResult",
    "train_sindy_ae",
    "encode_split",
    "load_sindy_ae",
]

KIND = "sindy-ae"


@dataclass
class SindyAEConfig:
    """Settings of the SINDy autoencoder and its training (`latentbench train sindy-ae`)."""

    latent_dim: int = 4  #: d, the latent dimension
    frames: int = 2  #: encoder input: 1 frame, or 2 (frame t and its difference to t - 1)
    poly_order: int = 1  #: highest polynomial degree of z in the library
    include_sine: bool = False  #: add sin(z_i), cos(z_i) to the library
    width: int = 16  #: channels of the first convolution (then x2, x4)
    window: int = 8  #: frames per training window (open-loop horizon window - 1)
    batch_size: int = 32  #: windows per step
    epochs: int = 24  #: passes over the train windows
    lr: float = 1e-3  #: Adam learning rate of the autoencoder
    lr_xi: float = 1e-2  #: Adam learning rate of the SINDy coefficients
    w_recon: float = 1.0  #: weight of the reconstruction loss
    w_dz: float = 1.0  #: weight of the latent dynamics consistency loss
    w_dx: float = 0.5  #: weight of the dynamics consistency loss through the decoder
    w_l1: float = 1e-3  #: weight of the L1 penalty on Xi
    w_norm: float = 1.0  #: weight of the latent mean/variance penalty
    threshold: float = 0.5  #: sequential thresholding: mask |Xi| below this (latent units/s)
    threshold_start: int = 10  #: first epoch after which thresholding happens
    threshold_every: int = 4  #: threshold every this many epochs
    refine_epochs: int = 4  #: final epochs with the mask fixed and no L1 penalty
    refit_threshold: float = 0.5  #: STLSQ threshold of the pysindy refit
    refit_alpha: float = 0.05  #: STLSQ ridge strength of the pysindy refit
    dt: float = 0.02  #: seconds between frames
    pixel_weighting: bool = True  #: weight pixel errors by 1 / (pixel variance + mean variance)
    seed: int = 0  #: seed of the initialization and window sampling

    def validate(self) -> None:
        """Raise UsageError naming the first impossible setting."""
        for name in (
            "latent_dim",
            "poly_order",
            "width",
            "batch_size",
            "epochs",
            "threshold_every",
        ):
            if getattr(self, name) < 1:
                raise UsageError(f"--{name.replace('_', '-')} must be positive")
        if self.frames not in (1, 2):
            raise UsageError(f"--frames must be 1 or 2, got {self.frames}")
        if self.window < 2:
            raise UsageError(f"--window must be at least 2, got {self.window}")
        if not 0 <= self.refine_epochs < self.epochs:
            raise UsageError("--refine-epochs must be in [0, epochs)")
        for name in ("lr", "lr_xi", "dt"):
            if not getattr(self, name) > 0:
                raise UsageError(f"--{name.replace('_', '-')} must be positive")
        for f in fields(self):
            if f.name.startswith("w_") or "threshold" == f.name or f.name.startswith("refit"):
                if getattr(self, f.name) < 0:
                    raise UsageError(f"--{f.name.replace('_', '-')} must be >= 0")


class SindyAE(nn.Module):
    """The autoencoder, the jointly trained SINDy model and the pysindy refit.

    Arguments:
        cfg: the config.
        image_shape: (C, H, W) of one frame.
    """

    pixel_weight: Tensor

    def __init__(self, cfg: SindyAEConfig, image_shape: tuple[int, int, int]) -> None:
        super().__init__()
        c, h, w = image_shape
        self.ae = FrameAutoencoder(c, h, w, cfg.latent_dim, cfg.frames, cfg.width)
        self.library = SindyLibrary(cfg.latent_dim, cfg.poly_order, cfg.include_sine)
        self.sindy = SindyModel(self.library, cfg.dt)
        self.refit = SindyModel(self.library, cfg.dt)
        self.register_buffer("pixel_weight", torch.ones(image_shape))


@dataclass
class SindyAEResult:
    """What training returns."""

    model: SindyAE  #: the trained model (eval mode, CPU or `device`)
    equations: list[str]  #: the pysindy refit's equations, one per latent
    active_terms: int  #: nonzero coefficients of the refit
    joint_equations: list[str]  #: the jointly trained (thresholded) model's equations
    history: list[dict[str, float]] = field(default_factory=list)  #: per-epoch losses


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
def encode_split(model: SindyAE, split: SplitData, device: str = "cpu") -> list[Tensor]:
    """Latents of every episode of a split: a list of (T_e, d) CPU tensors."""
    out = []
    for i in range(split.n_episodes):
        ep = split.episode(i)
        out.append(model.ae.encode(ep.float_images(device)).squeeze(0).cpu())
    return out


@torch.no_grad()
def _validate(model: SindyAE, val: SplitData, cfg: SindyAEConfig, device: str) -> dict[str, float]:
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
    model: SindyAE, train: SplitData, cfg: SindyAEConfig, gen: torch.Generator, device: str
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
    device: str,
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


def _refit(model: SindyAE, train: SplitData, cfg: SindyAEConfig, device: str) -> None:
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


def _save(
    path: Path,
    model: SindyAE,
    opt: torch.optim.Optimizer,
    cfg: SindyAEConfig,
    image_shape: tuple[int, int, int],
    epoch: int,
    history: list[dict[str, float]],
    dataset_checksum: str,
    done: bool,
) -> None:
    """Write the checkpoint atomically (tensors + plain config)."""
    state = {
        "epoch": epoch,
        "history": history,
        "done": done,
        "optimizer": opt.state_dict(),
        "refit_equations": model.refit.equations() if done else [],
    }
    save_checkpoint(
        path,
        kind=KIND,
        tensors=dict(model.state_dict()),
        config={"sindy_ae": asdict(cfg), "image_shape": list(image_shape)},
        dataset_checksum=dataset_checksum,
        state=state,
    )


def load_sindy_ae(path: Path, device: str = "cpu") -> tuple[SindyAE, SindyAEConfig, dict[str, Any]]:
    """Rebuild a model from a checkpoint; returns (model, config, training state)."""
    ckpt = load_checkpoint(path, kind=KIND)
    try:
        cfg = config_from_dict(SindyAEConfig, ckpt.config["sindy_ae"], source=path)
        shape = tuple(int(s) for s in ckpt.config["image_shape"])
        model = SindyAE(cfg, shape)  # type: ignore[arg-type]
        model.load_state_dict(ckpt.tensors)
    except (KeyError, TypeError, RuntimeError, ValueError) as exc:
        raise UsageError(f"{path}: not a usable sindy-ae checkpoint ({exc})"[:200]) from None
    state = dict(ckpt.state, dataset_checksum=ckpt.dataset_checksum)
    return model.to(device).eval(), cfg, state


def train_sindy_ae(
    train: SplitData,
    val: SplitData,
    cfg: SindyAEConfig,
    *,
    dataset_checksum: str,
    out: Path | None,
    resume: bool,
    device: str,
    progress: bool,
) -> SindyAEResult:
    """Train the SINDy autoencoder; checkpoint to `out` after every epoch.

    Arguments:
        train, val: splits (true states, if present, are never used).
        cfg: settings.
        dataset_checksum: recorded in the checkpoint; a resumed run must match it.
        out: checkpoint file, or None for no checkpoint.
        resume: continue from `out` if it exists.
        device: torch device string.
        progress: draw a rich progress bar.

    Returns:
        SindyAEResult with the model and the discovered equations.
    """
    cfg.validate()
    c, h, w = (int(s) for s in train.images.shape[1:])
    image_shape = (c, h, w)
    if len(train.window_starts(cfg.window + 1)) == 0:
        raise UsageError(f"train split has no episode of {cfg.window + 1} frames (--window)")
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    model = SindyAE(cfg, image_shape).to(device)  # type: ignore[arg-type]
    model.pixel_weight.copy_(_pixel_weight(train, cfg.pixel_weighting, gen))
    _calibrate(model, train, cfg, gen, device)
    opt = torch.optim.Adam(
        [
            {"params": model.ae.parameters(), "lr": cfg.lr},
            {"params": [model.sindy.xi], "lr": cfg.lr_xi},
        ]
    )
    start, history = 0, []  # type: tuple[int, list[dict[str, float]]]
    if resume and out is not None and Path(out).exists():
        start, history = _resume(Path(out), model, opt, cfg, dataset_checksum, device)
        gen.manual_seed(cfg.seed + 1000 * start)
    n_batches = math.ceil(len(train.window_starts(cfg.window + 1)) / cfg.batch_size)
    bar = _Bar(progress, cfg.epochs * n_batches, start * n_batches)
    with bar:
        for epoch in range(start, cfg.epochs):
            refine = epoch >= cfg.epochs - cfg.refine_epochs
            row = _epoch(model, opt, train, cfg, gen, refine, device, bar)
            if not refine and (epoch + 1) % cfg.threshold_every == 0:
                _lstsq_xi(model.eval(), train, cfg, gen, device)
                if epoch + 1 >= cfg.threshold_start:
                    row["removed"] = float(model.sindy.threshold_(cfg.threshold))
            row.update(
                _validate(model.eval(), val, cfg, device),
                epoch=float(epoch),
                active=float(model.sindy.n_active),
            )
            history.append(row)
            bar.describe(
                f"epoch {epoch + 1}/{cfg.epochs} loss {row['loss']:.3f} "
                f"active {model.sindy.n_active}"
            )
            if out is not None and epoch + 1 < cfg.epochs:
                _save(
                    Path(out),
                    model,
                    opt,
                    cfg,
                    image_shape,
                    epoch + 1,
                    history,
                    dataset_checksum,
                    False,
                )
    model.eval()
    _refit(model, train, cfg, device)
    if out is not None:
        _save(Path(out), model, opt, cfg, image_shape, cfg.epochs, history, dataset_checksum, True)
    return SindyAEResult(
        model=model,
        equations=model.refit.equations(),
        active_terms=model.refit.n_active,
        joint_equations=model.sindy.equations(),
        history=history,
    )


def _epoch(
    model: SindyAE,
    opt: torch.optim.Optimizer,
    train: SplitData,
    cfg: SindyAEConfig,
    gen: torch.Generator,
    refine: bool,
    device: str,
    bar: _Bar,
) -> dict[str, float]:
    """One pass over shuffled train windows; returns the mean loss terms and seconds."""
    model.train()
    t0, n = time.perf_counter(), 0
    sums: dict[str, float] = {}
    for obs in train.windows(cfg.window + 1, cfg.batch_size, generator=gen):
        terms = _losses(model, obs.float_images(device), obs.controls.to(device), cfg, refine)
        if not torch.isfinite(terms["loss"]):
            raise WorkError("sindy-ae training diverged (non-finite loss); lower --lr-xi or --w-dz")
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        opt.step()
        with torch.no_grad():
            model.sindy.xi.mul_(model.sindy.mask)
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + float(v.detach())
        n += 1
        bar.advance()
    row = {k: v / max(n, 1) for k, v in sums.items()}
    row["seconds"] = time.perf_counter() - t0
    return row


def _resume(
    path: Path,
    model: SindyAE,
    opt: torch.optim.Optimizer,
    cfg: SindyAEConfig,
    dataset_checksum: str,
    device: str,
) -> tuple[int, list[dict[str, float]]]:
    """Load a partial run from `path`; returns (next epoch, history)."""
    ckpt = load_checkpoint(path, kind=KIND)
    if ckpt.config.get("sindy_ae") != asdict(cfg):
        raise UsageError(f"{path}: checkpoint was trained with other settings; cannot resume")
    if ckpt.dataset_checksum != dataset_checksum:
        raise UsageError(f"{path}: checkpoint was trained on another dataset; cannot resume")
    model.load_state_dict(ckpt.tensors)
    model.to(device)
    opt.load_state_dict(ckpt.state["optimizer"])
    return int(ckpt.state["epoch"]), list(ckpt.state["history"])


class _Bar:
    """A rich progress bar, or nothing when `enabled` is False."""

    def __init__(self, enabled: bool, total: int, completed: int) -> None:
        self._progress: Any = None
        if enabled:
            from rich.progress import Progress

            self._progress = Progress(transient=False)
            self._task = self._progress.add_task("sindy-ae", total=total, completed=completed)

    def __enter__(self) -> _Bar:
        if self._progress is not None:
            self._progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()

    def advance(self) -> None:
        if self._progress is not None:
            self._progress.advance(self._task)

    def describe(self, text: str) -> None:
        if self._progress is not None:
            self._progress.update(self._task, description=text)
