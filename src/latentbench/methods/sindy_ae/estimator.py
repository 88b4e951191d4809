"""The SINDy autoencoder as an estimator (Champion, Lusch, Kutz & Brunton 2019, second order).

`fit` trains with `latentbench.methods.sindy_ae.train.SindyAETrainer`; `filter` encodes every
frame and runs the exact Kalman filter of the sparse second-order model on the codes, so the
latent is (z, z') with means and covariances (state NLL and coverage are scored); `predict(k)`
rolls the sparse model open loop. There is no pixel density: log_evidence is None (bits/dim NaN).
"""

from __future__ import annotations

from typing import Any, ClassVar

from latentbench.config import ParamSpec, config_params
from latentbench.datatypes import SplitData
from latentbench.estimators.code_kalman import CodeKalmanEstimator
from latentbench.methods.sindy_ae.config import SindyAEConfig
from latentbench.methods.sindy_ae.model import SindyAE
from latentbench.methods.sindy_ae.train import SindyAETrainer

__all__ = ["SindyAEEstimator", "physics_report"]


class SindyAEEstimator(CodeKalmanEstimator):
    """Autoencoder codes with a sparse second-order (SINDy) model and its Kalman filter."""

    standard_cost_s: ClassVar[float | None] = 923.0  # published standard fit_s

    name: ClassVar[str] = "sindy-ae"
    description: ClassVar[str] = "autoencoder, sparse SINDy model of its codes, KF"
    params: ClassVar[dict[str, ParamSpec]] = config_params(SindyAEConfig)
    config_class: ClassVar[type] = SindyAEConfig
    trainer_class = SindyAETrainer
    model: SindyAE | None  # type: ignore[assignment]

    @classmethod
    def training_report(cls, trainer: Any, split: SplitData) -> str:
        """The discovered model in physical units (`physics_report`)."""
        est = cls()
        est.model = trainer.model.eval()
        return physics_report(est, split)

    def extra_columns(self) -> dict[str, Any]:
        """{"sindy_equations": text, "sindy_active_terms": n}."""
        if self.model is None:
            return {}
        return {
            "sindy_equations": "; ".join(self.model.equations()),
            "sindy_active_terms": self.model.n_active,
        }


def physics_report(est: SindyAEEstimator, split: SplitData, length: int = 50) -> str:
    """The discovered model read in physical units against CartPole's linearization (the
    harness's `phys_*` columns), for `train sindy-ae` on a split with true states.

    The probe is fitted on the filtered latent of every `length`-frame segment of `split`
    (shorter if no episode is that long; the first 5 frames of each left out), as the harness
    fits it on train segments.
    """
    from latentbench.metrics import burn_in_mask, fit_probe
    from latentbench.physics import PHYSICS_COLUMNS, physics_columns, true_physics

    length = min(length, int(split.lengths.max()))
    if length <= 10:
        return "physics: no train episode is long enough to fit a probe"
    seg = split.segments(length)
    if seg.states is None:
        return "physics: the split has no true states"
    means = est.filter(seg.without_states(), seed=0).means.numpy()
    keep = burn_in_mask(seg.n_traj, length, 5)
    probe = fit_probe(means[keep], seg.states.numpy()[keep])
    a, b = est.dynamics_matrices()  # type: ignore[misc]
    learned, true = physics_columns(a, b, probe.linear), true_physics()
    lines = ["physics through a probe of the train split (learned / CartPole at upright):"]
    lines += [f"  {c}: {learned[c]:.3f} / {true[c]:.3f}" for c, _, _ in PHYSICS_COLUMNS]
    lines.append(f"  phys_err {learned['phys_err']:.3f} (largest relative error)")
    return "\n".join(lines)
