"""The noise task: the standard task's data seen through a noisy, shaking camera.

Each frame carries Gaussian pixel noise whose standard deviation follows a random walk
between 0 and sigma_max (the severity, of full scale; default 0.25), and the camera shakes by
up to two image pixels on each axis (`tasks.nuisance`). The file stores every frame's noise
level and shift, so coverage and likelihood are read per noise level.
"""

from __future__ import annotations

from latentbench.tasks.base import Task

__all__ = ["NOISE"]

NOISE = Task(
    name="noise",
    description="the standard task with drifting pixel noise and camera shake",
    nuisance="noise",
    severity=0.25,
    severity_range=(0.0, 1.0),
    severity_means="the largest pixel-noise standard deviation, of full scale",
    control_reason=(
        "noise task: the closed-loop control experiment renders clean frames; it is the "
        "standard task's"
    ),
)
