"""The optional online filter of an estimator (docs/design.md section 4, Online filter).

`Estimator.online(seed)` returns an `OnlineFilter`, or None for a method without one. The
closed-loop control experiment (`latentbench.control`) feeds it one rendered frame and the
previous control at a time and reads the posterior mean; stepping it through a recorded
trajectory gives the means `filter(obs, seed=seed)` gives for that trajectory alone
(`step_through`, checked for every built-in method by tests/test_control.py).

Adding one to a method is a small class with `reset` and `step`, for instance for a method whose
latent is a per-frame encoding:

    class _Online:
        def __init__(self, est): self.est = est
        def reset(self) -> None: pass
        def step(self, image, u_prev, *, state=None):
            return self.est.encode(image[None])[0]

    def online(self, seed): return _Online(self)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from latentbench.datatypes import Observations
from latentbench.errors import UsageError

__all__ = ["OnlineFilter", "KalmanOnline", "PrefixOnline", "step_through"]


@runtime_checkable
class OnlineFilter(Protocol):
    """A filter that takes one frame at a time (a method's test-time filter, online)."""

    def reset(self) -> None:
        """Forget the trajectory: the next `step` is frame 0 of a new one, and the filter
        behaves as just after `Estimator.online(seed)` (the same random streams)."""
        ...

    def step(
        self, image: Tensor, u_prev: float | None, *, state: np.ndarray | None = None
    ) -> Tensor:
        """Take frame t and return the posterior mean of z_t.

        Arguments:
            image: (C, H, W) uint8 frame t.
            u_prev: the control u_{t-1} applied after frame t-1 (-1 or +1); None at t = 0.
            state: the true (4,) state at t, given only to an estimator with
                `needs_states = True` (the oracle); None otherwise.

        Returns:
            (d,) the filtered posterior mean E[z_t | y_0:t, u_0:t-1].
        """
        ...


def step_through(online: OnlineFilter, obs: Observations, i: int = 0) -> Tensor:
    """Reset `online` and step it through trajectory i of `obs`: the means (T, d).

    The true states are passed only when `obs` has them (the harness strips them for every
    estimator that does not need them).
    """
    if not 0 <= i < obs.n_traj:
        raise UsageError(f"trajectory {i} out of range 0..{obs.n_traj - 1}")
    online.reset()
    states = None if obs.states is None else obs.states[i].detach().cpu().numpy()
    means = []
    for t in range(obs.n_steps):
        u = None if t == 0 else float(obs.controls[i, t - 1, 0])
        s = None if states is None else states[t]
        means.append(torch.as_tensor(online.step(obs.images[i, t], u, state=s)))
    return torch.stack(means)


class PrefixOnline:
    """An exact online filter for a method whose batch `filter` reads a short window: step t
    filters the last `window` frames (frames 0..t while t < window) as one trajectory and
    returns the last mean.

    Exact where the mean at t depends only on the last `window` frames and nothing random (the
    per-frame readout, whose feature holds at most its last `frames` frames): a constant cost
    per step. Without a window it filters the whole prefix, O(t) at step t (O(T^2) per episode),
    exact for any causal filter; the Kalman rows step `KalmanOnline` instead, and particle
    filters `filtering.ParticleFilterStep`.

    Arguments:
        est: the fitted estimator. seed: the seed `filter` is called with.
        window: the frames the mean at t reads (None: the whole prefix).
    """

    def __init__(self, est: object, seed: int, window: int | None = None) -> None:
        self.est, self.seed, self.window = est, seed, window
        self.reset()

    def reset(self) -> None:
        self.images: list[Tensor] = []
        self.controls: list[float] = []

    def step(
        self, image: Tensor, u_prev: float | None, *, state: np.ndarray | None = None
    ) -> Tensor:
        if self.images:
            if u_prev is None:
                raise UsageError("the previous control is needed after the first step")
            self.controls[-1] = float(u_prev)
        self.images.append(torch.as_tensor(image))
        self.controls.append(0.0)  # u_t is not known yet; filter's mean at t does not use it
        if self.window is not None:
            self.images, self.controls = self.images[-self.window :], self.controls[-self.window :]
        obs = Observations(
            images=torch.stack(self.images)[None],
            controls=torch.tensor(self.controls, dtype=torch.float32)[None, :, None],
        )
        return self.est.filter(obs, seed=self.seed).means[0, -1]  # type: ignore[attr-defined]


class KalmanOnline:
    """The exact Kalman filter of a linear-Gaussian method, one frame at a time at a constant
    cost (`kalman.StepFilter`): ae-kf and SINDy-AE on their codes, lgssm on its frames.

    Arguments:
        params: the `kalman.LGSSMParams` the method's `filter` runs.
        observe: frame t (C, H, W) uint8 -> y_t (p,) float64, what that filter reads of it (the
            code; the dequantized pixels), called once per step in order.
        on_reset: called by `reset` before anything else (e.g. to re-seed the dequantization
            stream, so a reset filter draws what `filter(seed)` draws).
        dims: how many leading latent dimensions the method's means hold (None: all).
    """

    def __init__(
        self,
        params: object,
        observe: Callable[[Tensor], np.ndarray],
        *,
        on_reset: Callable[[], None] | None = None,
        dims: int | None = None,
    ) -> None:
        from latentbench.kalman import StepFilter

        self.kf = StepFilter(params)  # type: ignore[arg-type]
        self.observe, self.on_reset, self.dims = observe, on_reset, dims
        self.reset()

    def reset(self) -> None:
        if self.on_reset is not None:
            self.on_reset()
        self.kf.reset()

    def step(
        self, image: Tensor, u_prev: float | None, *, state: np.ndarray | None = None
    ) -> Tensor:
        if self.kf.t > 0 and u_prev is None:
            raise UsageError("the previous control is needed after the first step")
        u = None if u_prev is None else np.array([float(u_prev)])
        mean, _ = self.kf.step(self.observe(torch.as_tensor(image)), u)
        return torch.from_numpy(mean[: self.dims].copy())
