"""Training of ae-kf: its `Trainer` for the shared loop (`latentbench.training`), in two stages.

1. The autoencoder: each step takes `batch` train frames (with their predecessors when
   `frames=2`) in a random order, encodes each to a code a_t and decodes it with the spatial
   broadcast decoder; the loss is the mean squared error on standardized pixels.
2. `finish`: the codes of every train episode are standardized and a linear-Gaussian
   state-space model with a second-order state x_t = [a_t, a_t - a_{t-1}] is fitted to them:

       x_t = A x_{t-1} + B u_{t-1} + drift + q_t,    a_t = C x_t + c + e_t,

   started by least squares (`latentbench.kalman.init_params` on the trimmed episodes, so that
   C = [I 0] and B drives the code velocity), then `em_iters` iterations of EM with Kalman
   smoothing (`latentbench.kalman.em_fit`) on the full episodes.

Optionally (`finetune_epochs` > 0) the last epochs train the autoencoder jointly: the model of
the codes is fitted as in `finish` when they begin and then held fixed, and each step adds to
the reconstruction error of its random frames `w_kf` times the negative Kalman log-likelihood
per code value (`code_nll`) of batch // window random windows of `window` frames (encoded only)
and `w_norm` times a penalty keeping the batch's codes standardized (else shrinking them would
raise their likelihood). Windows are drawn besides the frames, not instead of them: batches of
a few windows of correlated frames made the reconstruction 3 times worse on the dot system.
`finish` refits the model of the codes afterwards.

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
from latentbench.methods.ae_kf.model import AEKF
from latentbench.metrics import fit_probe, r2_per_dim
from latentbench.training import Generators, Trainer, cosine_factor, fit, load_trained, seeded

__all__ = [
    "KIND",
    "AEKFTrainer",
    "train_ae_kf",
    "load_ae_kf",
    "encode_split",
    "fit_code_ssm",
    "init_code_ssm",
    "code_nll",
]

KIND = "ae-kf"
_CHUNK = 512  # frames encoded at a time outside training
_VAL_FRAMES = 1024  # val frames of the per-epoch reconstruction error
_LR_FLOOR = 0.02  # the cosine schedule ends at this fraction of lr


def _previous_index(split: SplitData) -> Tensor:
    """(F,) index of each frame's predecessor; an episode's first frame is its own."""
    prev = torch.arange(split.n_frames) - 1
    prev[split.starts] = split.starts
    return prev


def _frames(split: SplitData, idx: Tensor, prev: Tensor, frames: int) -> Observations:
    """Frames idx (B,) as Observations (B, frames, ...): [predecessor, frame] or [frame]."""
    cols = idx[:, None] if frames == 1 else torch.stack([prev[idx], idx], 1)
    return Observations(
        images=split.images[cols], controls=torch.zeros(cols.shape + (1,), dtype=torch.float32)
    )


def _window_starts(split: SplitData, window: int) -> Tensor:
    """First frames of every window of `window` frames that has a predecessor in its episode."""
    out = [
        torch.arange(a + 1, a + n - window + 1)
        for a, n in zip(split.starts.tolist(), split.lengths.tolist(), strict=True)
        if n > window
    ]
    return torch.cat(out) if out else torch.zeros(0, dtype=torch.long)


def _recon_loss(model: AEKF, images: Tensor) -> tuple[Tensor, Tensor]:
    """MSE on standardized pixels of the last frame of each (B, frames, C, H, W) float batch,
    and the codes (B, code_dim)."""
    cur = images[:, -1:]
    prev = images[:, 0] if images.shape[1] == 2 else None
    code = model.encode(cur, prev)
    return (model.decode(code) - model.standardize(cur)).pow(2).mean(), code[:, 0]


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


def init_code_ssm(
    codes: list[np.ndarray], controls: list[np.ndarray], *, r_floor: float
) -> kalman.LGSSMParams:
    """Second-order least-squares start of the state-space model of the codes.

    The state is x_t = [a_t, a_t - a_{t-1}]: on each episode without its first frame,
    `kalman.init_params` regresses x_t on [x_{t-1}, u_{t-1}, 1] (so the code rows and the
    velocity rows of A, B share the same acceleration model) and a_t on [x_t, 1] (C = [I 0],
    c = 0, exactly). The code noise, which that regression cannot see, starts at a sixth of the
    velocity residual variance (the variance of a second difference of white noise is 6 times
    its own), floored at `r_floor`.

    Arguments:
        codes: per episode (T_e, p) codes; controls: per episode (T_e, 1) controls.
        r_floor: lower bound of the code noise variances.

    Raises:
        UsageError: too few pairs of consecutive velocities to fit the model.
    """
    z, y, u, lengths = [], [], [], []
    for a, ctl in zip(codes, controls, strict=True):
        if len(a) < 3:
            continue
        z.append(np.concatenate([a[1:], a[1:] - a[:-1]], 1))
        y.append(a[1:])
        u.append(ctl[1:])
        lengths.append(len(a) - 1)
    p = codes[0].shape[1] if codes else 0
    n_pairs = sum(n - 1 for n in lengths)
    if n_pairs < 4 * (2 * p + 2):
        raise UsageError(
            f"ae-kf: the train split has {n_pairs} steps of code velocity; the state-space model "
            f"needs at least {4 * (2 * p + 2)} (more or longer episodes)"
        )
    params = kalman.init_params(
        np.concatenate(z), np.concatenate(y), np.concatenate(u), np.array(lengths), r_floor=r_floor
    )
    r = np.maximum(np.diag(params.Q)[p:] / 6.0, r_floor)
    return kalman.LGSSMParams(
        A=params.A,
        B=params.B,
        Q=params.Q + 1e-6 * np.eye(2 * p),
        C=params.C,
        c=params.c,
        R_diag=r,
        mu0=params.mu0,
        P0=params.P0,
        drift=params.drift,
    )


def fit_code_ssm(
    codes: list[np.ndarray], controls: list[np.ndarray], *, em_iters: int, r_floor: float
) -> tuple[kalman.LGSSMParams, list[float]]:
    """The state-space model of the codes: `init_code_ssm`, then `em_iters` EM iterations.

    Returns:
        the parameters and the total log-likelihood of the codes (nats) under the start and
        after each EM iteration (em_iters + 1 values, non-decreasing up to rounding).
    """
    params = init_code_ssm(codes, controls, r_floor=r_floor)
    y = np.concatenate(codes)
    u = np.concatenate(controls).astype(np.float64)
    lengths = np.array([len(a) for a in codes])
    return kalman.em_fit(params, y, u, lengths, iters=em_iters, r_floor=r_floor)


class KFTerms:
    """The fixed model of the codes that joint fine-tuning scores windows with (float64 tensors).

    Arguments:
        params: the model. prior_mean (d,), prior_cov (d, d): the distribution of the latent at
            a window's first frame (the spread of the filtered latent over the train frames).
    """

    def __init__(
        self, params: kalman.LGSSMParams, prior_mean: np.ndarray, prior_cov: np.ndarray
    ) -> None:
        def t(a: np.ndarray) -> Tensor:
            return torch.from_numpy(np.asarray(a, dtype=np.float64))

        self.a, self.b, self.q, self.cmat = t(params.A), t(params.B), t(params.Q), t(params.C)
        self.c, self.r, self.drift = t(params.c), t(params.R_diag), t(params.drift_or_zero())
        self.mean, self.cov = t(prior_mean), t(prior_cov)

    def to(self, device: torch.device) -> KFTerms:
        for k, v in vars(self).items():
            setattr(self, k, v.to(device))
        return self


def code_nll(kf: KFTerms, codes: Tensor, u: Tensor, skip: int = 2) -> Tensor:
    """Negative Kalman log-likelihood of windows of codes per code value, steps >= `skip`.

    Arguments:
        kf: the fixed model. codes: (B, K, p) codes; u: (B, K, 1) controls (u_t after frame t).
        skip: first steps whose likelihood is left out (the window's prior is broad).

    Returns:
        a scalar (float64), differentiable with respect to the codes.
    """
    y, u = codes.double(), u.double()
    n, k, p = y.shape
    mu = kf.mean.expand(n, -1)
    cov = kf.cov
    total = y.new_zeros(())
    for t in range(k):
        if t > 0:
            mu = mu @ kf.a.T + u[:, t - 1] @ kf.b.T + kf.drift
            cov = kf.a @ cov @ kf.a.T + kf.q
        s = kf.cmat @ cov @ kf.cmat.T + torch.diag(kf.r)
        chol = torch.linalg.cholesky(0.5 * (s + s.T))
        e = y[:, t] - mu @ kf.cmat.T - kf.c  # (B, p)
        w = torch.cholesky_solve(e[:, :, None], chol)[:, :, 0]  # S^-1 e
        if t >= skip:
            logdet = 2.0 * torch.log(torch.diagonal(chol)).sum()
            total = total + 0.5 * ((e * w).sum(1) + logdet + p * math.log(2 * math.pi)).sum()
        gain = cov @ kf.cmat.T  # P C^T; the update is mu + P C^T S^-1 e
        mu = mu + w @ gain.T
        cov = cov - gain @ torch.cholesky_solve(gain.T, chol)
    return total / (n * max(k - skip, 1) * p)


def _prior(
    params: kalman.LGSSMParams, codes: list[np.ndarray], controls: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of the filtered latent over all train frames (a window's prior)."""
    lengths = np.array([len(a) for a in codes])
    y = kalman.pad(np.concatenate(codes), lengths)
    u = kalman.pad(np.concatenate(controls), lengths)
    res = kalman.kalman_filter(params, y, u, lengths)
    means = kalman.unpad(res.means, lengths)
    covs = kalman.unpad(np.ascontiguousarray(res.covs), lengths)
    return means.mean(0), np.cov(means.T, bias=True) + covs.mean(0)


class AEKFTrainer(Trainer):
    """ae-kf's part of the shared training loop.

    Arguments:
        train, val: splits (true states, if present, are never used). cfg: settings.
        device: torch device.
    """

    kind = KIND
    model_class: type[AEKF] = AEKF  #: what `build` makes (a subclass's model may add buffers)
    shared_generator = True  # one CPU stream: pixel statistics and batch order
    # ELU's exp of large negative pre-activations underflows to denormal floats; without
    # flush-to-zero an epoch on the standard preset slowed from 90 s to 260 s as training went on
    flush_denormal = True

    def __init__(self, train: SplitData, val: SplitData, cfg: AEKFConfig, device: str) -> None:
        cfg.validate()
        if train.n_frames < cfg.batch:
            raise UsageError(
                f"{cfg.method}: the train split has {train.n_frames} frames, fewer than --batch "
                f"{cfg.batch}"
            )
        self.train, self.val = train.without_states(), val.without_states()
        # diagnostic only (never a training signal): the val frames' true positions
        self._val_states = None if val.states is None else val.states[:_VAL_FRAMES]
        self.config, self.device = cfg, torch.device(device)
        self.noise_seed = self.data_seed = cfg.seed
        self.image_shape = tuple(int(s) for s in train.images.shape[1:])
        self._prev = _previous_index(self.train)
        self.em_history: list[float] = []
        self.joint = False
        self._kf: KFTerms | None = None
        self.model: AEKF
        self._starts = _window_starts(self.train, cfg.window)
        if cfg.finetune_epochs and len(self._starts) == 0:
            raise UsageError(
                f"{cfg.method}: the train split has no episode of {cfg.window + 1} frames "
                "(--window)"
            )

    def build(self, checkpoint: Checkpoint | None) -> None:
        with seeded(self.config.seed):
            self.model = self.model_class(self.config, self.image_shape).to(self.device)  # type: ignore[arg-type]
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.config.lr)

    def initialize(self, gens: Generators) -> None:
        """Per-pixel mean and std of (at most 8192) train frames."""
        idx = torch.randperm(self.train.n_frames, generator=gens.data)[:8192]
        x = self.train.images[idx].float().div(255.0)
        self.model.pix_mean.copy_(x.mean(0))
        self.model.pix_scale.copy_(x.std(0) + self.config.pixel_eps)

    def steps_per_epoch(self) -> int:
        return math.ceil(self.train.n_frames / self.config.batch)

    def lr_factor(self, progress: float) -> float | None:
        return cosine_factor(progress, _LR_FLOOR) if self.config.lr_decay == "cosine" else None

    def start_epoch(self, epoch: int) -> None:
        """The first joint epoch fits the model of the codes that fine-tuning holds fixed."""
        self.joint = epoch >= self.config.epochs - self.config.finetune_epochs
        if self.joint and self._kf is None:
            codes, controls = self._fit_ssm()
            prior = _prior(self.model.lgssm(), codes, controls)
            self._kf = KFTerms(self.model.lgssm(), *prior).to(self.device)
            self.model.train()

    def batches(self, epoch: int, gens: Generators) -> Iterator[Observations]:
        order = torch.randperm(self.train.n_frames, generator=gens.data)
        for a in range(0, len(order), self.config.batch):
            yield _frames(
                self.train, order[a : a + self.config.batch], self._prev, self.config.frames
            )

    def loss(
        self, batch: Observations, *, epoch: int, frac: float, gens: Generators
    ) -> tuple[Tensor, dict[str, float]]:
        recon, codes = _recon_loss(self.model, batch.float_images(self.device))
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
        nll = code_nll(self._kf, wcodes, u).float()
        norm = (codes.mean(0).pow(2) + codes.var(0).log().pow(2)).sum()
        total = recon + cfg.w_kf * nll + cfg.w_norm * norm
        logged = {"recon": recon, "kf_nll": nll, "norm": norm}
        return total, {k: float(v.detach()) for k, v in logged.items()}

    @torch.no_grad()
    def end_epoch(self, epoch: int, gens: Generators) -> dict[str, float]:
        """Reconstruction error on (the first 1024) val frames; where val has states, the
        in-sample R^2 of an affine probe of their codes on x and theta (a diagnostic)."""
        n = min(self.val.n_frames, _VAL_FRAMES)
        if n == 0:
            return {}
        prev = _previous_index(self.val)
        total, codes = 0.0, []
        for a in range(0, n, 256):
            idx = torch.arange(a, min(a + 256, n))
            obs = _frames(self.val, idx, prev, self.config.frames)
            loss, code = _recon_loss(self.model, obs.float_images(self.device))
            total += float(loss) * len(idx)
            codes.append(code.double().cpu().numpy())
        out = {"val_mse": total / n}
        if self._val_states is not None:  # affine probe of the codes alone, in-sample on val
            z, s = np.concatenate(codes), self._val_states[:n].numpy()
            r2 = r2_per_dim(fit_probe(z, s).apply(z), s)
            out.update({"val_code_r2_x": float(r2[0]), "val_code_r2_theta": float(r2[2])})
        return out

    def finish(self, gens: Generators) -> None:
        """Standardize the codes and fit the state-space model on the encoded train episodes."""
        self._fit_ssm()

    @torch.no_grad()
    def _fit_ssm(self) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Standardize the codes, fit the model of them; returns the codes and controls."""
        model = self.model.eval()
        codes = encode_split(model, self.train, self.device)
        flat = torch.from_numpy(np.concatenate(codes))
        mean, std = flat.mean(0), flat.std(0)
        model.standardize_codes_(mean.float(), std.float())
        codes = [(a - mean.numpy()) / std.clamp(min=1e-8).numpy() for a in codes]
        controls = [
            self.train.episode(i).controls[0].double().numpy() for i in range(self.train.n_episodes)
        ]
        model.set_lgssm(self.fit_code_model(codes, controls))
        return codes, controls

    def fit_code_model(
        self, codes: list[np.ndarray], controls: list[np.ndarray]
    ) -> kalman.LGSSMParams:
        """The state-space model of the standardized codes (`fit_code_ssm`); sets em_history."""
        cfg = self.config
        params, self.em_history = fit_code_ssm(
            codes, controls, em_iters=cfg.em_iters, r_floor=cfg.r_floor
        )
        return params

    def extra_state(self) -> dict[str, Any]:
        """The EM log-likelihood history (nats, total over the train episodes)."""
        return {"em_log_lik": list(self.em_history)}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.em_history = [float(v) for v in state.get("em_log_lik", [])]

    def checkpoint_config(self) -> dict[str, Any]:
        return {"method": asdict(self.config), "image_shape": list(self.image_shape)}

    def summary(self) -> str:
        """The fitted A, B and the EM log-likelihood."""
        return ssm_summary(self.model, self.em_history, self.train.n_frames)


def ssm_summary(model: AEKF, em_history: list[float], n_frames: int) -> str:
    """A few lines: A, B, code noise and the EM log-likelihood per frame, start and end."""
    if not model.ssm_fitted:
        return "state-space model not fitted"
    params = model.lgssm()
    with np.printoptions(precision=4, suppress=True, linewidth=100):
        lines = ["state-space model of the codes (x = [a, a - a_prev]):"]
        lines += ["A =", *(f"  {row}" for row in params.A)]
        lines += [f"B^T = {params.B[:, 0]}", f"code noise R = {params.R_diag}"]
    if em_history:
        lines.append(
            f"EM: {len(em_history) - 1} iterations, log-likelihood per frame "
            f"{em_history[0] / n_frames:.4f} -> {em_history[-1] / n_frames:.4f} nats"
        )
    return "\n".join(lines)


def train_ae_kf(
    train: SplitData,
    val: SplitData,
    cfg: AEKFConfig,
    *,
    out: Path | None = None,
    resume: bool = False,
    device: str = "cpu",
    progress: bool = False,
    dataset_checksum: str = "",
) -> AEKFTrainer:
    """Train the autoencoder with the shared loop and fit the state-space model of its codes;
    returns the trainer (`.model`, `.history`, `.em_history`, `.summary()`)."""
    trainer = AEKFTrainer(train, val, cfg, device)
    fit(trainer, out=out, resume=resume, progress=progress, dataset_checksum=dataset_checksum)
    return trainer


def load_ae_kf(path: Path, device: str = "cpu") -> tuple[AEKF, Checkpoint]:
    """A trained model from its checkpoint: (model in eval mode on `device`, checkpoint)."""

    def build(ckpt: Checkpoint) -> AEKF:
        cfg = config_from_dict(AEKFConfig, ckpt.config["method"], source=path)
        shape = tuple(int(s) for s in ckpt.config["image_shape"])
        return AEKF(cfg, shape)  # type: ignore[arg-type]

    model, ckpt = load_trained(path, kind=KIND, build=build, device=device)
    assert isinstance(model, AEKF)
    if not model.ssm_fitted:
        raise UsageError(f"{path}: checkpoint has no fitted state-space model")
    return model, ckpt
