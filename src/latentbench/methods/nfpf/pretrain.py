"""NFPF's staged start (`pretrain="ae-kf"`): the dynamics and mu_phi from an autoencoder.

The Kalman VAE / NF-DPF recipe (issue 14, idea 3), before the particle-filter training:

1. an `ae-kf` (a spatial-broadcast autoencoder, whose 2-d code holds the cart position and the
   pole angle, and an EM-fitted linear-Gaussian model of its codes) is trained on the same
   train split for `ae_epochs` epochs, or loaded from `ae_checkpoint`;
2. every train episode's codes are Kalman-smoothed under that model: x_hat_t (d = 2 code_dim);
3. coordinates x' = V^T x, with Q = V diag(q) V^T, so that NFPF's diagonal Q is exact;
4. NFPF's dynamics <- (A', B', drift', diag(q)) in those coordinates, the x_0 prior <- the
   mean and per-dimension variance of the smoothed x_hat' over all train frames,
   and, with `base_input="position"`, mu_phi's input map <- the codes' observation map
   a = C V x' + c;
5. mu_phi <- least squares of the flow outputs z_t of the train frames (Glow blocks at
   identity: the pre-scaled pixels) on x_hat'_t, `base_steps` steps of Adam, and the base
   sigma <- the per-dimension residual standard deviation (its maximum-likelihood value);
   with `code_noise=modes`, the position error S from the Laplace modes' scatter;
   with `dynamics="state"` and `dynamics_steps` > 0, the state network of A_psi(x), B_psi(x)
   (whose correction starts at zero, i.e. at the linear model of step 4) <- maximum likelihood
   of the smoothed latents' steps x_hat'_t -> x_hat'_{t+1} under step 4's diagonal Q,
   `dynamics_steps` steps of Adam (the report's state-dependent dynamics, fitted where the
   codes put the state rather than on the PF bound, which wrecked the staged start: docs/nfpf.md);
6. with `flow_steps` > 0, the Glow blocks are released and trained with mu_phi (but its input
   map), sigma and S by maximum likelihood of the train frames given their smoothed latents,
   log p(y_t | x_hat'_t): a conditional density fit with the latent held where the codes put
   it, so the flow can sharpen the image density without taking the state out of it.

Only images and controls are used (the autoencoder and its model see no states). A missing
frame (the dropout task) is never fitted: the autoencoder skips it (ae-kf's training), the
smoother fills its latent from its neighbours, and stages 5-6 draw observed frames only.
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from latentbench import kalman
from latentbench.checkpoint import Checkpoint, config_from_dict, load_checkpoint
from latentbench.config import config_identity
from latentbench.datatypes import SplitData
from latentbench.dequant import dequantize
from latentbench.errors import UsageError
from latentbench.methods.ae_kf.config import AEKFConfig
from latentbench.methods.ae_kf.model import AEKF, encode_split
from latentbench.methods.nfpf.config import GRAD_CLIP, Q_MIN, NFPFConfig
from latentbench.methods.nfpf.model import NFPFModel
from latentbench.model_cache import train_shared
from latentbench.registry import get_class
from latentbench.training import (
    Generators,
    RunFiles,
    Trainer,
    fit,
    load_with,
    train_with,
)

__all__ = ["ae_config_of", "pretrain_from_ae_kf", "smoothed_codes_state"]

LOG = logging.getLogger("latentbench.nfpf")
_BATCH = 256  # frames at a time of the sigma and position-noise fits (no gradient)
STAGE_CHUNK = 500  # steps of a staged fit between two checkpoints


def ae_config_of(cfg: NFPFConfig) -> AEKFConfig:
    """The autoencoder the staged recipe uses: `ae_checkpoint`'s, or ae-kf's defaults with
    code_dim = latent_dim / 2, `ae_epochs`, `ae_finetune_epochs`, `ae_whiten` and the seed,
    unfloored (its dynamics start from the codes' model as EM fits it; the ae-kf row shares
    this model)."""
    if cfg.ae_checkpoint:
        path = Path(cfg.ae_checkpoint)
        ckpt = load_checkpoint(path, kind="ae-kf")
        return config_from_dict(AEKFConfig, ckpt.config["method"], source=path)
    return AEKFConfig(
        code_dim=cfg.latent_dim // 2,
        epochs=cfg.ae_epochs,
        finetune_epochs=cfg.ae_finetune_epochs,
        whiten=cfg.ae_whiten,
        seed=cfg.seed,
    ).unfloored()


def _autoencoder(
    train: SplitData, val: SplitData, cfg: NFPFConfig, device: torch.device, run: RunFiles
) -> AEKF:
    """Stage 1: the trained ae-kf (loaded from `ae_checkpoint`, or trained here; in a compare,
    shared with the ae-kf row of the same seed and settings through `run.cache_dir`)."""
    code_dim = cfg.latent_dim // 2
    trainer_class = get_class("ae-kf").trainer_class  # ae-kf's own training, by its record
    assert trainer_class is not None
    if cfg.ae_checkpoint:
        model, _ = load_with(trainer_class, Path(cfg.ae_checkpoint), str(device))
        assert isinstance(model, AEKF)
        if model.cfg.code_dim != code_dim:
            raise UsageError(
                f"nfpf: {cfg.ae_checkpoint} has code_dim {model.cfg.code_dim}; latent_dim "
                f"{cfg.latent_dim} needs {code_dim}"
            )
        return model
    if run.cache_dir is not None:  # a compare: the same model as the ae-kf row of this seed
        model, _, _, _ = train_shared(
            trainer_class, train.without_states(), val.without_states(), ae_config_of(cfg),
            run.cache_dir, device=str(device),
        )  # fmt: skip
        assert isinstance(model, AEKF)
        return model
    trainer = train_with(
        trainer_class,
        train.without_states(),
        val.without_states(),
        ae_config_of(cfg),
        device=str(device),
        out=_stage_path(run.out, "ae"),
        resume=run.resume,
        progress=run.progress,
        dataset_checksum=run.dataset_checksum,
    )
    assert isinstance(trainer.model, AEKF)
    return trainer.model


def smoothed_codes_state(
    ae: AEKF, train: SplitData, device: torch.device
) -> tuple[np.ndarray, kalman.LGSSMParams]:
    """Codes of every train episode, Kalman-smoothed under the ae-kf's model of them.

    Returns:
        the smoothed latent of every train frame, (F, d) float64 in frame order (a missing
        frame's from its neighbours' codes), and the model.
    """
    params = ae.lgssm()
    codes = encode_split(ae, train, device)
    lengths = np.array([len(a) for a in codes])
    y = kalman.pad(np.concatenate(codes), lengths)
    u = kalman.pad(train.controls.double().numpy(), lengths)
    seen = None if train.observed is None else kalman.pad(train.observed.numpy(), lengths)
    filtered = kalman.kalman_filter(params, y, u, lengths, observed=seen)
    smoothed = kalman.rts_smoother(params, filtered, lengths, observed=seen)
    return kalman.unpad(smoothed.means, lengths), params


def _set_dynamics(model: Any, params: kalman.LGSSMParams, states: np.ndarray) -> np.ndarray:
    """Copy the codes' model into NFPF's dynamics in coordinates where Q is diagonal.

    The process noise variances are bounded below by `Q_MIN` (and twice the dynamics' floor).
    The x_0 prior is the spread of the smoothed states `states` (F, d) over all train frames,
    not the model's own (mu_0, P_0): training windows and test segments start anywhere in an
    episode, and a particle filter, unlike the Kalman filter, cannot recover from a prior that
    excludes the truth when the dynamics are nearly deterministic.

    Returns:
        V (d, d), orthogonal: NFPF's latent is x' = V^T x.
    """
    q, v = np.linalg.eigh(0.5 * (params.Q + params.Q.T))
    dyn = model.dynamics
    floor = dyn.q_floor

    def t(a: np.ndarray) -> Tensor:
        return torch.as_tensor(a, dtype=dyn.A_raw.dtype, device=dyn.A_raw.device)

    def softplus_inv(x: np.ndarray) -> np.ndarray:
        x = np.maximum(x, 1e-8)
        return x + np.log(-np.expm1(-x))

    with torch.no_grad():
        dyn.A_raw.copy_(t(v.T @ params.A @ v))
        dyn.B_raw.copy_(t(v.T @ params.B))
        dyn.drift.copy_(t(v.T @ params.drift_or_zero()))
        q = np.maximum(q, max(2 * floor, Q_MIN))
        dyn.q_raw.copy_(t(softplus_inv(q - floor)))
        rotated = states @ v
        dyn.mu0.copy_(t(rotated.mean(0)))
        s0 = rotated.var(0)
        dyn.s0_raw.copy_(t(softplus_inv(np.sqrt(np.maximum(s0 - floor, floor)))))
    return v


def _set_code_proposal(model: Any, ae: AEKF, params: kalman.LGSSMParams, v: np.ndarray) -> None:
    """The "codes" proposal <- the autoencoder and its code model a = C V x' + c + N(0, R)."""
    model.ae.load_state_dict(ae.state_dict())
    dev = model.code_C.device
    with torch.no_grad():
        model.code_C.copy_(torch.as_tensor(params.C @ v, dtype=torch.float32, device=dev))
        model.code_c.copy_(torch.as_tensor(params.c, dtype=torch.float32, device=dev))
        r = torch.as_tensor(np.maximum(params.R_diag - 1e-4, 1e-6), dtype=torch.float32)
        model.code_r_raw.copy_((r + torch.log(-torch.expm1(-r))).to(dev))


@dataclass
class StageConfig:
    """Settings of one staged fit, as the shared loop reads them (`latentbench.training.fit`):
    `steps` Adam steps of `batch` random train frames at `lr` on a cosine to 0, in epochs of
    `STAGE_CHUNK` steps (a checkpoint after each); `parent` is a digest of the NFPF settings,
    so that a stage resumes only into the run it belongs to."""

    steps: int
    batch: int
    lr: float
    grad_clip: float
    parent: str
    epochs: int = 1

    def __post_init__(self) -> None:
        self.epochs = max(1, math.ceil(self.steps / STAGE_CHUNK))


class StageTrainer(Trainer):
    """A staged fit of NFPF's model on the train frames given their smoothed latents, on the
    NFPF run's own random streams (`fit(..., generators=)`).

    Arguments:
        model: the NFPF model. train: the train split. states: (F, d) smoothed latents of its
            frames, float32 on the model's device. cfg: the stage's settings.
    """

    flush_denormal = True
    model: NFPFModel

    def __init__(
        self, model: NFPFModel, train: SplitData, states: Tensor, cfg: StageConfig
    ) -> None:
        self.model, self.train, self.states, self.config = model, train, states, cfg
        self.device = states.device
        self.grad_clip = cfg.grad_clip
        self.seen = train.observed_frames()
        self.pool = self.seen  # the frames `batches` draws from
        self.params: list[Tensor] = []

    def build(self, checkpoint: Checkpoint | None) -> None:
        """Adam over the stage's parameters (`stage_parameters`)."""
        self.params = self.stage_parameters()
        self.optimizer = torch.optim.Adam(self.params, lr=self.config.lr)

    def stage_parameters(self) -> list[Tensor]:
        """The parameters this stage fits."""
        raise NotImplementedError

    def steps_per_epoch(self) -> int:
        return min(self.config.steps, STAGE_CHUNK)

    def batches(self, epoch: int, gens: Generators) -> Iterator[Tensor]:
        """Indices (batch,) of random frames of `pool` (observed train frames unless a stage
        sets another), a fresh draw per step."""
        for _ in range(min(STAGE_CHUNK, self.config.steps - epoch * STAGE_CHUNK)):
            pick = torch.randint(len(self.pool), (self.config.batch,), generator=gens.data)
            yield self.pool[pick]

    def to_device(self, batch: Tensor) -> Tensor:
        return batch  # indices into the CPU frames; `loss` moves the frames it reads

    def frames(self, batch: Tensor) -> int:
        return int(batch.numel())

    def lr_factor(self, progress: float) -> float:
        """Cosine from 1 at the first step towards 0 at `steps`."""
        step = round(progress * self.config.epochs * STAGE_CHUNK)
        return 0.5 * (1 + math.cos(math.pi * step / self.config.steps))

    def clip_parameters(self) -> Iterable[Tensor]:
        return self.params

    def checkpoint_config(self) -> dict[str, Any]:
        return {"method": asdict(self.config)}


class BaseFit(StageTrainer):
    """Stage 5: least squares of the flow outputs on mu_phi(smoothed latents); `finish` sets the
    base sigma to the residual standard deviation per dimension (`mse`: its mean square)."""

    kind = "nfpf-base"
    mse = math.nan

    def stage_parameters(self) -> list[Tensor]:
        return list(self.model.flow.base.decoder.parameters())

    def loss(
        self, batch: Tensor, *, epoch: int, frac: float, gens: Generators
    ) -> tuple[Tensor, dict[str, float]]:
        flow = self.model.flow
        with torch.no_grad():
            z, _ = flow.encode(dequantize(self.train.images[batch].to(self.device), gens.noise))
        return (flow.base.decoder(self.states[batch]) - z).square().mean(), {}

    @torch.no_grad()
    def finish(self, gens: Generators) -> None:
        base, flow, n = self.model.flow.base, self.model.flow, len(self.seen)
        total = torch.zeros(flow.n_dims, device=self.device)
        for a in range(0, n, _BATCH):
            idx = self.seen[a : a + _BATCH]
            z, _ = flow.encode(dequantize(self.train.images[idx].to(self.device), gens.noise))
            total += (base.decoder(self.states[idx]) - z).square().sum(0)
        var = total / n
        base.set_sigma(var.sqrt())
        self.mse = float(var.mean())

    def extra_state(self) -> dict[str, Any]:
        return {"mse": self.mse}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.mse = float(state.get("mse", math.nan))


class DynamicsFit(StageTrainer):
    """Stage 5, `dynamics="state"`: the state network of A_psi(x), B_psi(x) by maximum likelihood
    of the smoothed latents' steps, sum_j (x_{t+1,j} - f(x_t, u_t)_j)^2 / q_j over random pairs
    of consecutive train frames (missing ones too: the smoother filled their latents); Q, the
    global matrices and the drift stay at the codes' model. `finish` sets `step_nll` (the mean
    of that sum over every pair) and `linear_step_nll` (the same with the network off)."""

    kind = "nfpf-dynamics"
    step_nll = math.nan
    linear_step_nll = math.nan

    def __init__(
        self, model: NFPFModel, train: SplitData, states: Tensor, cfg: StageConfig
    ) -> None:
        super().__init__(model, train, states, cfg)
        last = train.starts + train.lengths - 1
        keep = torch.ones(train.n_frames, dtype=torch.bool)
        keep[last[train.lengths > 0]] = False
        self.pool = torch.nonzero(keep)[:, 0]  # t with a successor t + 1 in its episode

    def stage_parameters(self) -> list[Tensor]:
        net = self.model.dynamics.net
        if net is None:
            raise UsageError("nfpf: dynamics_steps fits the state network of dynamics=state")
        return list(net.parameters())

    def _step_nll(self, t: Tensor, *, linear: bool = False) -> Tensor:
        """(len(t),) sum_j (x_{t+1,j} - f(x_t, u_t)_j)^2 / q_j (f linear: the global model)."""
        dyn = self.model.dynamics
        x, nxt = self.states[t], self.states[t + 1]
        u = self.train.controls[t].to(self.device, x.dtype)
        if linear:
            A, B = dyn.matrices()
            mean = x @ A.T + u @ B.T + (0 if dyn.drift is None else dyn.drift)
        else:
            mean = dyn.mean(x[:, None], u)[:, 0]
        return ((nxt - mean).square() / dyn.q_var().detach()).sum(-1)

    def loss(
        self, batch: Tensor, *, epoch: int, frac: float, gens: Generators
    ) -> tuple[Tensor, dict[str, float]]:
        return self._step_nll(batch).mean(), {}

    @torch.no_grad()
    def finish(self, gens: Generators) -> None:
        n = len(self.pool)
        chunks = [self.pool[a : a + _BATCH] for a in range(0, n, _BATCH)]
        self.step_nll = float(sum(self._step_nll(c).sum() for c in chunks) / n)
        self.linear_step_nll = float(sum(self._step_nll(c, linear=True).sum() for c in chunks) / n)

    def extra_state(self) -> dict[str, Any]:
        return {"step_nll": self.step_nll, "linear_step_nll": self.linear_step_nll}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.step_nll = float(state.get("step_nll", math.nan))
        self.linear_step_nll = float(state.get("linear_step_nll", math.nan))


class FlowFit(StageTrainer):
    """Stage 6: the Glow blocks released, maximum likelihood of the train frames given their
    smoothed latents over the blocks, mu_phi after its input map, sigma and the position noise;
    logs bits/dim (of the dequantized frames) per step (`bpd`: all of them)."""

    kind = "nfpf-flow"

    def __init__(
        self, model: NFPFModel, train: SplitData, states: Tensor, cfg: StageConfig
    ) -> None:
        super().__init__(model, train, states, cfg)
        self.bpd: list[float] = []

    def stage_parameters(self) -> list[Tensor]:
        flow, base = self.model.flow, self.model.flow.base
        flow.active = True
        position = (
            {id(p) for p in base.decoder[0].parameters()}
            if self.model.cfg.base_input == "position"
            else set()
        )
        return [p for p in flow.parameters() if p.requires_grad and id(p) not in position]

    def loss(
        self, batch: Tensor, *, epoch: int, frac: float, gens: Generators
    ) -> tuple[Tensor, dict[str, float]]:
        flow = self.model.flow
        y = dequantize(self.train.images[batch].to(self.device), gens.noise)
        log_p = flow.log_prob(y, self.states[batch][:, None])[:, 0]
        loss = -log_p.mean() / flow.n_dims
        bpd = (loss.item() + math.log(256)) / math.log(2)  # nats on [0,1]^D -> bits on 0..255
        self.bpd.append(bpd)
        return loss, {"bpd": bpd}

    def extra_state(self) -> dict[str, Any]:
        return {"bpd": list(self.bpd)}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.bpd = [float(v) for v in state.get("bpd", [])]


def _stage_path(out: Path | None, kind: str) -> Path | None:
    """The checkpoint of stage `kind` beside the NFPF checkpoint `out` (None: none)."""
    return None if out is None else out.with_name(f"{out.stem}.{kind}{out.suffix}")


def _run_stage(stage: StageTrainer, run: RunFiles, gens: Generators) -> None:
    """`fit` the stage on the NFPF run's streams, checkpointed beside the run's checkpoint."""
    with torch.enable_grad():
        fit(
            stage, out=_stage_path(run.out, stage.kind), resume=run.resume,
            progress=run.progress, dataset_checksum=run.dataset_checksum, generators=gens,
        )  # fmt: skip


@torch.no_grad()
def _fit_position_noise(
    model: Any,
    train: SplitData,
    states: Tensor,
    generator: torch.Generator,
    data_generator: torch.Generator,
    frames: int = 2048,
) -> np.ndarray:
    """`code_noise=modes`: S <- the scatter of the Laplace modes of log p(y | p) (from the
    autoencoder's codes) around the smoothed positions, less the modes' own Laplace covariance,
    on `frames` random train frames; returns S (k, k).

    Moment matching: if p* - p_hat ~ N(0, S + H^-1), S = E[(p* - p_hat)(p* - p_hat)^T] - E[H^-1]
    (eigenvalues clipped at 1e-8). Unsupervised: the positions are the codes' smoothed ones.
    """
    base, flow = model.flow.base, model.flow
    seen = train.observed_frames()
    idx = seen[torch.randperm(len(seen), generator=data_generator)[:frames]].sort().values
    outer, lap = [], []
    for a in range(0, len(idx), _BATCH):
        sub = idx[a : a + _BATCH]
        y = dequantize(train.images[sub].to(states.device), generator)
        z, _ = flow.encode(y)
        mode, cov = model.laplace(z, model.ae.encode(y[None])[0])
        err = mode - base.decoder[0](states[sub])
        outer.append(err[:, :, None] * err[:, None, :])
        lap.append(cov)
    s = (torch.cat(outer).mean(0) - torch.cat(lap).mean(0)).double().cpu().numpy()
    w, v = np.linalg.eigh(0.5 * (s + s.T))
    s = (v * np.maximum(w, 1e-8)) @ v.T
    base.position_chol.copy_(torch.as_tensor(np.linalg.cholesky(s), dtype=base.position_chol.dtype))
    return s


def pretrain_from_ae_kf(
    model: Any,
    train: SplitData,
    val: SplitData,
    cfg: NFPFConfig,
    *,
    gens: Generators,
    run: RunFiles,
) -> dict[str, float]:
    """Stages 1-6 of the module docstring on an untrained `NFPFModel` (flow at identity).

    Arguments:
        model: the NFPF model, pre-scaling already initialized. train, val: splits (images and
            controls are used; val only by the autoencoder's validation error).
        cfg: NFPF settings (`latent_dim`, `ae_epochs`, `ae_checkpoint`, the stages' budgets,
            `seed`).
        gens: the NFPF run's random streams (dequantization noise, batch order).
        run: the NFPF run's files: the autoencoder and each fit checkpoint beside its
            checkpoint and resume with it.

    Returns:
        numbers to log: the mu_phi regression's residual mean square (`base_mse`), the state
        dynamics' step NLL against the linear model's, the position noise's mean std and the
        flow fit's first and last 50 steps' bits/dim, where they ran.
    """
    if model.flow.active:
        raise UsageError("nfpf: recipe=staged needs flow_warmup >= 1 (Glow blocks at identity)")
    device = next(model.parameters()).device
    generator, data_generator = gens.noise, gens.data
    ae = _autoencoder(train, val, cfg, device, run)
    states_np, params = smoothed_codes_state(ae, train, device)
    v = _set_dynamics(model, params, states_np)
    states = torch.as_tensor(states_np @ v, dtype=torch.float32, device=device)  # x' = V^T x
    position = model.flow.base.decoder[0]
    if cfg.base_input == "position":
        assert isinstance(position, nn.Linear)
        with torch.no_grad():
            position.weight.copy_(torch.as_tensor(params.C @ v, dtype=torch.float32))
            position.bias.copy_(torch.as_tensor(params.c, dtype=torch.float32))
    if cfg.proposal == "codes":  # the proposal encodes frames with this autoencoder
        _set_code_proposal(model, ae, params, v)
    parent = hashlib.sha256(repr(sorted(config_identity(cfg).items())).encode()).hexdigest()[:16]

    def stage(steps: int, batch: int, clip: float) -> StageConfig:
        return StageConfig(steps, batch, cfg.pretrain_lr, clip, parent)

    # the regression is not clipped (a least-squares fit), the flow fit as NFPF's PF training
    base = BaseFit(model, train, states, stage(cfg.base_steps, cfg.base_batch, 0.0))
    _run_stage(base, run, gens)
    LOG.info("nfpf: staged: mu_phi regression residual %.4f per dimension", base.mse)
    out = {"base_mse": base.mse}
    if cfg.dynamics == "state" and cfg.dynamics_steps > 0:
        dyn = DynamicsFit(model, train, states, stage(cfg.dynamics_steps, cfg.base_batch, 0.0))
        _run_stage(dyn, run, gens)
        LOG.info(
            "nfpf: staged: state dynamics step NLL %.3f (linear %.3f) per pair",
            dyn.step_nll, dyn.linear_step_nll,
        )  # fmt: skip
        out["dynamics_step_nll"], out["linear_step_nll"] = dyn.step_nll, dyn.linear_step_nll
    if cfg.position_noise:
        s = _fit_position_noise(model, train, states, generator, data_generator)
        LOG.info("nfpf: staged: position noise std %s", np.sqrt(np.diag(s)))
        out["position_noise_std"] = float(np.sqrt(np.diag(s)).mean())
    if cfg.flow_steps > 0:
        flow = FlowFit(model, train, states, stage(cfg.flow_steps, cfg.flow_batch, GRAD_CLIP))
        _run_stage(flow, run, gens)
        first, last = float(np.mean(flow.bpd[:50])), float(np.mean(flow.bpd[-50:]))
        LOG.info("nfpf: staged: flow %.3f -> %.3f bits/dim given the codes", first, last)
        out["flow_bpd_start"], out["flow_bpd"] = first, last
    return out
