"""The dropout task: the standard task's data with missing frames (KVAE's two masks).

Every frame after an episode's first five is missing independently with probability p (the
severity, default 0.5), and every test segment has one contiguous gap of 20 missing frames
(`tasks.nuisance.dropout_mask`). The file stores the real images and an `observed` mask; the
data layer blanks the missing frames before any estimator sees them. Filters predict through
a missing frame; the scores are read on every step and on the missing steps alone.
"""

from __future__ import annotations

from latentbench.tasks.base import Task

__all__ = ["DROPOUT"]

DROPOUT = Task(
    name="dropout",
    description="the standard task with missing frames: half at random, and a 20-frame gap",
    nuisance="dropout",
    severity=0.5,
    severity_range=(0.0, 0.95),
    severity_means="the probability that a frame is missing",
    control_reason=(
        "dropout task: the closed-loop control experiment sees every frame; it is the standard "
        "task's"
    ),
)
