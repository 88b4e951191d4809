"""Training of the CNFPF: the NFPF model with a learned conditional-flow proposal.

`train_cnfpf` (i) gets an NFPF model, either from ``init_checkpoint`` or by training a short one
with NFPF's own `train_nfpf` (``nfpf_epochs``), then (ii) adds a `FlowProposal` (and, with
``dynamics="flow"``, a `FlowDynamics` over NFPF's linear transition), both starting at the
identity, and maximizes the differentiable particle-filter estimate of log p(y_k:k+K | u) / (K D)
computed with that proposal. Samples are reparameterized, so the proposal gets gradients through
them; ancestor indices are not differentiated (see `latentbench.filtering`). With
``freeze_model`` only the new modules learn (the image flow and the linear dynamics are fixed);
otherwise everything learns end to end, the NFPF parameters at ``model_lr`` times the rate.

A step with a non-finite loss or gradient is skipped with a warning; ``max_bad_steps`` in a row
raise WorkError. A checkpoint (`latentbench.checkpoint`, kind "cnfpf") is written after every
epoch; the NFPF pre-training checkpoints to ``<out stem>.nfpf<suffix>`` beside it.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from latentbench.checkpoint import config_from_dict, load_checkpoint, save_checkpoint
from latentbench.data import SplitData
from latentbench.errors import UsageError, WorkError
from latentbench.estimators.base import Observations
from latentbench.filtering import PFResult, particle_filter
from latentbench.models.flow import dequantize
from latentbench.models.proposal import FlowDynamics, FlowProposal
from latentbench.train_nfpf import NFPFConfig, NFPFModel, bits_per_dim, load_nfpf, train_nfpf

__all__ = ["KIND", "CNFPFConfig", "CNFPFModel", "train_cnfpf", "load_cnfpf"]

KIND = "cnfpf"
LOG = logging.getLogger("latentbench.cnfpf")


@dataclass
class CNFPFConfig:
    """Settings of the CNFPF model and its training (`latentbench train cnfpf`)."""

    epochs: int = 6  #: passes over the train windows with the learned proposal
    nfpf_epochs: int = 10  #: epochs of NFPF pre-training (train_nfpf) without init_checkpoint
    nfpf_flow_warmup: int = 5  #: NFPF pre-training: epochs with the Glow blocks at identity
    window: int = 16  #: frames per training window (K)
    batch: int = 16  #: windows per step
    particles: int = 16  #: particles of the training (and validation) particle filter
    latent_dim: int = 4  #: d (taken from the NFPF checkpoint when one is given)
    lr: float = 2e-3  #: Adam learning rate of the proposal and flow dynamics
    model_lr: float = 0.5  #: learning-rate factor of the NFPF parameters (end to end)
    freeze_model: bool = False  #: learn only the proposal (and flow dynamics), NFPF fixed
    dynamics: str = "linear"  #: linear (NFPF's A, B, Q) or flow (conditional-flow transition)
    embed_dim: int = 32  #: E, size of the frame embedding of the proposal
    flow_layers: int = 4  #: coupling layers of each vector flow (after one elementwise layer)
    flow_hidden: int = 64  #: hidden width of the coupling conditioners
    scale_bound: float = 3.0  #: bound on each layer's log-scale and shift
    defensive: float = 0.1  #: probability of drawing a particle from the prior (mixture q)
    grad_clip: float = 10.0  #: max gradient norm
    max_bad_steps: int = 20  #: consecutive non-finite steps before the run stops
    seed: int = 0  #: seed of initialization, window order, dequantization and PF noise
    val_length: int = 50  #: frames per validation segment
    val_segments: int = 16  #: validation segments used each epoch (at most)

    def validate(self) -> None:
        """Raise UsageError naming the first impossible setting."""
        for name in ("epochs", "nfpf_epochs", "window", "batch", "particles", "latent_dim"):
            if getattr(self, name) < 1:
                raise UsageError(f"cnfpf: {name} must be at least 1, got {getattr(self, name)}")
        if self.embed_dim < 1 or self.flow_layers < 0 or self.flow_hidden < 1:
            raise UsageError("cnfpf: need embed_dim >= 1, flow_layers >= 0, flow_hidden >= 1")
        if self.dynamics not in ("linear", "flow"):
            raise UsageError("cnfpf: dynamics must be one of linear, flow")
        if self.lr <= 0 or self.model_lr < 0 or self.scale_bound <= 0:
            raise UsageError("cnfpf: need lr > 0, model_lr >= 0, scale_bound > 0")
        if not 0.0 <= self.defensive < 1.0:
            raise UsageError(f"cnfpf: defensive must be in [0, 1), got {self.defensive}")

    def nfpf_config(self) -> NFPFConfig:
        """The NFPF pre-training config (NFPF defaults otherwise)."""
        return NFPFConfig(
            epochs=self.nfpf_epochs,
            flow_warmup=self.nfpf_flow_warmup,
            beta_epochs=min(8, self.nfpf_epochs),
            window=self.window,
            batch=self.batch,
            particles=self.particles,
            latent_dim=self.latent_dim,
            seed=self.seed,
        )


class CNFPFModel(nn.Module):
    """`nfpf` (image flow likelihood, linear dynamics), `proposal`, optional `flow_dynamics`."""

    def __init__(self, cfg: CNFPFConfig, nfpf: NFPFModel) -> None:
        super().__init__()
        self.cfg, self.nfpf = cfg, nfpf
        self.history: list[dict[str, float]] = []
        d = nfpf.cfg.latent_dim
        kw: dict[str, Any] = {
            "layers": cfg.flow_layers,
            "hidden": cfg.flow_hidden,
            "scale_bound": cfg.scale_bound,
        }
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed + 1)
            self.proposal = FlowProposal(
                nfpf.image_shape, d, 1, embed_dim=cfg.embed_dim, defensive=cfg.defensive, **kw
            )
            self.flow_dynamics = FlowDynamics(d, 1, **kw) if cfg.dynamics == "flow" else None

    def transition(self, generator: torch.Generator | None) -> Any:
        """The filtering `Transition`: NFPF's linear-Gaussian one, or the flow over it."""
        if self.flow_dynamics is None:
            return self.nfpf.dynamics.transition(generator)
        return self.flow_dynamics.transition(self.nfpf.dynamics, generator)

    def step_mean(self, x_prev: Tensor, u_prev: Tensor) -> Tensor:
        """The prior's noise-free step (the proposal's centre): (N, M, d), (N, c) -> (N, M, d)."""
        if self.flow_dynamics is None:
            return self.nfpf.dynamics.mean(x_prev, u_prev)
        return self.flow_dynamics.step_mean(self.nfpf.dynamics, x_prev, u_prev)

    def rollout(self, x: Tensor, controls: Tensor) -> Tensor:
        """Noise-free open loop: x (N, M, d), controls (N, k, c) -> (N, M, d)."""
        if self.flow_dynamics is None:
            return self.nfpf.dynamics.rollout(x, controls)
        return self.flow_dynamics.rollout(self.nfpf.dynamics, x, controls)

    def evidence(
        self,
        obs: Observations,
        *,
        particles: int,
        generator: torch.Generator,
        proposal: bool = True,
        differentiable: bool = False,
        keep: bool = False,
    ) -> PFResult:
        """Particle filter over obs (images (N, T, C, H, W) uint8, controls (N, T, 1)).

        The image flow and the encoder run once per frame. ``proposal=False`` is the bootstrap
        filter on the same model. Returns the `PFResult` (log_evidence (N,) in nats on [0, 1]^D).
        """
        y = dequantize(obs.images, generator)
        z, log_det = self.nfpf.encode_frames(y)
        base = self.nfpf.flow.base

        def log_lik(x: Tensor, t: int) -> Tensor:
            return base.log_prob(z[:, t], x) + log_det[:, t, None]

        transition, initial = self.transition(generator), self.nfpf.dynamics.initial(generator)
        prop = init = None
        if proposal:
            v, _ = self.nfpf.flow.prescale.inverse(y.flatten(0, 1))
            feats = self.proposal.embed(v.reshape(y.shape))
            prop, init = self.proposal.filtering(
                feats, transition, initial, centre=self.step_mean,
                initial_centre=self.nfpf.dynamics.mu0, generator=generator,
            )  # fmt: skip
        return particle_filter(
            log_likelihood=log_lik,
            transition=transition,
            initial=initial,
            controls=obs.controls.float(),
            n_steps=obs.n_steps,
            n_particles=particles,
            proposal=prop,
            initial_proposal=init,
            generator=generator,
            differentiable=differentiable,
            keep_particles=keep,
        )

    def new_modules(self) -> list[nn.Module]:
        """The modules CNFPF adds to NFPF."""
        return [self.proposal] + ([self.flow_dynamics] if self.flow_dynamics is not None else [])


