"""The floor: per-frame PCA of the images plus a linear one-step dynamics fit.

Every learned method should beat it. `fit` computes the top `components` principal directions
of the centred train frames (floats in [0, 1]; with `stack = 2` a frame's feature is
[frame t, frame t - 1], the first frame of an episode standing in for its own predecessor) on
a seeded subsample of at most MAX_FIT_FRAMES frames, then fits z_{t+1} = A z_t + B u_t + c by
ridge least squares on the projections of consecutive train frames within episodes (never
across two). `filter` projects each frame; the latent is the raw PCA score (not whitened).

The principal directions come from a randomized SVD (Halko, Martinsson and Tropp 2011) with
power iterations, driven by a torch.Generator and computed in chunks straight from the uint8
frames, so memory stays at a few chunks whatever the image size.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

import numpy as np
import torch
from torch import Tensor

from latentbench.errors import UsageError, WorkError
from latentbench.estimators.base import (
    Estimator,
    FilterOutput,
    Observations,
    ParamSpec,
    ParamValue,
)
from latentbench.linalg import chunks, column_mean, randomized_pca, roll_linear

if TYPE_CHECKING:
    from latentbench.data import SplitData

__all__ = [
    "PCAEstimator",
    "MAX_FIT_FRAMES",
    "stacked_features",
    "fit_linear_dynamics",
]

MAX_FIT_FRAMES = 20000
_DENSE_BYTES = 1 << 30  # fit features up to this size are held as float32, else streamed


def stacked_features(images: Tensor, idx: Tensor, prev: Tensor | None) -> Tensor:
    """Flattened float features of frames `idx`, with their predecessors `prev` appended.

    Arguments:
        images: (F, C, H, W) uint8 frames.
        idx: (n,) frame indices.
        prev: (n,) indices of each frame's predecessor, or None for single frames.

    Returns:
        (n, D) float32 in [0, 1], D = C * H * W, or (n, 2 D) as [frame, predecessor].
    """
    x = images[idx].flatten(1).float().div_(255.0)
    if prev is None:
        return x
    return torch.cat((x, images[prev].flatten(1).float().div_(255.0)), dim=1)


def fit_linear_dynamics(
    z: Tensor, u: Tensor, lengths: Tensor, ridge: float, observed: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Ridge least squares for z_{t+1} = A z_t + B u_t + c over pairs inside episodes.

    Minimizes the mean over pairs of |z_{t+1} - A z_t - B u_t - c|^2 plus
    ridge * sum_j var_j |W_j|^2, where W_j is the row of [A B]^T for regressor j (a component
    of z_t, or u_t) and var_j that regressor's variance over the pairs: the penalty is relative,
    so `ridge` means the same whatever the scale of the latent (PCA scores of the last
    components can be tiny). c is not penalized. Pairs never cross from one episode to the next.
    Rank-deficient designs (e.g. a constant control) get the minimum-norm solution.

    Arguments:
        z: (F, d) latents of frames concatenated episode after episode.
        u: (F, 1) controls u_t applied after frame t.
        lengths: (E,) episode lengths, summing to F.
        ridge: relative penalty weight, >= 0.
        observed: (F,) bool, or None: a pair with a missing frame in it is left out.

    Returns:
        A (d, d), B (d, 1), c (d,), float64.
    """
    valid = _pair_mask(lengths, z.shape[0])[:-1]
    if observed is not None:
        valid = valid & observed[:-1] & observed[1:]
    if int(valid.sum()) == 0:
        raise WorkError("no consecutive frame pairs inside an episode to fit the dynamics")
    z64, u64 = z.detach().cpu().double(), u.detach().cpu().double()
    x = torch.cat((z64[:-1], u64[:-1]), 1)[valid]  # (P, d + 1) regressors
    y = z64[1:][valid]  # (P, d) targets
    x_mean, y_mean = x.mean(0), y.mean(0)
    xc, yc = x - x_mean, y - y_mean
    scale = xc.shape[0] ** -0.5
    pen = (float(ridge) * (xc**2).mean(0)).sqrt()
    design = torch.cat((xc * scale, torch.diag(pen)))
    target = torch.cat((yc * scale, torch.zeros(x.shape[1], y.shape[1], dtype=torch.float64)))
    w = torch.linalg.lstsq(design, target, driver="gelsd").solution  # (d + 1, d)
    d = z.shape[1]
    c = y_mean - x_mean @ w
    return w[:d].T.contiguous(), w[d:].T.contiguous(), c


