"""Scoring one run: from the estimator's FilterOutputs to the metric columns (docs/design.md 5).

Only this module (through `latentbench.metrics`) turns estimator outputs into numbers.
The probe is fitted on the TRAIN split's filtered means and applied unchanged to the test split.
It regresses the task's probe targets (`Task.targets`): the state itself on the standard task,
(x, x_dot, cos theta, sin theta, theta_dot) where the pole rotates, which adds `angle_err_deg`
(`latentbench.circular`). Every score (R^2, RMSE, NLL, coverage, k-step) is on those targets;
the nonlinear probe (`latentbench.nonlinear_probe`, fitted where the affine one is) adds
`r2nl_<target>`; a run with a posterior also gets the calibration columns of
`latentbench.calibration` (NEES, coverage per target, reliability, CRPS), the probe's train
residual not added to it.

A nuisance task also names groups of test steps (`tasks.nuisance.step_groups`: the missing
frames of the dropout task, the noise task's four noise levels); each group gets its own R^2
per target, coverage90 and state NLL, `r2_<target>_<group>`, `cov90_<group>`, `nll_<group>`,
read with the same probe. `distractor_r2` asks how much of the clutter a latent holds.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from latentbench import metrics as M
from latentbench.calibration import calibration_gaussian, calibration_particles
from latentbench.circular import CIRCULAR_NAMES, angle_error_deg
from latentbench.datatypes import FilterOutput
from latentbench.nonlinear_probe import fit_nonlinear_probe
from latentbench.vpt import valid_prediction_time

__all__ = ["PRED_STEPS", "score", "distractor_r2", "trajectory_for_plot"]

PRED_STEPS = (1, 10, 25)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().to("cpu", torch.float64).numpy()


def score(
    train_out: FilterOutput,
    train_states: np.ndarray,
    test_out: FilterOutput,
    test_states: np.ndarray,
    *,
    burn_in: int,
    n_pixels: int,
    names: tuple[str, ...] = M.STATE_NAMES,
    step_groups: dict[str, np.ndarray] | None = None,
    observed: np.ndarray | None = None,
) -> tuple[dict[str, float], M.Probe]:
    """Metric columns of one run, and the probe fitted on the train outputs.

    Arguments:
        train_out: filter output on train segments (N_a, T, ...), used only to fit the probe.
        train_states: (N_a, T, S) probe targets of those segments (the true states on the
            standard task).
        test_out: filter output on test segments (N_b, T, ...).
        test_states: (N_b, T, S) probe targets of the test segments.
        burn_in: steps left out at the start of each trajectory.
        n_pixels: D = C * H * W of a frame, for bits per dimension.
        names: the S target names (`r2_<name>`, `rmse_<name>` columns); when they are the
            circular targets (`circular.CIRCULAR_NAMES`) the row also has `angle_err_deg`.
        step_groups: named (N_b, T_b) bool masks of test steps scored on their own (after the
            burn-in), or None.
        observed: (N_b, T_b) bool, the test frames the estimator saw (None: all of them): a
            density's bits per dimension are over the observed frames' dimensions.
    """
    if train_states.shape[-1] != len(names) or test_states.shape[-1] != len(names):
        raise ValueError(f"targets must have {len(names)} columns ({', '.join(names)})")
    n_a, t_a = train_states.shape[:2]
    n_b, t_b = test_states.shape[:2]
    mask_a = M.burn_in_mask(n_a, t_a, burn_in)
    mask_b = M.burn_in_mask(n_b, t_b, burn_in)
    z_a = _np(train_out.means)[mask_a]
    probe = M.fit_probe(z_a, train_states[mask_a])
    z_b = _np(test_out.means)
    true_b = test_states[mask_b]
    pred_b = probe.apply(z_b)[mask_b]
    row: dict[str, float] = {}
    r2 = M.r2_per_dim(pred_b, true_b)
    rmse = M.rmse_per_dim(pred_b, true_b)
    for i, name in enumerate(names):
        row[f"r2_{name}"] = float(r2[i])
        row[f"rmse_{name}"] = float(rmse[i])
    row["nrmse"] = M.nrmse(pred_b, true_b)
    segment = np.repeat(np.arange(n_a)[:, None], t_a, axis=1)[mask_a]  # the segment of each row
    nonlinear = fit_nonlinear_probe(z_a, train_states[mask_a], segment)
    r2nl = M.r2_per_dim(nonlinear.apply(z_b)[mask_b], true_b)
    row.update({f"r2nl_{name}": float(v) for name, v in zip(names, r2nl, strict=True)})
    if names == CIRCULAR_NAMES:
        row["angle_err_deg"] = angle_error_deg(pred_b, true_b)

    row["state_nll"], row["coverage90"] = math.nan, math.nan
    posterior = _Posterior(test_out, probe)
    if posterior.kind == "particles":
        parts, logw = posterior.particles(mask_b)
        row["state_nll"] = M.state_nll_particles(parts, logw, true_b)
        row.update(calibration_particles(parts, logw, true_b, names))
        # its 90% interval is `M.coverage_particles`' (same quantiles): one sort, not two
        row["coverage90"] = row["rel90"]
    elif posterior.kind == "gaussian":
        cov_s = posterior.covariances(mask_b)
        row["state_nll"] = M.state_nll_gaussian(pred_b, cov_s, true_b)
        row["coverage90"] = M.coverage_gaussian(pred_b, cov_s, true_b)
        row.update(calibration_gaussian(pred_b, cov_s, true_b, names))
    pred_all = probe.apply(z_b)
    for group, sel in (step_groups or {}).items():
        row.update(_group_columns(group, mask_b & sel, pred_all, test_states, posterior, names))

    row["bpd"] = math.nan
    if test_out.log_evidence is not None:
        seen = None if observed is None else np.asarray(observed).sum(1)
        row["bpd"] = M.bits_per_dim(
            _np(test_out.log_evidence), n_steps=t_b, n_dims=n_pixels, frames_seen=seen
        )

    var_ref = np.var(true_b, axis=0)  # one reference variance for every k
    for k in PRED_STEPS:
        key = f"pred_rmse_k{k}"
        row[key] = math.nan
        if test_out.predict is None or k >= t_b - burn_in:
            continue
        pred_z = _np(test_out.predict(k))  # (N, T - k, d): prediction of z_{t+k} from t
        if pred_z.shape[:2] != (n_b, t_b - k):
            raise ValueError(f"predict({k}) must return ({n_b}, {t_b - k}, d), got {pred_z.shape}")
        sel = mask_b[:, : t_b - k]
        pred_s = probe.apply(pred_z)[sel]
        row[key] = M.kstep_rmse(pred_s, test_states[:, k:][sel], var=var_ref)
    row["vpt_steps"], row["vpt_s"] = math.nan, math.nan
    predict = test_out.predict
    if predict is not None:  # else NaN, the runner adds `vpt_reason`
        row.update(
            valid_prediction_time(
                lambda k: probe.apply(_np(predict(k))), test_states, var_ref, burn_in
            )
        )
    return row, probe


class _Posterior:
    """A run's test posterior read through the probe, on any mask of steps."""

    def __init__(self, out: FilterOutput, probe: M.Probe) -> None:
        self.out, self.probe = out, probe
        self.kind = "none"
        if out.particles is not None and out.log_weights is not None:
            self.kind = "particles"
        elif out.covariances is not None:
            self.kind = "gaussian"

    def particles(self, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, M, S) probed particles and (n, M) log weights of the selected steps."""
        assert self.out.particles is not None and self.out.log_weights is not None
        parts = _np(self.out.particles)[sel]
        return self.probe.apply(parts), _np(self.out.log_weights)[sel]

    def covariances(self, sel: np.ndarray) -> np.ndarray:
        """(n, S, S) probed covariances of the selected steps."""
        assert self.out.covariances is not None
        lin = self.probe.linear
        return np.einsum("di,ndk,kj->nij", lin, _np(self.out.covariances)[sel], lin)


def _group_columns(
    group: str,
    sel: np.ndarray,
    pred: np.ndarray,
    states: np.ndarray,
    posterior: _Posterior,
    names: tuple[str, ...],
) -> dict[str, float]:
    """R^2 per target, coverage90 and state NLL on the steps `sel` (N, T) alone (NaN where
    fewer than two steps are selected)."""
    out = {f"r2_{t}_{group}": math.nan for t in names}
    out[f"cov90_{group}"] = out[f"nll_{group}"] = math.nan
    if int(sel.sum()) < 2:
        return out
    true = states[sel]
    r2 = M.r2_per_dim(pred[sel], true)
    out.update({f"r2_{t}_{group}": float(v) for t, v in zip(names, r2, strict=True)})
    if posterior.kind == "particles":
        parts, logw = posterior.particles(sel)
        out[f"nll_{group}"] = M.state_nll_particles(parts, logw, true)
        out[f"cov90_{group}"] = M.coverage_particles(parts, logw, true)
    elif posterior.kind == "gaussian":
        cov = posterior.covariances(sel)
        out[f"nll_{group}"] = M.state_nll_gaussian(pred[sel], cov, true)
        out[f"cov90_{group}"] = M.coverage_gaussian(pred[sel], cov, true)
    return out


def distractor_r2(
    train_out: FilterOutput,
    train_targets: np.ndarray,
    test_out: FilterOutput,
    test_targets: np.ndarray,
    *,
    burn_in: int,
) -> float:
    """How much of the clutter a latent holds: the mean test R^2 of an affine probe from the
    filtered means to the distractors' positions, fitted on the train segments (low is good).

    Arguments:
        train_out, test_out: the run's filter outputs, (N, T, d) means.
        train_targets, test_targets: (N, T, Q) the distractors' positions at those steps.
    """
    n_a, t_a = train_targets.shape[:2]
    n_b, t_b = test_targets.shape[:2]
    mask_a = M.burn_in_mask(n_a, t_a, burn_in)
    mask_b = M.burn_in_mask(n_b, t_b, burn_in)
    probe = M.fit_probe(_np(train_out.means)[mask_a], train_targets[mask_a])
    pred = probe.apply(_np(test_out.means))[mask_b]
    return float(np.mean(M.r2_per_dim(pred, test_targets[mask_b])))


def trajectory_for_plot(
    out: FilterOutput, states: np.ndarray, probe: M.Probe, i: int = 0
) -> dict[str, np.ndarray]:
    """Probed posterior of test trajectory i for the report's trajectory plot.

    Arguments:
        states: (N, T, S) probe targets of the test trajectories.

    Returns:
        true (T, S), mean (T, S) and, where the method has a posterior spread, std (T, S).
    """
    res = {"true": states[i], "mean": probe.apply(_np(out.means[i]))}
    if out.particles is not None and out.log_weights is not None:
        _, cov = M.particles_moments(probe.apply(_np(out.particles[i])), _np(out.log_weights[i]))
        res["std"] = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0, None))
    elif out.covariances is not None:
        cov = probe.push_covariance(_np(out.covariances[i]))
        res["std"] = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0, None))
    return res
