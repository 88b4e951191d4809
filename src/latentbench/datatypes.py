"""Plain data types shared by the data layer, the estimator interface and the harness.

`Observations` (fixed-length trajectories of frames and controls), `FilterOutput` (what a
filter returns) and `SplitData` (one split of a dataset, episode after episode). They depend on
nothing else in latentbench but the errors, so `latentbench.data` and
`latentbench.estimators.base` both import them without importing each other.

Shapes: N trajectories, T steps, C x H x W images, d the method's own latent dimension,
M particles, F frames of a split, E episodes.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import torch
from torch import Tensor

from latentbench.errors import DatasetError, UsageError

__all__ = ["Observations", "FilterOutput", "SplitData"]


@dataclass
class Observations:
    """Test-time inputs: fixed-length trajectories of images and controls.

    Attributes:
        images: (N, T, C, H, W) uint8 frames.
        controls: (N, T, 1) float32; controls[:, t] is the control u_t applied after frame t
            (the push direction, -1 or +1; 0 after an episode's last frame).
        states: (N, T, 4) float64 true states, or None. Only an estimator with
            `needs_states = True` ever receives them.
        observed: (N, T) bool, False where the frame is missing (the dropout task: its image
            is all zeros and carries nothing), or None where every frame is observed.
    """

    images: Tensor
    controls: Tensor
    states: Tensor | None = None
    observed: Tensor | None = None

    def __post_init__(self) -> None:
        if self.images.ndim != 5:
            raise UsageError(
                f"images must be (N, T, C, H, W), got shape {tuple(self.images.shape)}"
            )
        n, t = self.images.shape[:2]
        if tuple(self.controls.shape) != (n, t, 1):
            raise UsageError(
                f"controls must be (N, T, 1) = ({n}, {t}, 1), got {tuple(self.controls.shape)}"
            )
        if self.states is not None and tuple(self.states.shape) != (n, t, 4):
            raise UsageError(f"states must be ({n}, {t}, 4), got {tuple(self.states.shape)}")
        if self.observed is not None and (
            tuple(self.observed.shape) != (n, t) or self.observed.dtype != torch.bool
        ):
            raise UsageError(f"observed must be ({n}, {t}) bool, got {tuple(self.observed.shape)}")

    @property
    def n_traj(self) -> int:
        return int(self.images.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.images.shape[1])

    def without_states(self) -> Observations:
        """The same observations with the true states removed."""
        return Observations(self.images, self.controls, None, self.observed)

    def last_seen(self) -> Tensor:
        """(N, T) int64: the last observed step at or before each step (the step itself where
        it is observed, or where no earlier step is): what a per-frame method reads instead of
        a missing frame."""
        n, t = self.images.shape[:2]
        steps = torch.arange(t).expand(n, t)
        if self.observed is None:
            return steps.clone()
        last = torch.cummax(torch.where(self.observed.cpu(), steps, -1), dim=1).values
        return torch.where(last < 0, steps, last)

    def predecessors(self) -> Tensor:
        """(N * T,) flat frame indices of each step's predecessor for a two-frame feature:
        the last observed step before it, or the step itself where none is (the first step,
        or a trajectory that starts with missing frames)."""
        n, t = self.images.shape[:2]
        steps = torch.arange(t).expand(n, t)
        if self.observed is None:
            prev = (steps - 1).clamp(min=0)
        else:
            seen = torch.where(self.observed.cpu(), steps, -1)
            before = torch.cat((torch.full((n, 1), -1), torch.cummax(seen, 1).values[:, :-1]), 1)
            prev = torch.where(before < 0, steps, before)
        return (torch.arange(n)[:, None] * t + prev).flatten()

    def subset(self, idx: Tensor) -> Observations:
        """Trajectories `idx` (n,) of these observations."""
        states = None if self.states is None else self.states[idx]
        observed = None if self.observed is None else self.observed[idx]
        return Observations(self.images[idx], self.controls[idx], states, observed)

    def float_images(self, device: torch.device | str | None = None) -> Tensor:
        """Images as float32 in [0, 1] on `device`: (N, T, C, H, W)."""
        return self.images.to(device).float().div_(255.0)


@dataclass
class FilterOutput:
    """What `Estimator.filter` returns: the per-step posterior in the method's latent space.

    Optional fields are None where the method has no such quantity, never a fake value.

    Attributes:
        means: (N, T, d) filtered posterior means E[z_t | y_0:t, u].
        particles: (N, T, M, d) weighted particles, or None.
        log_weights: (N, T, M) normalized log weights of `particles`, or None.
        covariances: (N, T, d, d) posterior covariances (Gaussian methods), or None.
        log_evidence: (N,) log p(y_0:T-1 | u) in nats of the dequantized image density on
            [0, 1]^D, where the method has a real density; else None.
        ess: (N, T) effective sample size, for particle methods; else None.
        predict: optional open-loop prediction hook: `predict(k)` returns (N, T - k, d), the mean
            prediction of z_{t+k} from the posterior at t, rolling the learned dynamics with the
            recorded controls u_t .. u_{t+k-1}, for every t in [0, T - k).
    """

    means: Tensor
    particles: Tensor | None = None
    log_weights: Tensor | None = None
    covariances: Tensor | None = None
    log_evidence: Tensor | None = None
    ess: Tensor | None = None
    predict: Callable[[int], Tensor] | None = None

    def validate(self, n: int, t: int) -> None:
        """Check shapes and finiteness against N = n trajectories of T = t steps."""
        if self.means.ndim != 3 or tuple(self.means.shape[:2]) != (n, t):
            raise ValueError(f"means must be ({n}, {t}, d), got {tuple(self.means.shape)}")
        d = self.means.shape[2]
        if not torch.isfinite(self.means).all():
            raise ValueError("filter returned non-finite posterior means")
        if (self.particles is None) != (self.log_weights is None):
            raise ValueError("particles and log_weights must be given together")
        if self.particles is not None and self.log_weights is not None:
            if self.particles.ndim != 4 or tuple(self.particles.shape[:2]) != (n, t):
                raise ValueError(f"particles must be ({n}, {t}, M, {d})")
            m = self.particles.shape[2]
            if tuple(self.log_weights.shape) != (n, t, m):
                raise ValueError(f"log_weights must be ({n}, {t}, {m})")
        if self.covariances is not None and tuple(self.covariances.shape) != (n, t, d, d):
            raise ValueError(f"covariances must be ({n}, {t}, {d}, {d})")
        if self.log_evidence is not None:
            if tuple(self.log_evidence.shape) != (n,):
                raise ValueError(f"log_evidence must be ({n},)")
            if not torch.isfinite(self.log_evidence).all():
                raise ValueError("filter returned a non-finite log-evidence")


@dataclass
class SplitData:
    """The frames of one split, concatenated episode after episode.

    Attributes:
        images: (F, C, H, W) uint8.
        controls: (F, 1) float32, u_t applied after frame t (0 after an episode's last frame).
        lengths: (E,) int64 episode lengths (frames), in file order.
        states: (F, 4) float64 true states, or None when the harness withholds them; for a
            supervised readout on a task with other probe targets, (F, S) those targets.
        observed: (F,) bool, False where the frame is missing (its image all zeros), or None
            where every frame is observed.
    """

    images: Tensor
    controls: Tensor
    lengths: Tensor
    states: Tensor | None = None
    name: str = ""
    observed: Tensor | None = None
    _starts: Tensor = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._starts = torch.cumsum(self.lengths, 0) - self.lengths

    @property
    def n_frames(self) -> int:
        return int(self.images.shape[0])

    @property
    def n_episodes(self) -> int:
        return int(self.lengths.shape[0])

    @property
    def starts(self) -> Tensor:
        """(E,) index of each episode's first frame."""
        return self._starts

    def without_states(self) -> SplitData:
        """The same split with true states removed."""
        return self.with_states(None)

    def with_states(self, states: Tensor | None) -> SplitData:
        """The same split with `states` (F, S) (or None) in place of its states."""
        return SplitData(self.images, self.controls, self.lengths, states, self.name, self.observed)

    def observed_frames(self) -> Tensor:
        """(F_o,) int64 indices of the observed frames (every frame where there is no mask): the
        only frames a trainer may fit to."""
        if self.observed is None:
            return torch.arange(self.n_frames)
        return torch.nonzero(self.observed)[:, 0]

    def predecessors(self) -> Tensor:
        """(F,) each frame's predecessor for a two-frame feature: the last observed frame
        before it in its episode, or the frame itself where none is (an episode's first)."""
        idx = torch.arange(self.n_frames)
        start = torch.zeros(self.n_frames, dtype=torch.bool)
        start[self._starts[self.lengths > 0]] = True
        if self.observed is None:
            return torch.where(start, idx, idx - 1)
        last = torch.cummax(torch.where(self.observed, idx, -1), dim=0).values
        before = torch.cat((torch.full((1,), -1), last[:-1]))
        episode_start = torch.repeat_interleave(self._starts, self.lengths)
        return torch.where(start | (before < episode_start), idx, before)

    def episode(self, i: int) -> Observations:
        """Episode i as one trajectory: Observations with N = 1, T = its length."""
        a, n = int(self._starts[i]), int(self.lengths[i])
        return self._gather(torch.arange(a, a + n)[None])

    def _gather(self, idx: Tensor) -> Observations:
        """Observations for frame indices idx (N, T)."""
        states = None if self.states is None else self.states[idx]
        observed = None if self.observed is None else self.observed[idx]
        return Observations(self.images[idx], self.controls[idx], states, observed)

    def window_starts(self, length: int, *, generator: torch.Generator | None = None) -> Tensor:
        """First frames of non-overlapping windows of `length` frames inside episodes.

        With a generator each episode's windows begin at a random offset in [0, length), so
        successive epochs see different cuts; without one they begin at the episode start.
        Episodes shorter than `length` give no window.

        Returns:
            (W,) int64 frame indices, episode order.
        """
        if length < 1:
            raise ValueError("window length must be positive")
        out = []
        for a, n in zip(self._starts.tolist(), self.lengths.tolist(), strict=True):
            if n < length:
                continue
            slack = n - length
            off = 0
            if generator is not None and slack > 0:
                off = int(torch.randint(0, min(slack, length - 1) + 1, (1,), generator=generator))
            out.append(torch.arange(a + off, a + n - length + 1, length))
        return torch.cat(out) if out else torch.zeros(0, dtype=torch.long)

    def windows(
        self, length: int, batch_size: int, *, generator: torch.Generator, drop_last: bool = False
    ) -> Iterator[Observations]:
        """One epoch of shuffled batches of windows (no window crosses two episodes).

        Yields:
            Observations with images (B, length, C, H, W) uint8 and controls (B, length, 1).
        """
        starts = self.window_starts(length, generator=generator)
        if len(starts) == 0:
            raise DatasetError(
                f"{self.name or 'split'} has no episode of at least {length} frames for windows"
            )
        starts = starts[torch.randperm(len(starts), generator=generator)]
        offsets = torch.arange(length)
        for i in range(0, len(starts), batch_size):
            chunk = starts[i : i + batch_size]
            if drop_last and len(chunk) < batch_size:
                break
            yield self._gather(chunk[:, None] + offsets[None])

    def segment_frames(self, length: int) -> Tensor:
        """(N, length) frame indices (into this split) of the segments `segments` returns."""
        starts = self.window_starts(length)
        if len(starts) == 0:
            raise DatasetError(f"{self.name or 'split'} has no episode of at least {length} frames")
        return starts[:, None] + torch.arange(length)[None]

    def segments(self, length: int) -> Observations:
        """All non-overlapping windows of `length` frames from each episode's start.

        This is the fixed-length test set: (N, length, ...) with N the number of segments.
        """
        return self._gather(self.segment_frames(length))
