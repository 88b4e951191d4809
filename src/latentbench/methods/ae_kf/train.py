"""Training of ae-kf: the autoencoder stage (`latentbench.methods.ae_kf.autoencoder`) with
the dense linear-Gaussian model of the codes (`latentbench.methods.ae_kf.ssm`): a second-order
state x_t = [a_t, a_t - a_{t-1}],

    x_t = A x_{t-1} + B u_{t-1} + drift + q_t,    a_t = C x_t + c + e_t,

started by least squares (`latentbench.kalman.init_params` on the trimmed episodes, so that
C = [I 0] and B drives the code velocity), then `em_iters` iterations of EM with Kalman
smoothing (`latentbench.kalman.em_fit`) on the full episodes. See docs/ae_kf.md.
"""

from __future__ import annotations

import numpy as np

from latentbench import kalman
from latentbench.methods.ae_kf.autoencoder import AutoencoderTrainer
from latentbench.methods.ae_kf.model import AEKF
from latentbench.methods.ae_kf.ssm import fit_code_ssm

__all__ = ["KIND", "AEKFTrainer", "ssm_summary"]

KIND = "ae-kf"


class AEKFTrainer(AutoencoderTrainer):
    """ae-kf's part of the shared training loop: the autoencoder stage and the dense model of
    its codes."""

    kind = KIND

    def fit_code_model(
        self,
        codes: list[np.ndarray],
        controls: list[np.ndarray],
        observed: list[np.ndarray] | None,
    ) -> kalman.LGSSMParams:
        """The state-space model of the standardized codes (`fit_code_ssm`); sets em_history."""
        cfg = self.config
        params, self.em_history = fit_code_ssm(
            codes,
            controls,
            em_iters=cfg.em_iters,
            r_floor=cfg.r_floor,
            observed=observed,
        )
        return params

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
