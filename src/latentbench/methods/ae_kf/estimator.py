"""ae-kf as an estimator: the autoencoder's codes with the exact Kalman filter of the dense
linear-Gaussian model of them (`latentbench.estimators.code_kalman`, trained by
`latentbench.methods.ae_kf.train.AEKFTrainer`)."""

from __future__ import annotations

from typing import ClassVar

from latentbench.config import ParamSpec, config_params
from latentbench.estimators.code_kalman import CodeKalmanEstimator
from latentbench.methods.ae_kf.config import AEKFConfig
from latentbench.methods.ae_kf.train import AEKFTrainer

__all__ = ["AEKFEstimator"]


class AEKFEstimator(CodeKalmanEstimator):
    """Autoencoder (broadcast decoder) codes with an exact Kalman filter on them."""

    standard_cost_s: ClassVar[float | None] = 660.0  # published standard fit_s

    name: ClassVar[str] = "ae-kf"
    description: ClassVar[str] = "autoencoder, linear-Gaussian code model, KF"
    params: ClassVar[dict[str, ParamSpec]] = config_params(AEKFConfig)
    config_class: ClassVar[type] = AEKFConfig
    trainer_class = AEKFTrainer