def _optimizer(model: CNFPFModel) -> torch.optim.Optimizer:
    """Adam: the new modules at lr, the used NFPF parts (flow, dynamics) at lr * model_lr."""
    cfg = model.cfg
    groups = [{"params": [p for m in model.new_modules() for p in m.parameters()], "lr": cfg.lr}]
    model.nfpf.requires_grad_(not cfg.freeze_model)
    if not cfg.freeze_model and cfg.model_lr > 0:
        used = list(model.nfpf.flow.parameters()) + list(model.nfpf.dynamics.parameters())
        groups.append({"params": [p for p in used if p.requires_grad], "lr": cfg.lr * cfg.model_lr})
    return torch.optim.Adam(groups)


def _step(
    model: CNFPFModel, opt: torch.optim.Optimizer, batch: Observations, gen: torch.Generator
) -> tuple[float, float] | None:
    """One gradient step; (loss, train bpd), or None when skipped (non-finite)."""
    opt.zero_grad(set_to_none=True)
    try:
        res = model.evidence(
            batch, particles=model.cfg.particles, generator=gen, differentiable=True
        )
    except WorkError:
        return None
    k, dims = batch.n_steps, model.nfpf.flow.n_dims
    loss = -res.log_evidence.mean() / (k * dims)
    if not torch.isfinite(loss):
        return None
    loss.backward()
    params = [p for g in opt.param_groups for p in g["params"]]
    if not torch.isfinite(nn.utils.clip_grad_norm_(params, model.cfg.grad_clip)):
        opt.zero_grad(set_to_none=True)
        return None
    opt.step()
    return float(loss.detach()), bits_per_dim(res.log_evidence.detach(), k, dims)


