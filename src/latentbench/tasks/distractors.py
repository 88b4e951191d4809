"""The distractors task: the standard task's data with moving grey discs in the scene.

Three to five discs per episode, of random radius and shade, move at constant velocity and
bounce off the image's borders; about half pass in front of the cart and pole, the others
behind (`tasks.nuisance.distractor_discs`, drawn by the raster renderer). The file stores the
discs of every frame, so the harness can ask how much of the clutter a latent holds
(`r2_distractor`: low is good).
"""

from __future__ import annotations

from latentbench.tasks.base import Task

__all__ = ["DISTRACTORS"]

DISTRACTORS = Task(
    name="distractors",
    description="the standard task with 3-5 moving discs, some in front of the pole",
    nuisance="distractors",
    severity=0.1,
    severity_range=(0.02, 0.5),
    severity_means="the largest disc radius, of the image side",
    control_reason=(
        "distractors task: the closed-loop control experiment renders clean frames; it is the "
        "standard task's"
    ),
)
