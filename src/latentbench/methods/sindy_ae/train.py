"""Training of the SINDy autoencoder: ae-kf's `Trainer` with the sparse second-order model.

1. The autoencoder, exactly as in ae-kf (`methods/ae_kf/autoencoder.py`): random train frames, the
   spatial broadcast decoder, the mean squared error on standardized pixels. This is the
   pre-training of Champion et al.'s recipe, with the decoder that puts the pole angle into a
   2-d code.
2. The sparse model of the standardized codes (`methods/sindy_ae/ssm.py`): a least-squares
   start from finite differences, then `em_iters` iterations of EM with Kalman smoothing whose
   M-step fits Xi by least squares, thresholded (STLSQ) from iteration `threshold_start` on.
   SINDy's regression is done on smoothed states, not on finite differences: the codes are too
   noisy for a second difference at 0.02 s (docs/sindy_ae.md).
3. Optionally (`finetune_epochs` > 0), the last epochs train the autoencoder jointly on the
   reconstruction plus the exact Kalman likelihood of windows of codes under the sparse model
   (held fixed, fitted when they begin), as ae-kf does with its dense one; `finish` fits the
   sparse model again on the final codes.
"""

from __future__ import annotations

import numpy as np

from latentbench import kalman
from latentbench.methods.ae_kf.autoencoder import AutoencoderTrainer
from latentbench.methods.sindy_ae.config import SindyAEConfig
from latentbench.methods.sindy_ae.model import SindyAE
from latentbench.methods.sindy_ae.ssm import fit_sparse_ssm

__all__ = ["KIND", "SindyAETrainer"]

KIND = "sindy-ae"


class SindyAETrainer(AutoencoderTrainer):
    """SINDy-AE's part of the shared training loop (ae-kf's, with the sparse model of the codes).

    Arguments:
        train, val: splits (train's true states are never used; val's only for the per-epoch
            diagnostic probe). cfg: settings. device: torch device.
    """

    kind = KIND
    model_class = SindyAE
    config_type = SindyAEConfig
    config: SindyAEConfig
    model: SindyAE

    def fit_code_model(
        self,
        codes: list[np.ndarray],
        controls: list[np.ndarray],
        observed: list[np.ndarray] | None,
    ) -> kalman.LGSSMParams:
        """The sparse second-order model of the standardized codes; stores Xi and its mask."""
        cfg = self.config
        fitted = fit_sparse_ssm(
            codes,
            controls,
            cfg.dt,
            em_iters=cfg.em_iters,
            threshold=cfg.threshold,
            threshold_start=cfg.threshold_start,
            r_floor=cfg.r_floor,
            starts=tuple(cfg.em_starts.split(",")),
            observed=observed,
        )
        self.em_history, self.em_final = fitted.history, fitted.final
        self.model.set_sparse(fitted.xi, fitted.mask)
        return fitted.params

    def summary(self) -> str:
        """The discovered equations, the noise and the EM log-likelihood."""
        model = self.model
        if not model.ssm_fitted:
            return "sparse model not fitted"
        params = model.lgssm()
        lines = [f"discovered equations ({model.n_active} active terms; z' in code units/s):"]
        lines += [f"  {eq}" for eq in model.equations()]
        with np.printoptions(precision=4, suppress=True, linewidth=100):
            lines.append(f"code noise R = {params.R_diag}, process noise Q = {np.diag(params.Q)}")
        hist, n = self.em_history, self.train.n_frames
        if hist:
            lines.append(
                f"EM: {len(hist) - 1} iterations, log-likelihood per frame "
                f"{hist[0] / n:.4f} -> {hist[-1] / n:.4f} nats"
            )
        final = getattr(self, "em_final", {})  # not kept in a resumed checkpoint
        if final:
            scores = ", ".join(f"{k} {v / n:.4f}" for k, v in final.items())
            kept = max(final, key=final.__getitem__)
            lines.append(f"EM starts, final log-likelihood per frame: {scores} (kept: {kept})")
        return "\n".join(lines)