@torch.no_grad()
def validate(model: CNFPFModel, val: SplitData) -> dict[str, float]:
    """Validation bits/dim and mean ESS of the PF with the proposal and of the bootstrap PF."""
    cfg = model.cfg
    length = min(cfg.val_length, int(val.lengths.max()))
    segs = val.segments(length)
    obs = Observations(segs.images[: cfg.val_segments], segs.controls[: cfg.val_segments])
    out = {}
    for name, use in (("", True), ("_bootstrap", False)):
        gen = torch.Generator().manual_seed(cfg.seed + 7)
        try:
            res = model.evidence(obs, particles=cfg.particles, generator=gen, proposal=use)
        except WorkError:  # a segment with zero likelihood everywhere: record NaN, go on
            out[f"val_bpd{name}"] = out[f"val_ess{name}"] = math.nan
            continue
        out[f"val_bpd{name}"] = bits_per_dim(res.log_evidence, length, model.nfpf.flow.n_dims)
        out[f"val_ess{name}"] = float(res.ess.mean())
    return out


def _save(path: Path, model: CNFPFModel, opt: Any, epoch: int, gen: Any, checksum: str) -> None:
    state = {
        "epoch": epoch,
        "history": model.history,
        "optimizer": opt.state_dict(),
        "generator": gen.get_state(),
        "flow_active": model.nfpf.flow.active,
    }
    config = {
        "cnfpf": asdict(model.cfg),
        "nfpf": asdict(model.nfpf.cfg),
        "image_shape": list(model.nfpf.image_shape),
    }
    tensors = dict(model.state_dict())
    save_checkpoint(path, kind=KIND, tensors=tensors, config=config, dataset_checksum=checksum,
                    state=state)  # fmt: skip


def _build(config: dict[str, Any], source: Path) -> CNFPFModel:
    """An untrained CNFPFModel of a checkpoint's config (`source` names the file in errors)."""
    shape = tuple(int(s) for s in config["image_shape"])
    nfpf_cfg = config_from_dict(NFPFConfig, config["nfpf"], source=source)
    nfpf = NFPFModel(nfpf_cfg, shape)  # type: ignore[arg-type]
    return CNFPFModel(config_from_dict(CNFPFConfig, config["cnfpf"], source=source), nfpf)


def load_cnfpf(path: Path, device: str = "cpu") -> tuple[CNFPFModel, dict[str, Any]]:
    """Rebuild a trained CNFPF model from a checkpoint: returns (model, training state)."""
    ckpt = load_checkpoint(path, kind=KIND)
    try:
        model = _build(ckpt.config, path)
        model.load_state_dict(ckpt.tensors)
    except (KeyError, TypeError, RuntimeError, ValueError) as exc:
        raise UsageError(f"{path}: checkpoint does not match the CNFPF model ({exc})") from None
    model.nfpf.flow.active = bool(ckpt.state.get("flow_active", True))
    model.history = list(ckpt.state.get("history", []))
    return model.to(device).eval(), dict(ckpt.state, dataset_checksum=ckpt.dataset_checksum)


