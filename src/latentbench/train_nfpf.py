"""Training of the NFPF model (normalizing-flow observation model + linear latent dynamics).

One library function, `train_nfpf`, used by `latentbench train nfpf` and by the estimator. Each
step draws windows of `window` frames across episodes and maximizes the differentiable
particle-filter estimate of log p(y_k:k+K | u) (nats on [0, 1]^D, dequantized images), divided
by K*D, minus `ctrb_weight` times the controllability penalty. Only images and controls are
used; true states are read only by the validation probe, a diagnostic printed in the log.

What makes it learn (docs/nfpf.md has the experiments):
- ``proposal="encoder"`` (default): the PF bound is computed with an amortized proposal
  q(x_t | y_t, x_{t-1}, u_{t-1}) (an MLP on the pre-scaled pixels and the particle). The weights
  carry p(y|x) p(x|x_prev) / q, so this is still an unbiased estimate of p(y | u) and its log a
  lower bound (FIVO / variational SMC). ``"bootstrap"`` uses the dynamics as proposal (the
  naive variant). The estimator filters with the bootstrap PF either way.
- curriculum: the first `flow_warmup` epochs hold the Glow blocks at identity (a Gaussian on
  standardized pixels); then the blocks are released, starting from an exact identity.
- tempering: the Gaussian term of log p(y|x) is scaled by beta, annealed linearly from
  `beta_start` to 1 over the first `beta_epochs` epochs; a floor on the base sigma.
- resampling gradient: ancestor indices are computed from detached weights and the gradient
  flows through the resampled particle values only (see `latentbench.filtering`).
- stability: actnorm / pre-scaling initialized on a real batch, gradient clipping; a step with a
  non-finite loss or gradient is skipped with a warning, `max_bad_steps` in a row is a WorkError.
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
from latentbench.filtering import particle_filter
from latentbench.models.dynamics import LinearDynamics
from latentbench.models.flow import ImageFlow, dequantize

__all__ = ["KIND", "NFPFConfig", "NFPFModel", "train_nfpf", "load_nfpf", "bits_per_dim"]

KIND = "nfpf"
LOG = logging.getLogger("latentbench.nfpf")
_LOG256 = math.log(256.0)


@dataclass
class NFPFConfig:
    """Settings of the NFPF model and its training (`latentbench train nfpf`)."""

    epochs: int = 30  #: passes over the train windows
    window: int = 16  #: frames per training window (K)
    batch: int = 16  #: windows per step
    particles: int = 16  #: particles of the training particle filter
    latent_dim: int = 4  #: d, the latent dimension
    lr: float = 2e-3  #: Adam learning rate
    flow_lr: float = 0.3  #: learning-rate factor of the Glow blocks
    scale_lr: float = 10.0  #: learning-rate factor of the noise scales (base sigma, Q, Sigma_0)
    seed: int = 0  #: seed of initialization, window order, dequantization and PF noise
    proposal: str = "encoder"  #: training PF proposal: encoder (learned) or bootstrap
    flow_warmup: int = 10  #: epochs with the Glow blocks held at identity (0: flow from start)
    beta_start: float = 0.3  #: initial likelihood temperature (1 disables tempering)
    beta_epochs: int = 8  #: epochs to anneal beta linearly to 1
    levels: int = 2  #: multiscale levels of the flow
    blocks: int = 2  #: Glow blocks per level
    hidden_channels: int = 32  #: width of the coupling networks
    prescale: str = "affine"  #: affine (per-channel standardization) or logit pre-scaling
    decoder_width: int = 256  #: width of the mu_phi MLP (hidden layers width/2, width)
    sigma: str = "diag"  #: base covariance: diag (learned), scalar (learned) or fixed
    sigma_init: float = 0.5  #: initial base sigma (standardized units)
    sigma_floor: float = 0.02  #: lower bound of the base sigma
    dynamics: str = "global"  #: (A, B) global or state-dependent
    constraint: str = "none"  #: A constraint: none, frobenius or spectral
    spectral_margin: float = 0.0  #: spectral constraint bounds ||A||_2 by 1 - margin
    ctrb_weight: float = 0.0  #: weight of the controllability penalty
    q_init: float = 0.01  #: initial diagonal of the process noise Q
    a_init: str = "identity"  #: initial A: identity, or integrator (second-order blocks)
    encoder_width: int = 256  #: width of the proposal encoder
    proposal_std: float = 0.7  #: initial standard deviation of the learned proposal
    proposal_frames: int = 1  #: proposal input: frame t (1), or frame t and y_t - y_{t-1} (2)
    grad_clip: float = 10.0  #: max gradient norm
    max_bad_steps: int = 20  #: consecutive non-finite steps before the run stops
    val_length: int = 50  #: frames per validation segment
    val_segments: int = 16  #: validation segments used each epoch (at most)
    val_particles: int = 128  #: bootstrap particles of the validation filter

    def validate(self) -> None:
        """Raise UsageError naming the first impossible setting."""
        if self.proposal_frames not in (1, 2):
            raise UsageError(f"nfpf: proposal_frames must be 1 or 2, got {self.proposal_frames}")
        for name in ("epochs", "window", "batch", "particles", "latent_dim", "val_particles"):
            if getattr(self, name) < 1:
                raise UsageError(f"nfpf: {name} must be at least 1, got {getattr(self, name)}")
        choices = {
            "proposal": ("encoder", "bootstrap"),
            "prescale": ("affine", "logit"),
            "sigma": ("diag", "scalar", "fixed"),
            "dynamics": ("global", "state"),
            "constraint": ("none", "frobenius", "spectral"),
            "a_init": ("identity", "integrator"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise UsageError(f"nfpf: {name} must be one of {', '.join(allowed)}")
        if self.lr <= 0 or not 0 < self.beta_start <= 1 or self.sigma_init <= self.sigma_floor:
            raise UsageError("nfpf: need lr > 0, 0 < beta_start <= 1, sigma_init > sigma_floor")


def bits_per_dim(log_evidence: Tensor, n_frames: int, n_dims: int) -> float:
    """bpd = -(log Z - T D log 256) / (T D ln 2), averaged over trajectories: log_evidence (N,)."""
    td = n_frames * n_dims
    return float(-(log_evidence.mean() - td * _LOG256) / (td * math.log(2.0)))


class _Proposal:
    """q(x_t | y_t, x_{t-1}, u_{t-1}) and q(x_0 | y_0) over precomputed frame features."""

    def __init__(self, model: NFPFModel, feats: Tensor, generator: torch.Generator) -> None:
        self.model, self.feats, self.generator = model, feats, generator

    def _draw(self, out: Tensor, base: Tensor) -> tuple[Tensor, Tensor]:
        d = base.shape[-1]
        mean, std = base + out[..., :d], nn.functional.softplus(out[..., d:]) + 1e-3
        eps = torch.randn(
            mean.shape, generator=self.generator, dtype=mean.dtype, device=mean.device
        )
        log_q = -0.5 * (eps.square() + 2 * std.log() + math.log(2 * math.pi)).sum(-1)
        return mean + std * eps, log_q

    def sample(self, x_prev: Tensor, u_prev: Tensor, t: int) -> tuple[Tensor, Tensor]:
        """x_prev (N, M, d), u_prev (N, c) -> x_t (N, M, d), log q (N, M)."""
        n, m, _ = x_prev.shape
        h = self.feats[:, t, None].expand(n, m, -1)
        u = u_prev[:, None].expand(n, m, -1).to(x_prev.dtype)
        out = self.model.step_net(torch.cat([h, x_prev, u], -1))
        return self._draw(out, self.model.dynamics.mean(x_prev, u_prev))


class _InitialProposal(_Proposal):
    def sample(self, n: int, m: int) -> tuple[Tensor, Tensor]:  # type: ignore[override]
        """-> x_0 (n, m, d), log q (n, m)."""
        out = self.model.init_net(self.feats[:, 0, None].expand(n, m, -1))
        return self._draw(out, torch.zeros(n, m, self.model.cfg.latent_dim, device=out.device))


class NFPFModel(nn.Module):
    """The NFPF model: `flow` (observation model), `dynamics`, and the training proposal."""

    def __init__(self, cfg: NFPFConfig, image_shape: tuple[int, int, int]) -> None:
        super().__init__()
        self.cfg, self.image_shape = cfg, image_shape
        self.history: list[dict[str, float]] = []  # filled by train_nfpf, one dict per epoch
        w = cfg.decoder_width
        self.flow = ImageFlow(
            image_shape,
            cfg.latent_dim,
            levels=cfg.levels,
            blocks=cfg.blocks,
            hidden_channels=cfg.hidden_channels,
            prescale=cfg.prescale,
            decoder_hidden=(w // 2, w),
            sigma=cfg.sigma,
            sigma_init=cfg.sigma_init,
            sigma_floor=cfg.sigma_floor,
        )
        self.dynamics = LinearDynamics(
            cfg.latent_dim,
            1,
            mode=cfg.dynamics,
            constraint=cfg.constraint,
            spectral_margin=cfg.spectral_margin,
            q_init=cfg.q_init,
            a_init=cfg.a_init,
        )
        d, e, f = cfg.latent_dim, cfg.encoder_width, 64
        self.features = nn.Sequential(
            nn.Flatten(),
            nn.Linear(math.prod(image_shape) * (2 if cfg.proposal_frames == 2 else 1), e),
            nn.SiLU(),
            nn.Linear(e, f),
            nn.SiLU(),
        )
        self.step_net = nn.Sequential(
            nn.Linear(f + d + 1, e // 2), nn.SiLU(), nn.Linear(e // 2, 2 * d)
        )
        self.init_net = nn.Sequential(nn.Linear(f, e // 2), nn.SiLU(), nn.Linear(e // 2, 2 * d))
        with torch.no_grad():  # start the proposal narrow: its scale learns slowly under Adam
            for net in (self.step_net, self.init_net):
                last = net[-1]
                assert isinstance(last, nn.Linear)
                last.weight[d:].mul_(0.1)
                last.bias[d:].fill_(math.log(math.expm1(cfg.proposal_std)))
        if cfg.flow_warmup > 0:
            self.flow.reset_to_identity()
            self.flow.active = False

    def encode_frames(self, y: Tensor) -> tuple[Tensor, Tensor]:
        """Run g^-1 once per frame: y (N, T, C, H, W) in [0, 1] -> z (N, T, D), log-det (N, T)."""
        n, t = y.shape[:2]
        z, log_det = self.flow.encode(y.flatten(0, 1))
        return z.reshape(n, t, -1), log_det.reshape(n, t)

    def evidence(
        self,
        obs: Observations,
        *,
        particles: int,
        generator: torch.Generator,
        proposal: bool,
        beta: float = 1.0,
        differentiable: bool = False,
        keep: bool = False,
    ) -> Any:
        """Particle-filter estimate of log p(y_0:T-1 | u) (nats on [0, 1]^D).

        Arguments:
            obs: images (N, T, C, H, W) uint8 and controls (N, T, 1).
            particles: M. proposal: use the learned proposal (else bootstrap).
            beta: tempering of the Gaussian term. differentiable: keep the autograd graph.

        Returns:
            the `PFResult` (log_evidence (N,), means (N, T, d), ...).
        """
        y = dequantize(obs.images, generator)
        z, log_det = self.encode_frames(y)
        base = self.flow.base

        def log_lik(x: Tensor, t: int) -> Tensor:
            return beta * base.log_prob(z[:, t], x) + log_det[:, t, None]

        prop = init = None
        if proposal:
            v = self.flow.prescale.inverse(y.flatten(0, 1))[0].reshape(y.shape)
            if self.cfg.proposal_frames == 2:  # the frame difference carries the velocities
                diff = torch.cat([torch.zeros_like(v[:, :1]), v[:, 1:] - v[:, :-1]], 1)
                v = torch.cat([v, diff], 2)
            feats = self.features(v.flatten(0, 1)).reshape(*y.shape[:2], -1)
            prop, init = _Proposal(self, feats, generator), _InitialProposal(self, feats, generator)
        return particle_filter(
            log_likelihood=log_lik,
            transition=self.dynamics.transition(generator),
            initial=self.dynamics.initial(generator),
            controls=obs.controls.float(),
            n_steps=obs.n_steps,
            n_particles=particles,
            proposal=prop,
            initial_proposal=init,
            generator=generator,
            differentiable=differentiable,
            keep_particles=keep,
        )


def _beta(cfg: NFPFConfig, epoch: int, frac: float) -> float:
    """Likelihood temperature at (fractional) epoch `epoch + frac`."""
    if cfg.beta_epochs <= 0:
        return 1.0
    return min(1.0, cfg.beta_start + (1 - cfg.beta_start) * (epoch + frac) / cfg.beta_epochs)


def _set_flow_active(model: NFPFModel, epoch: int) -> None:
    """Release the Glow blocks once the curriculum warm-up is over."""
    if not model.flow.active and epoch >= model.cfg.flow_warmup:
        model.flow.active = True
        LOG.info("nfpf: epoch %d: Glow blocks released (starting from identity)", epoch + 1)


def _optimizer(model: NFPFModel, cfg: NFPFConfig) -> torch.optim.Optimizer:
    """Adam with three groups: the Glow blocks, the noise scales, and everything else."""
    flow = list(model.flow.blocks.parameters())
    scales = [model.flow.base.sigma_raw, model.dynamics.q_raw, model.dynamics.s0_raw]
    special = {id(p) for p in flow + scales}
    rest = [p for p in model.parameters() if id(p) not in special]
    return torch.optim.Adam(
        [
            {"params": rest, "lr": cfg.lr},
            {"params": flow, "lr": cfg.lr * cfg.flow_lr},
            {"params": [p for p in scales if p.requires_grad], "lr": cfg.lr * cfg.scale_lr},
        ]
    )


def _step(
    model: NFPFModel,
    opt: torch.optim.Optimizer,
    batch: Observations,
    beta: float,
    gen: torch.Generator,
) -> tuple[float, float] | None:
    """One gradient step; returns (loss, train bpd) or None when it was skipped (non-finite)."""
    cfg = model.cfg
    opt.zero_grad(set_to_none=True)
    try:
        res = model.evidence(
            batch,
            particles=cfg.particles,
            generator=gen,
            beta=beta,
            proposal=cfg.proposal == "encoder",
            differentiable=True,
        )
    except WorkError:
        return None
    k, dims = batch.n_steps, model.flow.n_dims
    loss = -res.log_evidence.mean() / (k * dims)
    if cfg.ctrb_weight > 0:
        loss = loss + cfg.ctrb_weight * model.dynamics.controllability_penalty()
    if not torch.isfinite(loss):
        return None
    loss.backward()
    norm = nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    if not torch.isfinite(norm):
        opt.zero_grad(set_to_none=True)
        return None
    opt.step()
    return float(loss.detach()), bits_per_dim(res.log_evidence.detach(), k, dims)


@torch.no_grad()
def validate(model: NFPFModel, val: SplitData, cfg: NFPFConfig) -> dict[str, float]:
    """Validation bits/dim of the bootstrap PF and of the PF with the learned proposal (M =
    `particles`), and (diagnostic only, never a training signal) an in-sample probe R^2 of the
    bootstrap means on val states."""
    length = min(cfg.val_length, int(val.lengths.max()))
    segs = val.segments(length)
    idx = slice(0, cfg.val_segments)
    obs = Observations(images=segs.images[idx], controls=segs.controls[idx])
    dev = next(model.parameters()).device
    obs = Observations(images=obs.images.to(dev), controls=obs.controls.to(dev))
    gen = torch.Generator(device=dev).manual_seed(cfg.seed + 7)
    res = model.evidence(obs, particles=cfg.val_particles, generator=gen, proposal=False)
    enc = model.evidence(obs, particles=cfg.particles, generator=gen, proposal=True)
    out = {
        "val_bpd": bits_per_dim(res.log_evidence, length, model.flow.n_dims),
        "val_bpd_encoder": bits_per_dim(enc.log_evidence, length, model.flow.n_dims),
    }
    if segs.states is not None and length > 5:
        m = res.means[:, 5:].reshape(-1, cfg.latent_dim).double().cpu().numpy()
        s = segs.states[idx][:, 5:].reshape(-1, 4).numpy()
        feats = np.c_[m, np.ones(len(m))]
        coef = np.linalg.lstsq(feats, s, rcond=None)[0]
        r2 = 1 - ((feats @ coef - s) ** 2).mean(0) / s.var(0).clip(1e-12)
        out.update(
            {
                f"val_probe_r2_{k}": float(v)
                for k, v in zip(("x", "x_dot", "theta", "theta_dot"), r2, strict=True)
            }
        )
    return out


def _bar(enabled: bool, total: int, done: int) -> Any:
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    prog = Progress(
        TextColumn("nfpf"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("{task.fields[info]}"),
        TimeRemainingColumn(),
        disable=not enabled,
        transient=False,
    )
    return prog, prog.add_task("nfpf", total=total, completed=done, info="")


def _resumable(cfg: dict[str, Any]) -> dict[str, Any]:
    """The settings a resumed run must share with its checkpoint (all but `epochs`)."""
    return {k: v for k, v in cfg.items() if k != "epochs"}


def _save(
    path: Path,
    model: NFPFModel,
    opt: torch.optim.Optimizer,
    epoch: int,
    history: list[dict[str, float]],
    gens: tuple[torch.Generator, torch.Generator],
    checksum: str,
) -> None:
    state = {
        "epoch": epoch,
        "history": history,
        "optimizer": opt.state_dict(),
        "generator": gens[0].get_state(),
        "window_generator": gens[1].get_state(),
        "flow_active": model.flow.active,
    }
    save_checkpoint(
        path,
        kind=KIND,
        tensors=dict(model.state_dict()),
        config={"nfpf": asdict(model.cfg), "image_shape": list(model.image_shape)},
        dataset_checksum=checksum,
        state=state,
    )


def load_nfpf(path: Path, device: str = "cpu") -> tuple[NFPFModel, dict[str, Any]]:
    """Rebuild a trained model from a checkpoint: returns (model, training state)."""
    ckpt = load_checkpoint(path, kind=KIND)
    try:
        cfg = config_from_dict(NFPFConfig, ckpt.config["nfpf"], source=path)
        shape = tuple(int(s) for s in ckpt.config["image_shape"])
        model = NFPFModel(cfg, shape)  # type: ignore[arg-type]
        model.load_state_dict(ckpt.tensors)
    except (KeyError, TypeError, RuntimeError, ValueError) as exc:
        raise UsageError(f"{path}: checkpoint does not match the NFPF model ({exc})") from None
    model.flow.active = bool(ckpt.state.get("flow_active", True))
    state = dict(ckpt.state, dataset_checksum=ckpt.dataset_checksum)
    return model.to(device).eval(), state


def train_nfpf(
    train: SplitData,
    val: SplitData,
    cfg: NFPFConfig,
    *,
    out: Path | None = None,
    resume: bool = False,
    device: str = "cpu",
    progress: bool = False,
    dataset_checksum: str = "",
) -> NFPFModel:
    """Train an NFPF model; checkpoint to `out` after every epoch (resumable).

    Arguments:
        train, val: splits (val only for validation bits/dim and the diagnostic probe).
        cfg: settings. out: checkpoint file, or None. resume: continue from `out`.
        device: torch device. progress: show a rich progress bar.
        dataset_checksum: sha256 of the dataset, recorded in (and checked against) `out`.

    Returns:
        the trained model (eval mode); its training history is `model.history`, one dict per
        epoch with loss, train_bpd, val_bpd, frames_per_s, beta, skipped (and val_probe_r2_*).

    Raises:
        WorkError: `max_bad_steps` consecutive non-finite steps. UsageError: bad settings or a
        checkpoint that does not match.
    """
    cfg.validate()
    torch.set_flush_denormal(True)  # tiny resampling weights give denormal gradients: 10x slower
    train, shape = train.without_states(), tuple(int(s) for s in train.images.shape[1:])
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = NFPFModel(cfg, shape).to(device)  # type: ignore[arg-type]
    gen = torch.Generator(device=device).manual_seed(cfg.seed)  # model noise
    win_gen = torch.Generator().manual_seed(cfg.seed)  # window cuts and order (CPU)
    opt = _optimizer(model, cfg)
    start, history = 0, []
    if resume and out is not None and Path(out).exists():
        ckpt = load_checkpoint(out, kind=KIND)
        if (
            _resumable(ckpt.config.get("nfpf", {})) != _resumable(asdict(cfg))
            or ckpt.dataset_checksum != dataset_checksum
        ):
            raise UsageError(f"{out}: checkpoint has other settings or dataset; cannot resume")
        model.load_state_dict(ckpt.tensors)
        opt.load_state_dict(ckpt.state["optimizer"])
        gen.set_state(ckpt.state["generator"])
        win_gen.set_state(ckpt.state["window_generator"])
        model.flow.active = bool(ckpt.state["flow_active"])
        start, history = int(ckpt.state["epoch"]), list(ckpt.state["history"])
    else:
        first = next(train.windows(cfg.window, 64, generator=torch.Generator().manual_seed(0)))
        model.flow.initialize(dequantize(first.images.to(device), gen).flatten(0, 1))
    n_batches = math.ceil(len(train.window_starts(cfg.window)) / cfg.batch)
    prog, task = _bar(progress, cfg.epochs * n_batches, start * n_batches)
    with prog:
        for epoch in range(start, cfg.epochs):
            model.train()
            _set_flow_active(model, epoch)
            losses, bpds, skipped, bad, frames, t0 = [], [], 0, 0, 0, time.perf_counter()
            for i, cpu_batch in enumerate(train.windows(cfg.window, cfg.batch, generator=win_gen)):
                batch = Observations(
                    images=cpu_batch.images.to(device), controls=cpu_batch.controls.to(device)
                )
                beta = _beta(cfg, epoch, i / n_batches)
                got = _step(model, opt, batch, beta, gen)
                if got is None:
                    skipped, bad = skipped + 1, bad + 1
                    warnings.warn(
                        f"nfpf: epoch {epoch + 1} step {i + 1}: non-finite loss or "
                        "gradient, step skipped",
                        RuntimeWarning,
                        stacklevel=2,
                    )
                    if bad >= cfg.max_bad_steps:
                        raise WorkError(
                            f"nfpf: training diverged: {bad} consecutive non-finite "
                            f"steps at epoch {epoch + 1}; try a lower lr"
                        )
                    continue
                bad = 0
                losses.append(got[0])
                bpds.append(got[1])
                frames += batch.n_traj * batch.n_steps
                fps = frames / (time.perf_counter() - t0)
                prog.update(
                    task,
                    advance=1,
                    info=f"loss {got[0]:.4f} bpd {got[1]:.3f} beta {beta:.2f} {fps:.0f} frames/s",
                )
            model.eval()
            rec = {
                "epoch": epoch + 1,
                "loss": float(np.mean(losses)) if losses else math.nan,
                "train_bpd": float(np.mean(bpds)) if bpds else math.nan,
                "beta": beta,
                "frames_per_s": frames / (time.perf_counter() - t0),
                "skipped": skipped,
                **validate(model, val, cfg),
                **model.dynamics.diagnostics(),
            }
            history.append(rec)
            LOG.info("nfpf: " + " ".join(f"{k} {v:.4g}" for k, v in rec.items()))
            if out is not None:
                _save(Path(out), model, opt, epoch + 1, history, (gen, win_gen), dataset_checksum)
    model.history = history
    return model.eval()
