"""Settings of the SINDy autoencoder and its training: one default and one help per field.

The autoencoder and its training are ae-kf's (`AEKFConfig`, inherited field by field); SINDy-AE
adds the sparse second-order model of the codes: the time step and the sequential
thresholding of its coefficients inside EM.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from latentbench.config import option
from latentbench.errors import UsageError
from latentbench.methods.ae_kf.config import AEKFConfig

__all__ = ["SindyAEConfig"]


@dataclass
class SindyAEConfig(AEKFConfig):
    """Settings of the SINDy autoencoder (`latentbench train sindy-ae`): the autoencoder's as in
    ae-kf, then the sparse second-order model z'' = Theta(z, z', u) Xi of its codes."""

    method: ClassVar[str] = "sindy-ae"

    em_iters: int = option(
        100,
        "EM iterations of the dense start and of the sparse model (its own default: ae-kf's 400 "
        "are unmeasured on the sparse model, whose rows hold at 100)",
        stage="sparse model of the codes",
    )
    r_floor: float = option(
        1e-6,
        "floor of the code noise variances (the codes have unit variance; ae-kf's 1e-2 held the "
        "sparse model's filter off codes that are far more precise: docs/sindy_ae.md)",
        stage="sparse model of the codes",
    )
    q_floor: float = option(
        0.0,
        "floor of the final model's process noise eigenvalues, after training (0: none; ae-kf's "
        "1e-4 is unmeasured on the sparse model)",
        stage="sparse model of the codes",
        backfill=(0.0,),
    )
    dt: float = option(
        0.02,
        "seconds between frames (Xi is in code units per second squared)",
        stage="sparse model of the codes",
    )
    threshold: float = option(
        0.05,
        "sequential thresholding: coefficients |Xi| below this are removed (units/s^2)",
        stage="sparse model of the codes",
    )
    threshold_start: int = option(
        50,
        "EM iteration from which thresholding runs in every M-step (>= em_iters: never)",
        stage="sparse model of the codes",
    )
    em_starts: str = option(
        "smooth",
        "EM start: smooth (differences of a dense model's smoothed codes), raw (of the codes), "
        "or smooth,raw (both; the fit with the higher code likelihood is kept)",
        ("smooth", "raw", "smooth,raw"),
        stage="sparse model of the codes",
    )

    def validate(self) -> None:
        """Raise UsageError naming the first impossible setting."""
        super().validate()
        if not self.dt > 0:
            raise UsageError(f"sindy-ae: --dt must be positive, got {self.dt}")
        if self.threshold < 0:
            raise UsageError(f"sindy-ae: --threshold must be >= 0, got {self.threshold}")
        if self.threshold_start < 0:
            raise UsageError(
                f"sindy-ae: --threshold-start must be >= 0, got {self.threshold_start}"
            )
