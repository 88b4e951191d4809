"""How much of the pole's circle a dataset covers: the swing-up task's coverage targets.

`coverage` pools every stored frame. A full rotation is an episode whose unwrapped angle
spans at least 2 pi (max theta - min theta >= 2 pi): the pole has passed through every angle
in one direction. The standard task's datasets score 0 on the large-angle rows by design.
"""

from __future__ import annotations

import math

import numpy as np

from latentbench.circular import wrap_angle

__all__ = ["UPRIGHT_RAD", "COVERAGE_TARGETS", "coverage"]

UPRIGHT_RAD = 0.3  #: "near upright": |wrapped theta| below this
#: the swing-up task's targets on its standard dataset: (key, at least)
COVERAGE_TARGETS = (
    ("frac_beyond_horizontal", 0.30),
    ("frac_near_upright", 0.15),
    ("frac_rotation_episodes", 0.20),
    ("mean_episode_length", 200.0),
    ("frac_in_view", 1.0),
)


def coverage(states: np.ndarray, episode: np.ndarray, view: str) -> dict[str, float]:
    """Coverage of the pole angle by a dataset.

    Arguments:
        states: (F, 4) stored states (x, x_dot, theta, theta_dot), theta unwrapped.
        episode: (F,) episode ids, contiguous from 0.
        view: the dataset's view name (a key of `render.VIEWS`).

    Returns:
        frac_beyond_horizontal (frames with |theta| > pi/2), frac_near_upright (|theta| <
        UPRIGHT_RAD), frac_rotation_episodes (episodes with a full rotation), mean_episode_length
        (frames), frac_in_view (frames whose cart and pole lie inside the view), theta wrapped.
    """
    from latentbench.render import in_view

    s = np.asarray(states, dtype=np.float64)
    ep = np.asarray(episode)
    th = np.abs(wrap_angle(s[:, 2]))
    n_ep = int(ep[-1]) + 1
    hi = np.full(n_ep, -np.inf)
    lo = np.full(n_ep, np.inf)
    np.maximum.at(hi, ep, s[:, 2])
    np.minimum.at(lo, ep, s[:, 2])
    return {
        "frac_beyond_horizontal": float(np.mean(th > math.pi / 2)),
        "frac_near_upright": float(np.mean(th < UPRIGHT_RAD)),
        "frac_rotation_episodes": float(np.mean(hi - lo >= 2 * math.pi)),
        "mean_episode_length": float(len(s) / n_ep),
        "frac_in_view": float(np.mean(in_view(s, view))),
    }
