"""Closed-loop control from the learned latent (docs/design.md section 9).

A harness metric like every other: n gymnasium CartPole-v1 episodes (seeded initial states from
the run's seed, at most 500 steps, the environment's own termination). Each step renders the
frame with the dataset's renderer, view, size and channels, feeds it and the previous control to
the method's online filter (`Estimator.online`), and picks the push from an LQR on the method's
learned (A, B) (`Estimator.dynamics_matrices`):

- state cost: the physical cost pulled back through the probe fitted on the train split,
  Q_z = W^T Q W with W the probe's linear part (state = W z + b), plus a ridge of
  `QZ_RIDGE` * trace(Q_z) / d on the diagonal, so that latent directions the probe ignores
  (PCA's 16 scores against 4 state dimensions) do not make the Riccati equation singular; a
  learned model that is not stabilizable still fails;
- control cost: `policies.LQR_R` per newton^2 times force_mag^2, since the latent B is per unit
  u and u = +-1 means +-force_mag newtons; Q is `policies.LQR_Q`, the dataset LQR policy's;
- target: z* with W z* + b = 0 in least squares (the latent whose probed state is upright and
  centred); the force is -K (z - z*), and its sign is the push (action 1 = right = u = +1).

A method without an online filter or without (A, B), or whose Riccati equation has no
stabilizing solution, gets NaN control columns and the reason in `ctrl_reason`, never a number.
`ctrl_ms_per_step` times the online filter's step plus the action (not rendering or physics).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from latentbench.envs import cartpole
from latentbench.errors import LatentbenchError
from latentbench.estimators.base import Estimator
from latentbench.metrics import Probe

__all__ = [
    "CTRL_COLUMNS",
    "MAX_STEPS",
    "QZ_RIDGE",
    "ControlError",
    "LatentLQR",
    "design_lqr",
    "frame_renderer",
    "run_episodes",
    "random_episodes",
    "control_columns",
    "EpisodeRecord",
    "write_gif",
]

CTRL_COLUMNS = ("ctrl_steps_mean", "ctrl_steps_min", "ctrl_success", "ctrl_ms_per_step")
MAX_STEPS = 500  #: CartPole-v1's time limit
QZ_RIDGE = 1e-6  #: relative ridge on Q_z (see the module docstring)


class ControlError(LatentbenchError):
    """The control experiment cannot run for this method; the message is `ctrl_reason`."""


@dataclass(frozen=True)
class LatentLQR:
    """u = -K (z - z*), pushed right when positive.

    Attributes: gain K (d,), target z_star (d,).
    """

    gain: np.ndarray
    z_star: np.ndarray

    def force(self, z: np.ndarray) -> float:
        """The LQR control (per unit u) at latent z (d,)."""
        return float(-self.gain @ (np.asarray(z, dtype=np.float64) - self.z_star))

    def action(self, z: np.ndarray) -> int:
        """0 (push left) or 1 (push right): the sign of the LQR force."""
        return 1 if self.force(z) > 0 else 0


def design_lqr(a: np.ndarray, b: np.ndarray, probe: Probe) -> LatentLQR:
    """The latent LQR of the module docstring for A (d, d), B (d, 1) and the probe.

    Raises:
        ControlError: shapes that do not match the probe, non-finite matrices, or a Riccati
            equation without a stabilizing solution (uncontrollable or ill-conditioned model).
    """
    from scipy.linalg import solve_discrete_are  # type: ignore[import-untyped]

    from latentbench.policies import LQR_Q, LQR_R

    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64).reshape(a.shape[0], -1)
    w = np.asarray(probe.linear, dtype=np.float64).T  # (S, d): state = W z + bias
    d = a.shape[0]
    if a.shape != (d, d) or b.shape != (d, 1) or w.shape[1] != d:
        raise ControlError(
            f"learned (A, B) of shapes {a.shape}, {b.shape} do not match the probe's {d}-d latent"
        )
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ControlError("learned (A, B) are not finite")
    q_z = w.T @ np.diag(np.asarray(LQR_Q, dtype=np.float64)) @ w
    q_z = 0.5 * (q_z + q_z.T)
    q_z += QZ_RIDGE * max(float(np.trace(q_z)), 1e-12) / d * np.eye(d)
    r = np.array([[float(LQR_R) * cartpole.PARAMS.force_mag**2]])
    try:
        s = solve_discrete_are(a, b, q_z, r)
        gain = np.linalg.solve(r + b.T @ s @ b, b.T @ s @ a)[0]
    except (np.linalg.LinAlgError, ValueError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ControlError(f"LQR on the learned (A, B) failed: {msg}"[:300]) from None
    if not np.isfinite(gain).all():
        raise ControlError("LQR on the learned (A, B) gave a non-finite gain")
    closed = np.max(np.abs(np.linalg.eigvals(a - b @ gain[None])))
    if not closed < 1.0 + 1e-9:
        raise ControlError(f"LQR on the learned (A, B) is not stabilizing (radius {closed:.4f})")
    z_star = np.linalg.lstsq(w, -np.asarray(probe.bias, dtype=np.float64), rcond=None)[0]
    return LatentLQR(gain, z_star)


def frame_renderer(
    attrs: dict[str, Any], image_size: int | None = None
) -> Callable[[np.ndarray], Tensor]:
    """state (4,) -> frame (C, H, W) uint8 as the dataset renders it (`image_size` overrides)."""
    from latentbench.render import render

    view = attrs.get("view", "crop")
    name = view.get("name", "crop") if isinstance(view, dict) else str(view)
    size = int(attrs["image_size"]) if image_size is None else int(image_size)
    channels, renderer = int(attrs["channels"]), str(attrs.get("renderer", "raster"))

    def frame(state: np.ndarray) -> Tensor:
        img = render(
            np.asarray(state, dtype=np.float64)[None],
            image_size=size,
            channels=channels,
            view=name,
            renderer=renderer,
        )
        return torch.from_numpy(img[0]).permute(2, 0, 1).contiguous()

    return frame


@dataclass
class EpisodeRecord:
    """One recorded episode: true states (T, 4) and probed filtered states (T, 4)."""

    states: list[np.ndarray] = field(default_factory=list)
    probed: list[np.ndarray] = field(default_factory=list)


def _reset_seeds(seed: int, episodes: int) -> np.ndarray:
    return np.random.SeedSequence(int(seed)).generate_state(episodes, dtype=np.uint32)


def run_episodes(
    est: Estimator,
    lqr: LatentLQR,
    attrs: dict[str, Any],
    *,
    episodes: int,
    seed: int,
    probe: Probe | None = None,
    record: EpisodeRecord | None = None,
    max_steps: int = MAX_STEPS,
) -> dict[str, float]:
    """Run the closed-loop episodes; return the `CTRL_COLUMNS`.

    Episode i starts from gymnasium's reset with seed i of SeedSequence(seed) and is filtered by
    `est.online(seed + i)`. The true state reaches the online filter only when the estimator
    declares `needs_states`. `record` (with `probe`) receives episode 0's true and probed states.

    Raises:
        ControlError: the method has no online filter, or it returned a non-finite mean.
    """
    frame = frame_renderer(attrs)
    env = cartpole.make_env()
    steps: list[int] = []
    busy, n_steps = 0.0, 0
    try:
        for ep, reset_seed in enumerate(_reset_seeds(seed, episodes)):
            online = est.online(int(seed) + ep)
            if online is None:
                raise ControlError(f"method {est.name!r} has no online filter")
            env.reset(seed=int(reset_seed))
            state = np.array(env.unwrapped.state, dtype=np.float64)
            u_prev: float | None = None
            n = 0
            while n < max_steps:
                image = frame(state)
                t0 = time.perf_counter()
                z = online.step(image, u_prev, state=state if est.needs_states else None)
                z_np = torch.as_tensor(z).detach().cpu().double().numpy()
                if not np.isfinite(z_np).all():
                    raise ControlError(f"online filter returned a non-finite mean at step {n}")
                a = lqr.action(z_np)
                busy += time.perf_counter() - t0
                if record is not None and ep == 0 and probe is not None:
                    record.states.append(state.copy())
                    record.probed.append(probe.apply(z_np))
                _, _, terminated, truncated, _ = env.step(a)
                state = np.array(env.unwrapped.state, dtype=np.float64)
                u_prev = 2.0 * a - 1.0
                n += 1
                if terminated or truncated:
                    break
            steps.append(n)
            n_steps += n
    finally:
        env.close()
    arr = np.asarray(steps, dtype=np.float64)
    return {
        "ctrl_steps_mean": float(arr.mean()),
        "ctrl_steps_min": float(arr.min()),
        "ctrl_success": float(np.mean(arr >= max_steps)),
        "ctrl_ms_per_step": 1000.0 * busy / max(n_steps, 1),
    }


def random_episodes(episodes: int, seed: int, max_steps: int = MAX_STEPS) -> np.ndarray:
    """Episode lengths (episodes,) under uniform random actions: the reference (about 22)."""
    env = cartpole.make_env()
    rng = np.random.default_rng(int(seed))
    out = []
    try:
        for reset_seed in _reset_seeds(seed, episodes):
            env.reset(seed=int(reset_seed))
            n = 0
            while n < max_steps:
                _, _, terminated, truncated, _ = env.step(int(rng.integers(2)))
                n += 1
                if terminated or truncated:
                    break
            out.append(n)
    finally:
        env.close()
    return np.asarray(out)


def control_columns(
    est: Estimator,
    probe: Probe,
    attrs: dict[str, Any],
    *,
    episodes: int,
    seed: int,
    record: EpisodeRecord | None = None,
) -> dict[str, Any]:
    """The control columns of one run, never raising: NaN and `ctrl_reason` on any failure."""
    row: dict[str, Any] = {c: math.nan for c in CTRL_COLUMNS}
    row["ctrl_reason"] = ""
    try:
        ab = est.dynamics_matrices()
        if ab is None:
            raise ControlError(f"method {est.name!r} has no linear dynamics (A, B)")
        if est.online(int(seed)) is None:
            raise ControlError(f"method {est.name!r} has no online filter")
        lqr = design_lqr(*ab, probe)
        row.update(
            run_episodes(est, lqr, attrs, episodes=episodes, seed=seed, probe=probe, record=record)
        )
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # the control experiment never fails the run
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        reason = msg if isinstance(exc, LatentbenchError) else f"{type(exc).__name__}: {msg}"
        row.update({c: math.nan for c in CTRL_COLUMNS})
        row["ctrl_reason"] = reason[:300]
    return row


def write_gif(
    record: EpisodeRecord,
    attrs: dict[str, Any],
    path: str | Path,
    *,
    size: int = 128,
    fps: int = 50,
) -> int:
    """Write the recorded episode as an animated GIF; return the number of frames.

    Each frame is the true state in the dataset's view at `size` pixels, with the probed
    filtered estimate drawn over it as a faint ghost (a blend of the two renderings).
    """
    from PIL import Image

    from latentbench.render import render

    if not record.states:
        raise ControlError("no recorded episode to write")
    view = attrs.get("view", "crop")
    kw: dict[str, Any] = {
        "image_size": size,
        "channels": 3,
        "view": view.get("name", "crop") if isinstance(view, dict) else str(view),
    }
    true = render(np.stack(record.states), renderer=str(attrs.get("renderer", "raster")), **kw)
    probed = np.stack(record.probed).astype(np.float64)
    shown = np.isfinite(probed).all(1) & (np.abs(probed[:, 0]) < 10) & (np.abs(probed[:, 2]) < 10)
    ghost = np.full_like(true, 255)
    if shown.any():
        ghost[shown] = render(probed[shown], **kw)
    img = true.astype(np.float32)
    dark = (255.0 - ghost.astype(np.float32).mean(-1, keepdims=True)) / 255.0
    tint = np.array([255.0, 80.0, 80.0], dtype=np.float32)  # the estimate in red
    img = img * (1 - 0.45 * dark) + tint * 0.45 * dark
    frames = [Image.fromarray(f) for f in np.clip(img, 0, 255).astype(np.uint8)]
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return len(frames)
