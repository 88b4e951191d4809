"""The nuisance tasks' generators: missing frames, pixel noise with camera jitter, distractors.

Each nuisance task keeps the standard task's physics, policy, seeds and split, so its states
are the standard dataset's to the byte (the EKF oracle, which sees noisy true states, scores
the same); only what the frames show changes. Every draw here comes from its own seeded
stream (`nuisance_rng`), never from the rollout's.

- dropout (KVAE's two masks): every frame after an episode's first `FIRST_SEEN` is missing
  independently with probability p (the severity), and every test segment (the preset's
  `eval_length` frames, from each test episode's start, as `compare` cuts them) has one
  contiguous gap of `GAP` missing frames, starting after the segment's first `FIRST_SEEN`.
- noise (RKN's drifting noise, Jonschkowski et al.'s pixel noise and shifted frames): each
  frame's Gaussian pixel noise has a standard deviation that follows a random walk reflected
  into [0, sigma_max] (the severity, of full scale), plus a camera shake of up to
  `JITTER_PX` image pixels on each axis (the frame shifted, its border replicated).
- distractors (Kloss et al.'s occluding discs): 3 to 5 discs per episode, of random radius
  and grey shade, moving at constant velocity and bouncing off the image's borders; the
  first, third and fifth are drawn in front of the cart and pole, the second and fourth
  behind (so every episode has both, and the renderer paints each disc once). The severity is
  the largest radius as a fraction of the image side.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "FIRST_SEEN",
    "GAP",
    "JITTER_PX",
    "WALK_STEP",
    "MAX_DISCS",
    "nuisance_rng",
    "dropout_mask",
    "noise_levels",
    "jitter_offsets",
    "shake_and_noise",
    "distractor_discs",
    "describe_nuisance",
    "NOISE_BINS",
    "GROUPS",
    "step_groups",
    "distractor_targets",
]

FIRST_SEEN = 5  #: frames at the start of every episode (and of every test gap's segment) seen
GAP = 20  #: frames of the contiguous gap in every test segment
JITTER_PX = 2  #: the camera shake's largest shift per axis, image pixels
WALK_STEP = 0.1  #: the noise level's random-walk step, a fraction of sigma_max, per frame
MAX_DISCS = 5  #: discs per episode at most (at least 3); absent ones have radius 0
_MIN_DISCS = 3
NOISE_BINS = 4  #: the noise task's steps are scored in four equal bins of [0, sigma_max]
#: every step group a task can name, in column order (`step_groups`)
GROUPS = ("missing", *(f"noise{k}" for k in range(1, NOISE_BINS + 1)))
_SPEED = (0.3, 1.0)  #: disc speed range, image pixels per step at 32 px (scaled with the side)
_SHADE = (0.1, 0.8)  #: disc grey level range (0 black, 1 white)


def nuisance_rng(seed: int, task: str) -> np.random.Generator:
    """The nuisance draws' own stream for a dataset's seed and task (not the rollout's)."""
    key = int.from_bytes(task.encode()[:8].ljust(8, b"\0"), "little")
    return np.random.default_rng(np.random.SeedSequence([seed, 31, key]))


def _starts(lengths: np.ndarray) -> np.ndarray:
    return np.cumsum(lengths) - lengths


def dropout_mask(
    lengths: np.ndarray,
    test_episode: np.ndarray,
    p: float,
    rng: np.random.Generator,
    segment: int,
) -> np.ndarray:
    """Which frames are observed.

    Arguments:
        lengths: (E,) episode lengths, in file order.
        test_episode: (E,) bool, the episodes of the test split.
        p: probability that a frame after an episode's first FIRST_SEEN is missing.
        segment: the test segments' length (the preset's eval_length), at least
            FIRST_SEEN + GAP.

    Returns:
        (F,) uint8, 1 where the frame is observed.
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    n = int(lengths.sum())
    step = np.arange(n) - np.repeat(_starts(lengths), lengths)
    observed = (rng.random(n) >= p) | (step < FIRST_SEEN)
    if segment < FIRST_SEEN + GAP:
        raise ValueError(f"segment must be at least {FIRST_SEEN + GAP} frames, got {segment}")
    for e in np.flatnonzero(test_episode):
        a, length = int(_starts(lengths)[e]), int(lengths[e])
        for seg in range(0, length - segment + 1, segment):  # the segments `compare` scores
            g = int(rng.integers(FIRST_SEEN, segment - GAP + 1))
            observed[a + seg + g : a + seg + g + GAP] = False
    return observed.astype(np.uint8)


def noise_levels(lengths: np.ndarray, sigma_max: float, rng: np.random.Generator) -> np.ndarray:
    """Each frame's pixel-noise standard deviation (of full scale): (F,) float32.

    Per episode a random walk with N(0, (WALK_STEP sigma_max)^2) steps from a uniform start,
    reflected into [0, sigma_max].
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    n = int(lengths.sum())
    steps = rng.normal(0.0, WALK_STEP * sigma_max, n)
    starts = _starts(lengths)
    steps[starts] = rng.uniform(0.0, sigma_max, len(lengths))
    walk = np.cumsum(steps)
    walk -= np.repeat(walk[starts] - steps[starts], lengths)  # restart the sum per episode
    if sigma_max <= 0:
        return np.zeros(n, dtype=np.float32)
    m = np.mod(walk, 2 * sigma_max)  # reflect into [0, sigma_max]
    return np.where(m > sigma_max, 2 * sigma_max - m, m).astype(np.float32)


def jitter_offsets(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) int8 camera shifts (rows, columns), uniform in [-JITTER_PX, JITTER_PX]."""
    return rng.integers(-JITTER_PX, JITTER_PX + 1, (n, 2)).astype(np.int8)


def shake_and_noise(
    images: np.ndarray, jitter: np.ndarray, levels: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Frames seen through a shaking camera and a noisy sensor.

    Arguments:
        images: (F, H, W, C) uint8 clean frames.
        jitter: (F, 2) shifts (rows, columns): the frame's content moves by them, the border
            replicated.
        levels: (F,) noise standard deviations, of full scale.

    Returns:
        (F, H, W, C) uint8: shifted, plus N(0, (255 level)^2) per pixel, rounded and clipped.
    """
    f, h, w, _ = images.shape
    j = JITTER_PX
    padded = np.pad(images, ((0, 0), (j, j), (j, j), (0, 0)), mode="edge")
    out = np.empty(images.shape, dtype=np.float32)
    for dy in range(-j, j + 1):
        for dx in range(-j, j + 1):
            sel = np.flatnonzero((jitter[:, 0] == dy) & (jitter[:, 1] == dx))
            if len(sel):
                out[sel] = padded[sel, j - dy : j - dy + h, j - dx : j - dx + w]
    chunk = 4096  # frames of noise drawn at a time
    for a in range(0, f, chunk):
        part = out[a : a + chunk]
        noise = rng.standard_normal(part.shape, dtype=np.float32)
        part += noise * (255.0 * levels[a : a + chunk, None, None, None])
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def distractor_discs(
    lengths: np.ndarray, image_size: int, severity: float, rng: np.random.Generator
) -> np.ndarray:
    """The distractors of every frame: (F, MAX_DISCS, 5) float32.

    Per disc [x, y, radius, shade, front]: centre in image pixels (x from the left edge, y
    from the top), radius in image pixels (0: no disc in that slot), grey level in [0, 1],
    front 1 where the disc is drawn in front of the cart and pole (slots 1, 3, 5; slots 2 and
    4 are behind). Per episode 3 to 5 discs,
    radius uniform in [0.5, 1] x severity x image_size, speed uniform in 0.3 to 1 pixel per
    step at 32 px (scaled with the side), starting anywhere in the image and bouncing off its
    borders.
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    n_ep, size = len(lengths), float(image_size)
    count = rng.integers(_MIN_DISCS, MAX_DISCS + 1, n_ep)
    k = np.arange(MAX_DISCS)
    radius = rng.uniform(0.5, 1.0, (n_ep, MAX_DISCS)) * severity * size
    radius *= k[None, :] < count[:, None]
    shade = rng.uniform(*_SHADE, (n_ep, MAX_DISCS))
    front = np.broadcast_to(k % 2 == 0, (n_ep, MAX_DISCS)).astype(np.float64)
    start = rng.uniform(0.0, size, (n_ep, MAX_DISCS, 2))
    angle = rng.uniform(0.0, 2 * np.pi, (n_ep, MAX_DISCS))
    speed = rng.uniform(*_SPEED, (n_ep, MAX_DISCS)) * size / 32.0
    vel = speed[..., None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    ep = np.repeat(np.arange(n_ep), lengths)
    step = (np.arange(int(lengths.sum())) - np.repeat(_starts(lengths), lengths)).astype(float)
    pos = start[ep] + vel[ep] * step[:, None, None]
    m = np.mod(pos, 2 * size)  # bounce: reflect into [0, size]
    pos = np.where(m > size, 2 * size - m, m)
    out = np.concatenate(
        [pos, radius[ep][..., None], shade[ep][..., None], front[ep][..., None]], axis=-1
    )
    return out.astype(np.float32)


def describe_nuisance(arrays: dict[str, np.ndarray]) -> str:
    """One line of statistics of a dataset's nuisance arrays (`latentbench info`)."""
    parts = []
    if "observed" in arrays:
        parts.append(f"observed {float(np.mean(arrays['observed'])):.3f} of the frames")
    if "noise_level" in arrays:
        lv = arrays["noise_level"]
        parts.append(
            f"noise std {float(lv.min()):.3f} to {float(lv.max()):.3f} "
            f"(mean {float(lv.mean()):.3f}) of full scale, "
            f"mean |step| {float(np.abs(np.diff(lv)).mean()):.4f}"
        )
    if "jitter" in arrays:
        parts.append(f"camera shift up to {int(np.abs(arrays['jitter']).max())} px")
    if "distractors" in arrays:
        d = arrays["distractors"]
        present = d[..., 2] > 0
        parts.append(
            f"{float(present.sum(1).mean()):.2f} discs per frame, radius "
            f"{float(d[..., 2][present].min()):.2f} to {float(d[..., 2][present].max()):.2f} px, "
            f"{float(d[..., 4][present].mean()):.2f} of them in front"
        )
    return "; ".join(parts)


def step_groups(
    kind: str, nuisance: dict[str, np.ndarray], frames: np.ndarray, severity: float
) -> dict[str, np.ndarray]:
    """The groups of test steps a nuisance task scores on their own.

    Arguments:
        kind: the task's nuisance ("" for a clean task: no groups).
        nuisance: the dataset's nuisance arrays (F, ...).
        frames: (N, T) file frame indices of the test segments' steps.
        severity: the dataset's severity (sigma_max of the noise task).

    Returns:
        name -> (N, T) bool: dropout "missing" (the frames no estimator saw); noise "noise1" to
        "noise4", the steps whose noise level lies in the k-th quarter of [0, sigma_max]
        (the last closed).
    """
    if kind == "dropout":
        return {"missing": nuisance["observed"][frames] == 0}
    if kind == "noise":
        level = nuisance["noise_level"][frames].astype(np.float64)
        k = np.floor(level / max(severity, 1e-12) * NOISE_BINS).clip(0, NOISE_BINS - 1)
        return {f"noise{i + 1}": k == i for i in range(NOISE_BINS)}
    return {}


def distractor_targets(nuisance: dict[str, np.ndarray], frames: np.ndarray) -> np.ndarray:
    """(N, T, 6) image positions (x, y) of the three discs every episode has, at `frames`."""
    d = nuisance["distractors"][frames][..., :_MIN_DISCS, :2]
    return d.reshape(*frames.shape, 2 * _MIN_DISCS).astype(np.float64)
