"""The swing-up task: CartPole-v1's full nonlinear regime (dm_control's `cartpole_swingup`).

The same physics (gymnasium's own step), but the pole starts hanging (theta = pi plus
gymnasium's reset noise), gymnasium's termination is ignored (an episode ends at max_steps or
when the scene would leave the view), the behaviour policy swings the pole up, balances it and
lets it fall and rotate (`policies.SwingUpPolicy`), and the view shows the pole at every angle
(`render.VIEWS["swingup"]`). The pole rotates, so the probe targets are (x, x_dot, cos theta,
sin theta, theta_dot). The upright LQR control and the physics columns (a linearization at
upright) describe one equilibrium of a task that visits all of them: NaN with a reason.
"""

from __future__ import annotations

from latentbench.tasks.base import Task

__all__ = ["SWINGUP"]

SWINGUP = Task(
    name="swingup",
    description="swing the hanging pole up, balance, fall and rotate (the full nonlinear regime)",
    start="hanging",
    terminate=False,
    circular=True,
    collect={"policy": "swingup", "epsilon": 0.15, "view": "swingup"},
    # 250 / 300 steps: the policy reaches upright after about 130 steps (median), so an episode
    # holds the swing-up, a balance and usually a fall; standard is about the standard task's
    # 51k frames
    sizes={
        "quick": {"episodes": 30, "max_steps": 250},
        "standard": {"episodes": 170, "max_steps": 300},
    },
    control_reason=(
        "swingup task: the control experiment balances from gymnasium's upright reset with an "
        "LQR on the learned linear model; a swing-up has no such reference here"
    ),
    physics_reason=(
        "swingup task: the physics columns compare (A, B) with the linearization at upright, "
        "one equilibrium of dynamics that visit every angle"
    ),
)
