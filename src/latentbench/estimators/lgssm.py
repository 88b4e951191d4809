"""Reference: the linear-Gaussian state-space model of the frames (classical counterpart of NFPF).

    x_0 ~ N(mu0, P0),  x_t = A x_{t-1} + B u_{t-1} + b + q_t,  q_t ~ N(0, Q)
    y_t = C x_t + c + e_t,  e_t ~ N(0, R)

in pixel space: y_t is the frame as D = C * H * W floats, C (D x d) is low rank. The model has
a closed-form exact filter and evidence, so it is the bar for what a learned nonlinear
state-space model (NFPF) adds. Exact inference and EM are `latentbench.kalman`.

`fit` dequantizes the train frames ((pixel + U) / 256, U uniform from a generator seeded by
`seed`, NFPF's convention), takes the top k = d / 2 principal directions V (`randomized_pca`),
and starts from a second-order model of the codes z_t = V^T (y_t - mean): state
[z_t, z_t - z_t-1], (A, B, b, Q) by least squares inside episodes. Then `em_iters` EM
iterations (exact Kalman filter + RTS smoother over every train episode, closed-form M-step):

- `space=codes` (default): EM on the k codes, then the exact pixel model
  y_t = mean + V (C_z x_t + c_z + w_t) + e_t. `noise=diag`: the code noise w_t becomes k white
  latent dims and e_t has the PCA residual's per-pixel variance (`lift_to_pixels`, a pixel
  LGSSM with d + k state dims and diagonal R). `noise=isotropic`: e_t ~ N(0, r (I - V V^T)),
  the density factorizes into the codes' evidence and an isotropic residual term.
- `space=pixels`: EM on the pixels with C = [V 0] to start and diagonal (or isotropic) R; only
  d x d matrices and (d, D) sums are ever formed.

Pixel noise variances are floored at a tenth of the dequantization noise variance
(1 / (12 * 256^2)); the fit stays above it on dequantized data, so EM stays monotone.
docs/lgssm.md says why EM runs on the codes by default (on the pixels the dynamics come out
unstable and the velocities poor) with the measurements.

`filter` dequantizes with its own `seed` and runs the exact Kalman filter from a stationary
prior (the mean and covariance of the filtered train states: the harness cuts segments from the
middle of episodes, where EM's episode-start prior is wrong), returning means (N, T, d),
covariances (N, T, d, d) and the exact log-evidence in nats of the dequantized pixel density
on [0, 1]^D (so bits/dim is real). `predict(k)` rolls the mean dynamics open loop with the
recorded controls. The latent basis is free (EM identifies it up to an invertible linear map);
the harness's affine probe takes care of that.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import TYPE_CHECKING, ClassVar

import numpy as np
import torch
from torch import Tensor

from latentbench import kalman
from latentbench.dequant import dequantize
from latentbench.errors import UsageError, WorkError
from latentbench.estimators.base import (
    Estimator,
    FilterOutput,
    Observations,
    ParamSpec,
    ParamValue,
)
from latentbench.linalg import column_mean, randomized_pca, roll_linear
from latentbench.online import KalmanOnline

if TYPE_CHECKING:
    from latentbench.data import SplitData

__all__ = ["LGSSMEstimator", "R_FLOOR", "lift_to_pixels"]

#: floor on the pixel noise variances: a tenth of the dequantization noise's variance
R_FLOOR = 0.1 / (12 * 256.0**2)
_CHUNK = 4096


class LGSSMEstimator(Estimator):
    """Linear-Gaussian state-space model of the pixels, fitted by EM; exact Kalman filter."""

    standard_cost_s: ClassVar[float | None] = 38.0  # published standard fit_s

    name: ClassVar[str] = "lgssm"
    description: ClassVar[str] = "linear-Gaussian model of the pixels, Kalman filter"
    params: ClassVar[dict[str, ParamSpec]] = {
        "latent_dim": ParamSpec(
            32, "state dimension d (even: PCA(d/2) codes and their differences start EM)"
        ),
        "em_iters": ParamSpec(20, "EM iterations after the least-squares start"),
        "space": ParamSpec(
            "codes",
            "where EM runs: codes = on the PCA(d/2) codes, then lifted to an exact pixel model; "
            "pixels = on the pixels themselves",
            choices=("codes", "pixels"),
        ),
        "noise": ParamSpec(
            "diag",
            "pixel noise: diag = one variance per pixel, isotropic = one for all (with "
            "space=codes: for the residual outside the PCA subspace)",
            choices=("diag", "isotropic"),
        ),
    }

    def __init__(self, **params: ParamValue) -> None:
        super().__init__(**params)
        d = int(self.hparams["latent_dim"])
        if d < 2 or d % 2:
            raise UsageError("parameter latent_dim of method 'lgssm' must be even and >= 2")
        if int(self.hparams["em_iters"]) < 0:
            raise UsageError("parameter em_iters of method 'lgssm' must be >= 0")
        self.model: kalman.LGSSMParams | None = None  # the pixel model the filter runs
        self.dynamics: kalman.LGSSMParams | None = None  # its d-dim dynamic part
        self.history: list[float] = []
        self._pca: tuple[np.ndarray, np.ndarray] = (np.zeros((0, 0)), np.zeros(0))
        self._r_perp = 1.0
        self._prior: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros((0, 0)))
        self._n_pixels_fit = 0
        self._train_ll = float("nan")
        self._n_pixels = 0
        self._train_frames = 0
        self._em_s = float("nan")

    def fit(self, train: SplitData, val: SplitData, *, seed: int, device: str) -> None:
        """PCA start and EM on the dequantized train episodes (numpy float64 on the CPU).

        Arguments:
            train: the train split (images (F, C, H, W) uint8, controls (F, 1), lengths (E,)).
            val: unused.
            seed: seeds the dequantization noise and the randomized SVD.
            device: unused (the EM runs in numpy).
        """
        d = int(self.hparams["latent_dim"])
        k = d // 2
        n_frames = train.n_frames
        dim = int(train.images[0].numel())
        if k > min(n_frames, dim):
            raise UsageError(
                f"lgssm latent_dim={d} needs d/2 <= min(train frames {n_frames}, pixels {dim})"
            )
        gen = torch.Generator().manual_seed(int(seed))
        y = torch.cat(
            [dequantize(train.images[s].flatten(1), gen) for s in _slices(n_frames)]
        )  # (F, D) float32
        u = train.controls.double().numpy()
        lengths = train.lengths.numpy()
        # a missing frame (the dropout task) is fitted nowhere: PCA, the start and the noise
        # come from the observed frames, EM skips it (`observed`)
        seen = None if train.observed is None else train.observed.numpy()
        y_fit = y if seen is None else y[torch.from_numpy(seen)]
        n_fit = int(y_fit.shape[0])
        mean = column_mean(lambda s: y_fit[s], n_fit)
        basis, _, _ = randomized_pca(lambda s: y_fit[s] - mean, n_fit, k, generator=gen)
        codes = torch.cat([(y[s] - mean) @ basis for s in _slices(n_frames)]).double().numpy()
        yn = y.numpy()
        # second-order start: state [z_t, z_t - z_t-1] by least squares over runs of observed
        # frames (every episode, where nothing is missing), a run's first difference 0
        idx, runs = (
            (np.arange(n_frames), lengths) if seen is None else kalman.observed_runs(lengths, seen)
        )
        starts = np.concatenate(([0], np.cumsum(runs)[:-1]))
        prev = np.arange(len(idx)) - 1
        prev[starts] = starts
        z = np.concatenate((codes[idx], codes[idx] - codes[idx][prev]), 1)
        iters, noise = int(self.hparams["em_iters"]), str(self.hparams["noise"])
        t0 = time.perf_counter()
        if self.hparams["space"] == "pixels":
            start = kalman.init_params(z, yn[idx], u[idx], runs, r_floor=R_FLOOR)
            if noise == "isotropic":
                start = replace(start, R_diag=np.full_like(start.R_diag, start.R_diag.mean()))
            self.model, self.history = kalman.em_fit(
                start, yn, u, lengths, iters=iters, noise=noise, r_floor=R_FLOOR, observed=seen
            )
            self.dynamics = self.model
        else:
            start = kalman.init_params(z, codes[idx], u[idx], runs)
            # the codes are exact functions of the state at the start: give them a noise of a
            # hundredth of their variance for EM to adjust
            start = replace(start, R_diag=np.maximum(1e-2 * codes[idx].var(0), R_FLOOR))
            self.dynamics, self.history = kalman.em_fit(
                start, codes, u, lengths, iters=iters, r_floor=R_FLOOR, observed=seen
            )
            basis64, mean64 = basis.double().numpy(), mean.double().numpy()
            self._pca = (basis64, mean64)
            resid = _residual_variance(y_fit.numpy(), mean64, basis64)
            if noise == "isotropic":  # isotropic in the complement of the PCA subspace
                self._r_perp = max(float(resid.sum()) / (dim - k), R_FLOOR) if dim > k else 1.0
            else:
                self.model = lift_to_pixels(
                    self.dynamics, basis64, mean64, np.maximum(resid, R_FLOOR)
                )
        self._em_s = time.perf_counter() - t0
        if not np.isfinite(self.history[-1]):
            raise WorkError("lgssm EM produced a non-finite log-likelihood")
        obs = yn if self.hparams["space"] == "pixels" else codes
        self._prior = _stationary_prior(self.dynamics, obs, u, lengths, seen)
        self._n_pixels, self._train_frames = dim, n_fit
        self._n_pixels_fit = dim
        if self.model is not None:
            ll = kalman.log_likelihood(self.model, yn, u, lengths, observed=seen)
            self._train_ll = float(ll.sum())
        else:
            ll = kalman.log_likelihood(self.dynamics, codes, u, lengths, observed=seen)
            sq = float(((y_fit.numpy().astype(np.float64) - mean64) ** 2).sum())
            sq -= float((codes[idx] ** 2).sum())
            self._train_ll = float(ll.sum()) + float(self._complement_ll(sq, n_fit))

    def _complement_ll(self, sq: float | np.ndarray, steps: int) -> float | np.ndarray:
        """Log-density of the PCA residuals (sum of squares sq over `steps` frames) under the
        isotropic complement noise r_perp (I - V V^T): (D - k) dims per frame."""
        _, dyn = self._model_parts()
        dim_perp = self._n_pixels_fit - dyn.obs_dim
        r = self._r_perp
        return -0.5 * (steps * dim_perp * np.log(2 * np.pi * r) + sq / r)

    def _model(self) -> kalman.LGSSMParams:
        if self.model is None:
            raise WorkError("method 'lgssm' used before fit")
        return self.model

    def filter(self, obs: Observations, *, seed: int) -> FilterOutput:
        """Exact Kalman filter on the dequantized frames (noise seeded by `seed`).

        Returns:
            FilterOutput with means (N, T, d), covariances (N, T, d, d) (the dynamic part of the
            state) and log_evidence (N,) (nats of the dequantized pixel density on [0, 1]^D),
            float64; predict(k) (N, T - k, d).
        """
        model, dyn = self._model_parts()
        dim = int(np.prod(obs.images.shape[2:]))
        if dim != self._n_pixels_fit:
            raise UsageError(f"lgssm was fitted on {self._n_pixels_fit}-pixel frames, got {dim}")
        gen = torch.Generator().manual_seed(int(seed))
        y = dequantize(obs.images.flatten(2), gen).double().numpy()  # (N, T, D)
        u = obs.controls.detach().cpu().double().numpy()
        # a missing frame: no update and no density (the evidence is the observed frames')
        seen = np.ones(y.shape[:2], bool) if obs.observed is None else obs.observed.numpy()
        params = self._filter_params()
        if model is not None:
            res = kalman.kalman_filter(params, y, u, observed=seen)
            log_lik = res.log_lik
        else:  # codes + isotropic complement: the pixel density factorizes exactly
            basis, mean = self._pca
            yc = y - mean
            z = yc @ basis
            res = kalman.kalman_filter(params, z, u, observed=seen)
            sq = (((yc**2).sum(2) - (z**2).sum(2)) * seen).sum(1)
            log_lik = res.log_lik + self._complement_ll(sq, seen.sum(1))
        d = dyn.latent_dim
        means = torch.from_numpy(np.ascontiguousarray(res.means[..., :d]))
        a, b = (torch.from_numpy(m) for m in (dyn.A, dyn.B))
        drift = torch.from_numpy(dyn.drift_or_zero())
        controls = torch.from_numpy(u)

        def predict(k: int) -> Tensor:
            """(N, T - k, d) open-loop mean prediction with the fitted dynamics."""
            return roll_linear(means, controls, a, b, drift, k)

        return FilterOutput(
            means=means,
            covariances=torch.from_numpy(np.ascontiguousarray(res.covs[..., :d, :d])),
            log_evidence=torch.from_numpy(np.asarray(log_lik, dtype=np.float64)),
            predict=predict,
        )

    def _model_parts(self) -> tuple[kalman.LGSSMParams | None, kalman.LGSSMParams]:
        """(the pixel model the filter runs, or None for the factorized codes model; the
        d-dim dynamic model)."""
        if self.dynamics is None:
            raise WorkError("method 'lgssm' used before fit")
        return self.model, self.dynamics

    def _filter_params(self) -> kalman.LGSSMParams:
        """The model `filter` runs: the pixel model with the test prior on its dynamic block,
        or the dynamic model of the PCA codes (the factorized model) with it."""
        model, dyn = self._model_parts()
        mu0, p0 = self._prior
        if model is None:
            return replace(dyn, mu0=mu0, P0=p0)
        start_mu, start_p = model.mu0.copy(), model.P0.copy()  # the dynamic block
        start_mu[: dyn.latent_dim], start_p[: dyn.latent_dim, : dyn.latent_dim] = mu0, p0
        return replace(model, mu0=start_mu, P0=start_p)

    def online(self, seed: int) -> KalmanOnline:
        """The exact Kalman filter, one frame at a time at a constant cost; the dequantization
        noise from the stream `filter(seed)` draws it from, frame after frame."""
        model, dyn = self._model_parts()
        gen = torch.Generator()

        def observe(image: Tensor) -> np.ndarray:
            y = dequantize(image.flatten()[None], gen).double().numpy()[0]  # (D,)
            if model is not None:
                return y
            basis, mean = self._pca
            return (y - mean) @ basis

        return KalmanOnline(
            self._filter_params(),
            observe,
            on_reset=lambda: gen.manual_seed(int(seed)),  # type: ignore[arg-type, return-value]
            dims=dyn.latent_dim,
        )

    def dynamics_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """A (d, d) and B (d, 1) of the fitted dynamics, float64."""
        _, dyn = self._model_parts()
        return dyn.A.copy(), dyn.B.copy()

    def extra_columns(self) -> dict[str, ParamValue]:
        """lgssm_train_bpd: bits/dim of the train episodes under the final pixel model;
        lgssm_em_gain: EM's log-likelihood gain per frame (nats, in the space it ran in);
        lgssm_em_s: EM seconds."""
        if not self.history or self._train_frames == 0:
            return {}
        per = self._train_frames * self._n_pixels
        return {
            "lgssm_train_bpd": float(-(self._train_ll / per - np.log(256.0)) / np.log(2.0)),
            "lgssm_em_gain": (self.history[-1] - self.history[0]) / self._train_frames,
            "lgssm_em_s": self._em_s,
        }


def lift_to_pixels(
    dyn: kalman.LGSSMParams, basis: np.ndarray, mean: np.ndarray, resid_var: np.ndarray
) -> kalman.LGSSMParams:
    """The exact pixel model of a model of PCA codes z = V^T (y - mean).

    The codes' noise w_t ~ N(0, diag(R_z)) becomes k extra white latent dims (no dynamics), so
    y_t = V (C_z x_t + c_z + w_t) + mean + e_t, e_t ~ N(0, diag(resid_var)): a pixel LGSSM with
    state [x_t, w_t] (d + k) and diagonal pixel noise, whose Kalman filter and evidence are exact.

    Arguments:
        dyn: the code model (d-dim state, k-dim observation).
        basis: V (D, k) orthonormal PCA directions; mean: (D,) mean frame.
        resid_var: (D,) pixel noise variances (the PCA residual's).
    """
    d, k = dyn.latent_dim, dyn.obs_dim
    n = d + k
    a = np.zeros((n, n))
    a[:d, :d] = dyn.A
    b = np.zeros((n, dyn.B.shape[1]))
    b[:d] = dyn.B
    q = np.zeros((n, n))
    q[:d, :d] = dyn.Q
    q[d:, d:] = np.diag(dyn.R_diag)
    p0 = q.copy()
    p0[:d, :d] = dyn.P0
    drift = np.zeros(n)
    drift[:d] = dyn.drift_or_zero()
    return kalman.LGSSMParams(
        A=a,
        B=b,
        Q=q,
        C=np.concatenate((basis @ dyn.C, basis), 1),
        c=mean + basis @ dyn.c,
        R_diag=resid_var,
        mu0=np.concatenate((dyn.mu0, np.zeros(k))),
        P0=p0,
        drift=drift,
    )


def _residual_variance(y: np.ndarray, mean: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """(D,) mean squared residual of the frames y (F, D) after projecting on the PCA basis."""
    total = np.zeros(y.shape[1])
    for s in _slices(y.shape[0]):
        yc = y[s].astype(np.float64) - mean
        r = yc - (yc @ basis) @ basis.T
        total += (r * r).sum(0)
    return total / y.shape[0]


def _stationary_prior(
    dyn: kalman.LGSSMParams,
    obs: np.ndarray,
    u: np.ndarray,
    lengths: np.ndarray,
    observed: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Initial mean and covariance for filtering segments that start anywhere in an episode.

    EM's (mu0, P0) describe episode starts (CartPole starts near rest, so P0 is tiny), but the
    harness filters segments cut from the middle of episodes too. This is the mean and
    covariance of the filtered state over every train frame plus the filter's final
    covariance: the state's spread over the data, not at the start. With missing frames
    (`observed` (F,) bool) each episode has its own covariances: their mean over the frames.
    """
    filt = kalman.filter_flat(dyn, obs, u, lengths, observed=observed)
    means = kalman.unpad(filt.means, lengths)
    if observed is None or np.asarray(observed).all():
        final = filt.covs[0, -1]
    else:
        final = kalman.unpad(np.ascontiguousarray(filt.covs), lengths).mean(0)
    cov = np.atleast_2d(np.cov(means.T, bias=True)) + final
    return means.mean(0), 0.5 * (cov + cov.T)


def _slices(n: int) -> list[slice]:
    return [slice(a, min(a + _CHUNK, n)) for a in range(0, n, _CHUNK)]