def _pair_mask(lengths: Tensor, n_frames: int) -> Tensor:
    """(F,) bool: True where frame i and i + 1 are in the same episode."""
    if int(lengths.sum()) != n_frames:
        raise UsageError(f"episode lengths sum to {int(lengths.sum())}, not {n_frames} frames")
    last = torch.cumsum(lengths, 0) - 1
    mask = torch.ones(n_frames, dtype=torch.bool)
    mask[last[lengths > 0]] = False
    return mask


class PCAEstimator(Estimator):
    """Per-frame PCA latent with a ridge-fitted linear dynamics model (the floor)."""

    standard_cost_s: ClassVar[float | None] = 1.0  # published standard fit_s

    name: ClassVar[str] = "pca"
    description: ClassVar[str] = "the floor: PCA of the frames, linear dynamics"
    params: ClassVar[dict[str, ParamSpec]] = {
        "components": ParamSpec(16, "number of principal components (the latent dimension)"),
        "stack": ParamSpec(
            1, "frames per feature: 1, or 2 = [frame t, frame t - 1]", choices=(1, 2)
        ),
        "ridge": ParamSpec(1e-3, "ridge penalty on [A B] in the linear dynamics fit"),
    }

    def __init__(self, **params: ParamValue) -> None:
        super().__init__(**params)
        if int(self.hparams["components"]) < 1:
            raise UsageError("parameter components of method 'pca' must be at least 1")
        if not float(self.hparams["ridge"]) >= 0:
            raise UsageError("parameter ridge of method 'pca' must be >= 0")
        self._mean: Tensor | None = None
        self._basis: Tensor | None = None
        self._dyn: tuple[Tensor, Tensor, Tensor] | None = None
        self._explained = float("nan")

    @property
    def feature_dim(self) -> int:
        """Length of the feature vector PCA sees: C * H * W * stack (0 before fit)."""
        return 0 if self._basis is None else int(self._basis.shape[0])

    def fit(self, train: SplitData, val: SplitData, *, seed: int, device: str) -> None:
        """PCA on (a seeded subsample of) the train frames, then the linear dynamics.

        Arguments:
            train: the train split (images (F, C, H, W) uint8, controls (F, 1), lengths (E,)).
            val: unused.
            seed: seeds the subsample and the randomized SVD.
            device: where the matrix products run.
        """
        self.device = torch.device(device)
        k = int(self.hparams["components"])
        images = train.images.to(self.device)
        prev = train.predecessors() if int(self.hparams["stack"]) == 2 else None
        dim = images[0].numel() * int(self.hparams["stack"])
        n_fit = min(train.n_frames, MAX_FIT_FRAMES)
        if k > min(n_fit, dim):
            raise UsageError(
                f"pca components={k} exceeds min(train frames {n_fit}, feature size {dim})"
            )
        gen = torch.Generator().manual_seed(int(seed))
        idx = torch.arange(train.n_frames)
        if train.observed is not None:  # the principal directions of the frames seen
            idx = idx[train.observed]
        if len(idx) > MAX_FIT_FRAMES:
            idx = idx[torch.randperm(len(idx), generator=gen)[:MAX_FIT_FRAMES].sort().values]
        feats = images[idx].flatten(1)  # (n, D) uint8, gathered once
        if prev is not None:
            feats = torch.cat((feats, images[prev[idx]].flatten(1)), 1)
        self._mean = mean = column_mean(lambda s: feats[s].float().div_(255.0), len(idx))

        def centred(s: slice) -> Tensor:
            return feats[s].float().div_(255.0).sub_(mean)

        dense = None  # small enough: convert once instead of on every pass
        if feats.numel() * 4 <= _DENSE_BYTES:
            dense = torch.cat([centred(s) for s in chunks(len(idx))])

        def rows(s: slice) -> Tensor:
            return centred(s) if dense is None else dense[s]

        self._basis, var, total = randomized_pca(rows, len(idx), k, generator=gen)
        self._explained = min(1.0, float(var.sum()) / total) if total > 0 else 1.0
        z = self._project(images, prev)
        self._dyn = fit_linear_dynamics(
            z.cpu(), train.controls, train.lengths, float(self.hparams["ridge"]), train.observed
        )

    def _project(self, images: Tensor, prev: Tensor | None) -> Tensor:
        """PCA scores (F, k) float32 of frames images (F, C, H, W) with predecessors prev."""
        if self._mean is None or self._basis is None:
            raise WorkError("method 'pca' used before fit")
        idx = torch.arange(images.shape[0])
        out = []
        for s in chunks(images.shape[0]):
            x = stacked_features(images, idx[s], None if prev is None else prev[s])
            out.append((x - self._mean) @ self._basis)
        return torch.cat(out) if out else torch.zeros(0, self._basis.shape[1])

    def filter(self, obs: Observations, *, seed: int) -> FilterOutput:
        """Project every frame: means (N, T, components) float32; predict(k) (N, T - k, d).

        With stack = 2 the first frame of each trajectory stands in for its predecessor. A
        missing frame is not projected: its latent is one step of the fitted dynamics from the
        step before (and a missing predecessor is the last observed frame). No particles,
        covariances or log-evidence (no density).
        """
        n, t_total = obs.n_traj, obs.n_steps
        images = obs.images.to(self.device).flatten(0, 1)
        prev = obs.predecessors() if int(self.hparams["stack"]) == 2 else None
        means = self._project(images, prev).cpu().view(n, t_total, -1)
        dyn = self._dynamics()
        controls = obs.controls.detach().cpu().double()
        if obs.observed is not None:  # a missing frame: one step of the fitted dynamics
            a, b, c = (m.float() for m in dyn)
            for t in range(1, t_total):
                gap = ~obs.observed[:, t].cpu()
                step = means[:, t - 1] @ a.T + controls[:, t - 1].float() @ b.T + c
                means[:, t] = torch.where(gap[:, None], step, means[:, t])

        def predict(k: int) -> Tensor:
            """(N, T - k, d) open-loop mean prediction with the fitted linear dynamics."""
            return roll_linear(means.double(), controls, *dyn, k).float()

        return FilterOutput(means=means, predict=predict)

    def online(self, seed: int) -> _PCAOnline:
        """Project each frame as it comes (with stack = 2, [frame, previous frame])."""
        return _PCAOnline(self)

    def _dynamics(self) -> tuple[Tensor, Tensor, Tensor]:
        if self._dyn is None:
            raise WorkError("method 'pca' used before fit")
        return self._dyn

    def dynamics_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """A (d, d) and B (d, 1) of the fitted linear dynamics, float64."""
        a, b, _ = self._dynamics()
        return a.numpy(), b.numpy()

    def extra_columns(self) -> dict[str, ParamValue]:
        """pca_explained_var: fraction of the fit frames' variance the components keep."""
        return {"pca_explained_var": self._explained}


class _PCAOnline:
    """`PCAEstimator.online`: the scores of one frame (and its predecessor) at a time."""

    def __init__(self, est: PCAEstimator) -> None:
        self.est = est
        self.stack = int(est.hparams["stack"]) == 2
        self.reset()

    def reset(self) -> None:
        self.prev: Tensor | None = None

    def step(self, image: Tensor, u_prev: float | None, *, state: object = None) -> Tensor:
        mean, basis = self.est._mean, self.est._basis
        if mean is None or basis is None:
            raise WorkError("method 'pca' used before fit")
        img = image.to(self.est.device)[None]
        first = torch.zeros(1, dtype=torch.long)
        if self.stack:  # [frame, predecessor]; the first frame is its own predecessor
            pair = torch.cat((img, img if self.prev is None else self.prev))
            self.prev = img
            x = stacked_features(pair, first, torch.ones(1, dtype=torch.long))
        else:
            x = stacked_features(img, first, None)
        return ((x - mean) @ basis)[0].cpu()