def _initial_model(
    train: SplitData, val: SplitData, cfg: CNFPFConfig, init: Path | None, out: Path | None,
    resume: bool, device: str, progress: bool, checksum: str,
) -> CNFPFModel:  # fmt: skip
    """The NFPF model from ``init`` (an NFPF checkpoint) or from a short train_nfpf run."""
    if init is not None:
        nfpf, state = load_nfpf(Path(init), device)
        if checksum and state["dataset_checksum"] and state["dataset_checksum"] != checksum:
            raise UsageError(f"{init}: NFPF checkpoint was trained on another dataset")
    else:
        side = None if out is None else out.with_name(out.stem + ".nfpf" + out.suffix)
        nfpf = train_nfpf(
            train, val, cfg.nfpf_config(), out=side, resume=resume, device=device,
            progress=progress, dataset_checksum=checksum,
        )  # fmt: skip
    return CNFPFModel(cfg, nfpf).to(device)


def train_cnfpf(
    train: SplitData,
    val: SplitData,
    cfg: CNFPFConfig,
    *,
    dataset_checksum: str,
    out: Path | None,
    resume: bool,
    device: str,
    progress: bool,
    init_checkpoint: Path | None = None,
) -> CNFPFModel:
    """Train a CNFPF model; checkpoint to ``out`` after every epoch (resumable).

    Arguments:
        train, val: splits (val only for validation bits/dim and ESS, a diagnostic).
        cfg: settings. dataset_checksum: sha256 of the dataset, recorded in ``out``.
        out: checkpoint file or None. resume: continue from ``out`` (same settings and data).
        device: torch device. progress: show train_nfpf's progress bar during pre-training.
        init_checkpoint: an NFPF checkpoint to start from instead of pre-training.

    Returns:
        the trained model (eval mode); ``model.history`` has one dict per epoch (loss,
        train_bpd, val_bpd, val_ess, val_bpd_bootstrap, val_ess_bootstrap, frames_per_s, skipped).

    Raises:
        WorkError: ``max_bad_steps`` consecutive non-finite steps. UsageError: bad settings or
        a checkpoint that does not match.
    """
    cfg.validate()
    torch.set_flush_denormal(True)
    train = train.without_states()
    out = None if out is None else Path(out)
    gen = torch.Generator().manual_seed(cfg.seed + 1000)
    start = 0
    if resume and out is not None and out.exists():
        model, state = load_cnfpf(out, device)
        same = {k: v for k, v in asdict(model.cfg).items() if k != "epochs"}
        if same != {k: v for k, v in asdict(cfg).items() if k != "epochs"} or (
            state["dataset_checksum"] != dataset_checksum
        ):
            raise UsageError(f"{out}: checkpoint has other settings or dataset; cannot resume")
        model.cfg = cfg
        opt = _optimizer(model)
        opt.load_state_dict(state["optimizer"])
        gen.set_state(state["generator"])
        start = int(state["epoch"])
    else:
        model = _initial_model(
            train, val, cfg, init_checkpoint, out, resume, device, progress, dataset_checksum
        )
        opt = _optimizer(model)
    bad = 0  # consecutive skipped steps, across epochs
    for epoch in range(start, cfg.epochs):
        model.train()
        losses, bpds, skipped, frames, t0 = [], [], 0, 0, time.perf_counter()
        for i, batch in enumerate(train.windows(cfg.window, cfg.batch, generator=gen)):
            got = _step(model, opt, batch, gen)
            if got is None:
                skipped, bad = skipped + 1, bad + 1
                warnings.warn(
                    f"cnfpf: epoch {epoch + 1} step {i + 1}: non-finite loss or gradient, "
                    "step skipped",
                    RuntimeWarning,
                    stacklevel=2,
                )
                if bad >= cfg.max_bad_steps:
                    raise WorkError(
                        f"cnfpf: training diverged: {bad} consecutive non-finite steps at "
                        f"epoch {epoch + 1}; try a lower lr"
                    )
                continue
            bad = 0
            losses.append(got[0])
            bpds.append(got[1])
            frames += batch.n_traj * batch.n_steps
        model.eval()
        rec = {
            "epoch": epoch + 1,
            "loss": float(np.mean(losses)) if losses else math.nan,
            "train_bpd": float(np.mean(bpds)) if bpds else math.nan,
            "frames_per_s": frames / (time.perf_counter() - t0),
            "skipped": skipped,
            **validate(model, val),
        }
        model.history.append(rec)
        LOG.info("cnfpf: " + " ".join(f"{k} {v:.4g}" for k, v in rec.items()))
        if out is not None:
            _save(out, model, opt, epoch + 1, gen, dataset_checksum)
    return model.eval()
