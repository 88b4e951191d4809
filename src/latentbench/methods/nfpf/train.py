"""Training of the NFPF model: its `Trainer` for the shared loop (`latentbench.training.fit`).

Each step draws windows of `window` frames across episodes and maximizes the differentiable
particle-filter estimate of log p(y_k:k+K | u) (nats on [0, 1]^D, dequantized images), divided
by K*D. Only images and controls are
used; true states are read only by the validation probe, a diagnostic in the history.

What makes it learn (docs/nfpf.md has the experiments):
- the PF bound is computed with the model's proposal (`NFPFConfig.proposal`: from scratch an
  amortized q(x_t | y_t, x_{t-1}, u_{t-1}), an MLP on the pre-scaled pixels and the particle;
  staged, the transition conditioned on the autoencoder's code). The weights carry
  p(y|x) p(x|x_prev) / q, so this is still an unbiased estimate of p(y | u) and its log a
  lower bound (FIVO / variational SMC).
- curriculum: the first `flow_warmup` epochs hold the Glow blocks at identity (a Gaussian on
  standardized pixels); then the blocks are released, starting from an exact identity.
- tempering: the Gaussian term of log p(y|x) is scaled by beta, annealed linearly from
  `BETA_START` to 1 over the first `BETA_EPOCHS` epochs; a floor on the base sigma.
- resampling gradient: ancestor indices are computed from detached weights and the gradient
  flows through the resampled particle values only (see `latentbench.filtering`).
- stability: actnorm / pre-scaling initialized on a real batch, gradient clipping; non-finite
  steps are handled by the shared loop.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import Tensor

from latentbench.checkpoint import Checkpoint, config_from_dict
from latentbench.datatypes import Observations, SplitData
from latentbench.dequant import dequantize
from latentbench.methods.ae_kf.config import AEKFConfig
from latentbench.methods.nfpf.config import GRAD_CLIP, NFPFConfig, Validation
from latentbench.methods.nfpf.model import NFPFModel, build_nfpf, evidence_bpd
from latentbench.methods.nfpf.pretrain import ae_config_of, pretrain_from_ae_kf
from latentbench.metrics import STATE_NAMES, fit_probe, r2_per_dim
from latentbench.training import Generators, Trainer, seeded

__all__ = ["KIND", "NFPFTrainer"]

KIND = "nfpf"
LOG = logging.getLogger("latentbench.nfpf")
#: learning-rate factors of the Glow blocks and of the noise scales (sigma, Q, P0), and the
#: likelihood temperature tempering starts from and the epochs it takes to reach 1 (PF training)
FLOW_LR, SCALE_LR, BETA_START, BETA_EPOCHS = 0.3, 10.0, 0.3, 8
_PROBE_BURN_IN = 5  # validation probe: steps left out at the start, as the harness's burn-in


@torch.no_grad()
def validate(
    model: NFPFModel, val: SplitData, cfg: NFPFConfig, particles: int, settings: Validation
) -> dict[str, float]:
    """Validation bits/dim of the bootstrap PF (`settings.particles`) and of the PF with the
    learned proposal (M = `particles`) on `settings`' val segments, and (diagnostic only, never
    a training signal) an in-sample probe R^2 of the bootstrap means on val states, when the
    split has them."""
    length = min(settings.length, int(val.lengths.max()))
    segs = val.segments(length)
    idx = slice(0, settings.segments)
    dev = next(model.parameters()).device
    seen = None if segs.observed is None else segs.observed[idx].to(dev)
    obs = Observations(segs.images[idx].to(dev), segs.controls[idx].to(dev), observed=seen)
    gen = torch.Generator(device=dev).manual_seed(cfg.seed + 7)
    res = model.evidence(obs, particles=settings.particles, generator=gen, proposal=False)
    enc = model.evidence(obs, particles=particles, generator=gen, proposal=True)
    out = {
        "val_bpd": evidence_bpd(res.log_evidence, length, model.flow.n_dims),
        "val_bpd_encoder": evidence_bpd(enc.log_evidence, length, model.flow.n_dims),
    }
    if segs.states is not None and length > _PROBE_BURN_IN:
        z = res.means[:, _PROBE_BURN_IN:].reshape(-1, cfg.latent_dim).double().cpu().numpy()
        s = segs.states[idx][:, _PROBE_BURN_IN:].reshape(-1, 4).numpy()
        r2 = r2_per_dim(fit_probe(z, s).apply(z), s)
        out.update({f"val_probe_r2_{k}": float(v) for k, v in zip(STATE_NAMES, r2, strict=True)})
    return out


class NFPFTrainer(Trainer):
    """NFPF's part of the shared training loop.

    Arguments:
        train, val: splits (val only for validation bits/dim and the diagnostic probe).
        cfg: settings. device: torch device.
    """

    kind = KIND
    flush_denormal = True
    grad_clip = GRAD_CLIP
    validation: ClassVar[Validation] = Validation()

    @classmethod
    def model_from_checkpoint(cls, ckpt: Checkpoint, source: Path) -> NFPFModel:
        """An untrained model of the checkpoint's config and image shape."""
        return build_nfpf(
            ckpt.config["method"], ckpt.config["image_shape"], source, ckpt.config.get("ae")
        )

    @classmethod
    def check_trained(cls, model: Any, ckpt: Checkpoint, source: Path) -> None:
        """Whether the Glow blocks were released (not held in the weights)."""
        model.flow.active = bool(ckpt.state.get("flow_active", True))

    def __init__(self, train: SplitData, val: SplitData, cfg: NFPFConfig, device: str) -> None:
        cfg.validate()
        self.train, self.val, self.config = train.without_states(), val, cfg
        self.device = torch.device(device)
        self.noise_seed = self.data_seed = cfg.seed
        self.image_shape = tuple(int(s) for s in train.images.shape[1:])
        self.model: NFPFModel
        self.pretrain_stats: dict[str, float] = {}
        self.ae_config: AEKFConfig | None = None

    def build(self, checkpoint: Checkpoint | None) -> None:
        """The model (seeded by cfg.seed) and Adam with three learning-rate groups."""
        cfg = self.config
        if checkpoint is not None and "ae" in checkpoint.config:
            self.ae_config = config_from_dict(AEKFConfig, checkpoint.config["ae"], source=Path())
        elif cfg.staged:
            self.ae_config = ae_config_of(cfg)
        with seeded(cfg.seed):
            self.model = NFPFModel(cfg, self.image_shape, self.ae_config).to(self.device)  # type: ignore[arg-type]
        model = self.model
        flow = list(model.flow.blocks.parameters())
        scales = [model.flow.base.sigma_raw, model.dynamics.q_raw, model.dynamics.s0_raw]
        special = {id(p) for p in flow + scales}
        rest = [p for p in model.parameters() if id(p) not in special]
        self.optimizer = torch.optim.Adam(
            [
                {"params": rest, "lr": cfg.lr},
                {"params": flow, "lr": cfg.lr * FLOW_LR},
                {"params": [p for p in scales if p.requires_grad], "lr": cfg.lr * SCALE_LR},
            ]
        )

    def initialize(self, gens: Generators) -> None:
        """Actnorm and pre-scaling from the observed frames of 64 fixed train windows."""
        first = next(
            self.train.windows(self.config.window, 64, generator=torch.Generator().manual_seed(0))
        )
        images = dequantize(first.images.to(self.device), gens.noise).flatten(0, 1)
        if first.observed is not None:
            images = images[first.observed.flatten().to(self.device)]
        self.model.flow.initialize(images)
        if self.config.staged:  # staged start: dynamics and mu_phi from codes
            self.pretrain_stats = pretrain_from_ae_kf(
                self.model, self.train, self.val, self.config, gens=gens, run=self.run
            )

    def steps_per_epoch(self) -> int:
        return math.ceil(len(self.train.window_starts(self.config.window)) / self.config.batch)

    def batches(self, epoch: int, gens: Generators) -> Iterator[Observations]:
        return self.train.windows(self.config.window, self.config.batch, generator=gens.data)

    def start_epoch(self, epoch: int) -> None:
        """Release the Glow blocks once the curriculum warm-up is over."""
        if not self.model.flow.active and epoch >= self.config.flow_warmup:
            self.model.flow.active = True
            LOG.info("nfpf: epoch %d: Glow blocks released (starting from identity)", epoch + 1)

    def beta(self, epoch: int, frac: float) -> float:
        """Likelihood temperature at (fractional) epoch `epoch + frac`."""
        return min(1.0, BETA_START + (1 - BETA_START) * (epoch + frac) / BETA_EPOCHS)

    def loss(
        self, batch: Observations, *, epoch: int, frac: float, gens: Generators
    ) -> tuple[Tensor, dict[str, float]]:
        """-PF bound / (K D); logs train bits/dim and beta."""
        cfg, model = self.config, self.model
        beta = self.beta(epoch, frac)
        res = model.evidence(
            batch,
            particles=cfg.train_particles,
            generator=gens.noise,
            beta=beta,
            proposal=True,
            differentiable=True,
        )
        k, dims = batch.n_steps, model.flow.n_dims
        loss = -res.log_evidence.mean() / (k * dims)
        return loss, {"train_bpd": evidence_bpd(res.log_evidence, k, dims), "beta": beta}

    def end_epoch(self, epoch: int, gens: Generators) -> dict[str, float]:
        return {
            **validate(
                self.model, self.val, self.config, self.config.train_particles, self.validation
            ),
            **self.model.dynamics.diagnostics(),
        }

    def checkpoint_config(self) -> dict[str, Any]:
        out = {"method": asdict(self.config), "image_shape": list(self.image_shape)}
        if self.config.proposal == "codes":
            out["ae"] = asdict(self.model.ae_config)
        return out

    def extra_state(self) -> dict[str, Any]:
        return {"flow_active": self.model.flow.active, "pretrain": self.pretrain_stats}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.model.flow.active = bool(state["flow_active"])
        self.pretrain_stats = dict(state.get("pretrain", {}))
