"""The supervised image ceiling: the true state read out of a few frames by regression.

An oracle of a new kind: it is fitted on the TRAIN split's true states (the harness gives it
those and nothing else: `needs_train_states = True`; val, probe and test states are withheld) and
outputs its predicted 4-d state as its latent (on a task whose probe targets are not the state,
such as the swing-up task's (x, x_dot, cos theta, sin theta, theta_dot), the harness gives it
those targets as the train "states", and it predicts them). What it scores is what the frames
themselves show about the state, with no dynamics and no filtering: a learned filter that
integrates the known controls should beat it on the velocities.

Features of frame t (`frames` = 1, 2 or 3): y_t, then y_t - y_{t-1}, then y_{t-1} - y_{t-2}
(floats in [0, 1]); at the start of an episode or trajectory the first frame stands in for its
missing predecessors. Each feature group is divided by its pixel standard deviation (the root
of its mean per-pixel variance) over the train frames, so that `ridge` penalizes frames and
differences alike.

- `model=ridge`: ridge regression on the flattened features in closed form (float64 normal
  equations, D * frames <= 3072 unknowns per state), penalty `ridge` relative to the mean
  feature variance; the intercept is not penalized.
- `model=cnn` (default): three stride-2 4x4 convolutions (16, 32, 32 channels, ELU) and an MLP
  (128 hidden, ELU) on the feature groups as channels, trained with MSE on standardized states,
  Adam, for `epochs` epochs or `max_steps` gradient steps, whichever comes first.

No dynamics (predict None, dynamics_matrices None) and no covariances (a residual covariance
measured on the train frames it was fitted to would be overconfident on test).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import torch
from torch import Tensor, nn

from latentbench.checkpoint import Checkpoint
from latentbench.config import option
from latentbench.errors import UsageError, WorkError
from latentbench.estimators.base import (
    Estimator,
    FilterOutput,
    Observations,
    ParamSpec,
    ParamValue,
)
from latentbench.models.encoders import FrameEncoder
from latentbench.online import PrefixOnline
from latentbench.torch_settings import seeded
from latentbench.training import Generators, Trainer, fit

if TYPE_CHECKING:
    from latentbench.data import SplitData

__all__ = ["ReadoutEstimator", "readout_cnn", "CNNConfig", "frame_features", "fit_ridge"]

_CHUNK = 2048


def frame_features(images: Tensor, prev: Tensor, frames: int) -> Tensor:
    """Feature groups of every frame: (F, frames, C, H, W) float32.

    Arguments:
        images: (F, C, H, W) uint8 frames.
        prev: (F,) index of each frame's predecessor (a first frame is its own).
        frames: 1 (y_t), 2 (+ y_t - y_t-1) or 3 (+ y_t-1 - y_t-2).
    """
    y = images.float().div_(255.0)
    groups = [y]
    if frames >= 2:
        y1 = y[prev]
        groups.append(y - y1)
        if frames >= 3:
            groups.append(y1 - y[prev[prev]])
    return torch.stack(groups, 1)


def fit_ridge(x: Tensor, y: Tensor, ridge: float) -> tuple[Tensor, Tensor]:
    """Ridge least squares y ~ x W + b in float64 via the normal equations.

    Minimizes mean |y - x W - b|^2 + ridge * v |W|^2, v the mean variance of the columns of x
    (so `ridge` is relative to the feature scale); b is not penalized.

    Arguments:
        x: (F, p) features (any float dtype); y: (F, k) targets.

    Returns:
        W (p, k) and b (k,), float64.
    """
    n = x.shape[0]
    x_mean = torch.zeros(x.shape[1], dtype=torch.float64)
    for a in range(0, n, _CHUNK):
        x_mean += x[a : a + _CHUNK].double().sum(0)
    x_mean /= n
    y64 = y.double()
    y_mean = y64.mean(0)
    gram = torch.zeros(x.shape[1], x.shape[1], dtype=torch.float64)
    xty = torch.zeros(x.shape[1], y.shape[1], dtype=torch.float64)
    for a in range(0, n, _CHUNK):
        xc = x[a : a + _CHUNK].double() - x_mean
        gram += xc.T @ xc
        xty += xc.T @ (y64[a : a + _CHUNK] - y_mean)
    gram /= n
    xty /= n
    pen = float(ridge) * float(torch.diagonal(gram).mean())
    w = torch.linalg.solve(gram + pen * torch.eye(x.shape[1], dtype=torch.float64), xty)
    return w, y_mean - x_mean @ w


@dataclass
class CNNConfig:
    """Training budget of the readout CNN (the fields the shared loop reads, too)."""

    epochs: int = option(40, "passes over the train frames")
    max_steps: int = option(6000, "cap on gradient steps (0 = none)")
    lr: float = option(1e-3, "Adam learning rate")
    batch: int = option(64, "frames per step")
    seed: int = option(0, "seed of initialization and batch order")


def readout_cnn(in_channels: int, size: tuple[int, int], out_dim: int = 4) -> nn.Module:
    """The shared frame encoder as the readout CNN: three stride-2 4x4 convolutions (16, 32, 32
    channels, ELU) and an MLP (128) to the S = `out_dim` targets: (B, G, H, W) -> (B, S)."""
    return FrameEncoder(
        (in_channels, *size), out_dim, conv=(16, 32, 32), kernel=4, hidden=(128,), activation="elu"
    )


class _CNNTrainer(Trainer):
    """The readout CNN's part of the shared training loop: MSE on standardized states."""

    kind = "readout"
    shared_generator = True  # one CPU stream for the batch order

    def __init__(self, x: Tensor, target: Tensor, cfg: CNNConfig, device: torch.device) -> None:
        self.x, self.target, self.config, self.device = x, target, cfg, device
        self.noise_seed = self.data_seed = cfg.seed
        self._steps = 0

    def build(self, checkpoint: Checkpoint | None) -> None:
        with seeded(self.config.seed):
            self.model = readout_cnn(
                self.x.shape[1],
                tuple(self.x.shape[2:]),  # type: ignore[arg-type]
                self.target.shape[1],
            ).to(self.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.config.lr)

    def steps_per_epoch(self) -> int:
        return math.ceil(len(self.x) / self.config.batch)

    def batches(self, epoch: int, gens: Generators) -> Iterator[tuple[Tensor, Tensor]]:
        """One shuffled epoch of (x, target), stopping at `max_steps` steps in all."""
        order = torch.randperm(len(self.x), generator=gens.data)
        cap = self.config.max_steps
        for a in range(0, len(self.x), self.config.batch):
            if cap and self._steps >= cap:
                return
            self._steps += 1
            idx = order[a : a + self.config.batch]
            yield self.x[idx], self.target[idx]

    def to_device(self, batch: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        return batch[0].to(self.device), batch[1].to(self.device)

    def frames(self, batch: tuple[Tensor, Tensor]) -> int:
        return len(batch[0])

    def loss(
        self, batch: tuple[Tensor, Tensor], *, epoch: int, frac: float, gens: Generators
    ) -> tuple[Tensor, dict[str, float]]:
        return nn.functional.mse_loss(self.model(batch[0]), batch[1]), {}


class ReadoutEstimator(Estimator):
    """Supervised regression of the true state from frames (fitted on train states only)."""

    standard_cost_s: ClassVar[float | None] = 77.0  # published standard fit_s

    name: ClassVar[str] = "readout"
    description: ClassVar[str] = "the ceiling: the state regressed on 1-3 frames"
    needs_train_states: ClassVar[bool] = True
    params: ClassVar[dict[str, ParamSpec]] = {
        "model": ParamSpec("cnn", "regressor: cnn or ridge", choices=("cnn", "ridge")),
        "frames": ParamSpec(
            3, "1 = y_t; 2 = + y_t - y_t-1; 3 = + y_t-1 - y_t-2", choices=(1, 2, 3)
        ),
        "ridge": ParamSpec(1e-3, "ridge penalty relative to the mean feature variance (ridge)"),
        "epochs": ParamSpec(40, "CNN epochs over the train frames (cnn)"),
        "max_steps": ParamSpec(6000, "cap on CNN gradient steps, 0 = none (cnn)"),
        "lr": ParamSpec(1e-3, "CNN Adam learning rate (cnn)"),
        "batch": ParamSpec(64, "CNN batch size (cnn)"),
    }

    def __init__(self, **params: ParamValue) -> None:
        super().__init__(**params)
        for key in ("epochs", "batch"):
            if int(self.hparams[key]) < 1:
                raise UsageError(f"parameter {key} of method 'readout' must be at least 1")
        if int(self.hparams["max_steps"]) < 0:
            raise UsageError("parameter max_steps of method 'readout' must be >= 0")
        if not float(self.hparams["ridge"]) >= 0:
            raise UsageError("parameter ridge of method 'readout' must be >= 0")
        if not float(self.hparams["lr"]) > 0:
            raise UsageError("parameter lr of method 'readout' must be positive")
        self._scale: Tensor | None = None  # (frames,) RMS of each feature group
        self._fit_shape = torch.Size(())  # (frames, C, H, W) of the fit features
        self._ridge: tuple[Tensor, Tensor] | None = None
        self._cnn: nn.Module | None = None
        self._target: tuple[Tensor, Tensor] | None = None  # state mean, std
        self._feat_mean: Tensor | None = None  # (frames, C) for the CNN input
        self.losses: list[float] = []

    @property
    def _frames(self) -> int:
        return int(self.hparams["frames"])

    def fit(self, train: SplitData, val: SplitData, *, seed: int, device: str) -> None:
        """Regress the train split's true states on the train frames' features.

        Arguments:
            train: the train split WITH states (F, S): the state, or the task's probe targets.
            val: unused (its states are withheld).
            seed: seeds the CNN's initialization and batch order.
            device: where the CNN trains.
        """
        if train.states is None:
            raise UsageError("method 'readout' needs the train split's true states")
        self.device = torch.device(device)
        feats = frame_features(train.images, train.predecessors(), self._frames)
        states = train.states.double()
        if train.observed is not None:  # fitted on the frames seen
            feats, states = feats[train.observed], states[train.observed]
        # (frames,) each group's pixel std (root of the mean per-pixel variance)
        scale = feats.var(0).mean((1, 2, 3)).sqrt().clamp_min(1e-8)
        self._scale, self._fit_shape = scale, feats.shape[1:]
        feats = feats / scale.view(1, -1, 1, 1, 1)
        if self.hparams["model"] == "ridge":
            self._ridge = fit_ridge(feats.flatten(1), states, float(self.hparams["ridge"]))
        else:
            self._fit_cnn(feats, states, int(seed))

    def _fit_cnn(self, feats: Tensor, states: Tensor, seed: int) -> None:
        f, g, c, h, w = feats.shape
        x = feats.reshape(f, g * c, h, w)
        self._feat_mean = x.mean((0, 2, 3)).view(1, -1, 1, 1)
        x = x - self._feat_mean
        mean, std = states.mean(0), states.std(0).clamp_min(1e-8)
        self._target = (mean, std)
        target = ((states - mean) / std).float()
        cfg = CNNConfig(
            epochs=int(self.hparams["epochs"]),
            max_steps=int(self.hparams["max_steps"]),
            lr=float(self.hparams["lr"]),
            batch=int(self.hparams["batch"]),
            seed=seed,
        )
        trainer = _CNNTrainer(x, target, cfg, self.device)
        fit(trainer)
        self.losses = [h["loss"] for h in trainer.history if "loss" in h]
        if not self.losses or not all(math.isfinite(v) for v in self.losses):
            raise WorkError("readout CNN training diverged (non-finite loss)")
        self._cnn = trainer.model

    def filter(self, obs: Observations, *, seed: int) -> FilterOutput:
        """Predicted states (or targets) as the latent: means (N, T, S) float64; nothing else.

        The first frame of each trajectory stands in for its missing predecessors, the last
        observed frame for a missing one; a missing frame's reading is the last observed one's
        (the readout has no dynamics to predict with).
        """
        if self._scale is None:
            raise WorkError("method 'readout' used before fit")
        n, t_total = obs.n_traj, obs.n_steps
        images = obs.images.flatten(0, 1)
        feats = frame_features(images, obs.predecessors(), self._frames)
        if feats.shape[1:] != self._fit_shape:
            raise UsageError(
                f"readout was fitted on frames {tuple(self._fit_shape[1:])}, got "
                f"{tuple(feats.shape[2:])}"
            )
        feats = feats / self._scale.view(1, -1, 1, 1, 1)
        if self._ridge is not None:
            w, b = self._ridge
            out = torch.cat([feats[s].flatten(1).double() @ w + b for s in _slices(feats.shape[0])])
        else:
            out = self._predict_cnn(feats)
        out = out.view(n, t_total, -1)
        if obs.observed is not None:  # a missing frame: the last observed frame's reading
            out = torch.gather(out, 1, obs.last_seen()[..., None].expand_as(out))
        return FilterOutput(means=out)

    @torch.no_grad()
    def _predict_cnn(self, feats: Tensor) -> Tensor:
        if self._cnn is None or self._target is None or self._feat_mean is None:
            raise WorkError("method 'readout' used before fit")
        f, g, c, h, w = feats.shape
        x = feats.reshape(f, g * c, h, w) - self._feat_mean
        mean, std = self._target
        outs = [self._cnn(x[s].to(self.device)).cpu().double() for s in _slices(f)]
        empty = torch.zeros(0, len(mean), dtype=torch.float64)
        return (torch.cat(outs) if outs else empty) * std + mean

    def online(self, seed: int) -> PrefixOnline:
        """The readout of each frame window as it comes (exact; the window is at most 3 frames,
        so each step reads only those)."""
        return PrefixOnline(self, seed, window=self._frames)

    def extra_columns(self) -> dict[str, ParamValue]:
        """readout_train_loss: the CNN's last-epoch train MSE (standardized states)."""
        return {"readout_train_loss": self.losses[-1]} if self.losses else {}


def _slices(n: int) -> list[slice]:
    return [slice(a, min(a + _CHUNK, n)) for a in range(0, n, _CHUNK)]
