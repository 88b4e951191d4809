"""The standard task: today's data. gymnasium's reset, its termination, the preset's policy
(LQR at epsilon 0.5) and the crop view; the probe targets are the state itself."""

from __future__ import annotations

from latentbench.tasks.base import Task

__all__ = ["STANDARD"]

STANDARD = Task(
    name="standard",
    description="balance from gymnasium's reset inside its termination box (near-linear regime)",
)
