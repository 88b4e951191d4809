"""How long a method's learned dynamics stay valid: the valid prediction time (VPT).

After Botev et al. 2021 (their threshold): from a start step t, the method's open-loop
prediction of step t + k (`FilterOutput.predict(k)`: its learned dynamics from the filtered
posterior at t, with the recorded controls) is read through the probe and compared with the
true targets; its normalized squared error is mean over targets of (pred - true)^2 / Var, Var
the scored test variance of each target (as `pred_rmse_k*`). The VPT of a start is the first k
whose error exceeds `THRESHOLD`, or, where none does, the steps left in its segment (capped).
Starts are every `STRIDE` steps from the burn-in up to the middle of the segment, so every
start has at least half a segment ahead of it; `vpt_steps` is the median over test segments
and starts, `vpt_s` the same in seconds (CartPole's 0.02 s per step).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from latentbench.envs.cartpole import PARAMS
from latentbench.errors import UsageError

__all__ = ["STRIDE", "THRESHOLD", "valid_prediction_time"]

THRESHOLD = 0.025
STRIDE = 10


def valid_prediction_time(
    predict: Callable[[int], np.ndarray],
    targets: np.ndarray,
    var: np.ndarray,
    burn_in: int,
) -> dict[str, float]:
    """`vpt_steps` and `vpt_s` of one run.

    Arguments:
        predict: k -> (N, T - k, S) predicted targets of step t + k from every t (the method's
            `predict(k)` already through the probe).
        targets: (N, T, S) true targets of the test segments.
        var: (S,) the reference variance of each target (> 0).
        burn_in: first start step.
    """
    n, t_len, s = targets.shape
    starts = np.arange(burn_in, max(burn_in, t_len // 2) + 1, STRIDE)
    starts = starts[starts < t_len - 1]
    if len(starts) == 0:
        raise UsageError(f"segments of {t_len} steps leave no start after burn-in {burn_in}")
    left = t_len - 1 - starts  # (J,) steps each start can predict
    vpt = np.broadcast_to(left, (n, len(starts))).astype(np.float64).copy()
    done = np.zeros((n, len(starts)), dtype=bool)
    for k in range(1, int(left.max()) + 1):
        live = left >= k
        pred = np.asarray(predict(k))
        if pred.shape != (n, t_len - k, s):
            raise ValueError(f"predict({k}) must give {(n, t_len - k, s)}, got {pred.shape}")
        idx = starts[live]
        err = np.mean((pred[:, idx] - targets[:, idx + k]) ** 2 / var, axis=-1)  # (N, J_live)
        first = (err > THRESHOLD) & ~done[:, live]
        sub = vpt[:, live]
        sub[first] = k
        vpt[:, live] = sub
        done[:, live] |= err > THRESHOLD
        if done.all():
            break
    steps = float(np.median(vpt))
    return {"vpt_steps": steps, "vpt_s": steps * PARAMS.tau}
