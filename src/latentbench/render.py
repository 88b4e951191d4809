"""CartPole frames from states: a vectorized torch rasterizer and gymnasium's own renderer.

Both renderers draw gymnasium's `CartPoleEnv.render` scene (600x400 screen, white background,
black cart, pole (202, 152, 101), axle (129, 132, 203), a black 1-pixel track line drawn last),
take the same square region of the screen (a `View`), average it down to `image_size` pixels
with an exact box filter, and round to uint8 the same way.

Coordinates. "Screen" coordinates are gymnasium's pixels before its vertical flip: X to the
right, Y up, screen pixel (c, r) covering [c, c+1] x [r, r+1]. pygame's gfxdraw truncates vertex
coordinates to integers and fills every pixel whose integer coordinate lies in the closed
polygon, so each shape covers half a screen pixel more on every side than its geometry
(measured: the cart fills 51x31 pixels, the upright pole 11x126, the axle disc 11 rows). The
rasterizer draws those footprints, centred on the unrounded cart position, so the picture moves
smoothly with the state instead of in whole screen pixels.

The rasterizer computes each shape's box-filter coverage of each output pixel directly:
exact for the cart, the track line and the axle disc. For the rotated pole it is the product of
the coverages of the two slabs that bound it, each with a linear edge profile where the exact
one has quadratic ends (at most tan(theta) / 8 of a pixel off, on edge pixels); the product is
exact except on pixels that hold a corner. Shapes are composited in gymnasium's draw order with
alpha = coverage. Measured against `render_gymnasium`: 0.03 to 0.1% of full scale mean
absolute difference per frame.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from latentbench.errors import UsageError

__all__ = [
    "View",
    "VIEWS",
    "DEFAULT_VIEW",
    "RENDERERS",
    "SCREEN_WIDTH",
    "SCREEN_HEIGHT",
    "SCALE",
    "resolve_view",
    "render",
    "render_raster",
    "render_raster_torch",
    "render_gymnasium",
    "in_view",
    "motion_pixels_per_std",
]

SCREEN_WIDTH = 600
SCREEN_HEIGHT = 400
SCALE = SCREEN_WIDTH / 4.8  # screen pixels per metre (gymnasium: screen_width / (2 * x_threshold))

# gymnasium's scene geometry in screen pixels, each footprint grown by half a pixel (module doc).
_GROW = 0.5
_CART_HALF_W = 25.0 + _GROW
_CART_Y = (85.0, 116.0)  # carty - 15 .. carty + 15, grown: pixel rows 85..115
_AXLE_Y = 107.5  # carty + cartheight / 4
_POLE_HALF_W = 5.0 + _GROW
_POLE_ALONG = (-5.0 - _GROW, 120.0 + _GROW)  # from the axle along the pole
_POLE_TIP = 120.0  # geometric distance from the axle to the middle of the pole's top edge
_AXLE_R = 5.0 + _GROW
_TRACK_Y = (100.0, 101.0)  # pixel row 100
_WHITE = (255.0, 255.0, 255.0)
_CART_RGB = (0.0, 0.0, 0.0)
_POLE_RGB = (202.0, 152.0, 101.0)
_AXLE_RGB = (129.0, 132.0, 203.0)
_TRACK_RGB = (0.0, 0.0, 0.0)
_LUMA = (0.299, 0.587, 0.114)  # ITU-R 601
# render() caps a raster batch at this many output values (16 MiB of float32 per buffer):
# larger buffers are mmap-ed afresh for every batch and the page faults of first touching them
# cost more than the drawing (measured in bench/render.py: 4096 frames of 64x64 with
# distractors drew at half the speed of 1024)
_BATCH_FLOATS = 1 << 22


@dataclass(frozen=True)
class View:
    """Square region of gymnasium's 600x400 screen that becomes the image (screen pixels, y up)."""

    width: float = 300.0
    """Side of the square in screen pixels, centred horizontally on the screen (x = 0)."""
    center_y: float = 150.0
    """Screen y (from the bottom) of the square's centre."""
    clip: bool = True
    """Clip the scene to gymnasium's 600x400 screen as pygame does (white beyond it); False
    draws the scene on an unbounded canvas (the swing-up view: the hanging pole reaches 18
    screen pixels below the screen's bottom edge). Only the raster renderer can draw that."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.width) and self.width > 0):
            raise UsageError(f"view width must be a positive number, got {self.width}")
        if not math.isfinite(self.center_y):
            raise UsageError(f"view center_y must be a finite number, got {self.center_y}")

    @property
    def left(self) -> float:
        """Screen x of the square's left edge."""
        return SCREEN_WIDTH / 2 - self.width / 2

    @property
    def bottom(self) -> float:
        """Screen y of the square's bottom edge."""
        return self.center_y - self.width / 2


# crop: screen rows 0..299 from the bottom and columns 150..449. The scene spans y 85 (cart
# bottom) to 228 (pole top, upright), so the margins are 85 below and 72 above; the cart body
# stays in view for |x| < 0.996. full: the whole screen width, 100 white rows above and below.
# swingup: a square centred on the axle (y 107.5), which the pole's footprint (its corners
# 125.6 screen pixels from the axle) leaves by no angle: 251 pixels are the least side that
# holds the pole at every angle; 480 also hold the swing-up policy's cart travel, the whole pole
# in view for |x| <= 0.915 m (the policy's braking bounds keep |x| under about 0.9). Not clipped
# to the screen (`View.clip`).
VIEWS: dict[str, View] = {
    "crop": View(300.0, 150.0),
    "full": View(600.0, 200.0),
    "swingup": View(480.0, 107.5, clip=False),
}
DEFAULT_VIEW = "crop"
RENDERERS = ("raster", "gymnasium")


def resolve_view(view: str | View) -> View:
    """Return the `View` named by `view` (a key of VIEWS) or `view` itself."""
    if isinstance(view, View):
        return view
    if isinstance(view, str) and view in VIEWS:
        return VIEWS[view]
    raise UsageError(f"unknown view {view!r}; choose one of {', '.join(VIEWS)}")


def _check_size(image_size: int, channels: int) -> None:
    if isinstance(image_size, bool) or not isinstance(image_size, int | np.integer):
        raise UsageError(f"image_size must be an integer, got {image_size!r}")
    if not 8 <= image_size <= 256:
        raise UsageError(f"image_size must be between 8 and 256, got {image_size}")
    if channels not in (1, 3):
        raise UsageError(f"channels must be 1 (grayscale) or 3 (RGB), got {channels!r}")


def _check_states(states: np.ndarray) -> np.ndarray:
    arr = np.asarray(states, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise UsageError(f"states must have shape (N, 4), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise UsageError("states contain NaN or infinite values")
    return arr


def _colors(channels: int) -> np.ndarray:
    """(5, C) float colours: white, cart, pole, axle, track (luma when C == 1)."""
    rgb = np.array([_WHITE, _CART_RGB, _POLE_RGB, _AXLE_RGB, _TRACK_RGB], dtype=np.float64)
    return rgb if channels == 3 else rgb @ np.array(_LUMA)[:, None]


# ---------------------------------------------------------------------------------------------
# rasterizer
# ---------------------------------------------------------------------------------------------


def _overlap(
    lo: torch.Tensor | float, hi: torch.Tensor | float, cells: torch.Tensor
) -> torch.Tensor:
    """Length of [lo, hi] inside each unit cell [k, k+1] (broadcast), in [0, 1]."""
    lo_t = torch.as_tensor(lo, dtype=cells.dtype, device=cells.device)
    hi_t = torch.as_tensor(hi, dtype=cells.dtype, device=cells.device)
    return (torch.minimum(hi_t, cells + 1) - torch.maximum(lo_t, cells)).clamp_(0.0, 1.0)


def _rows(y_lo: float, y_hi: float, view: View, n: int) -> tuple[int, int, float, float]:
    """Image rows touched by screen y in [y_lo, y_hi]: first, stop, and the image-row
    coordinates (counting down from the top) of y_hi and y_lo."""
    s = view.width / n
    v_lo = (view.bottom + view.width - y_hi) / s
    v_hi = (view.bottom + view.width - y_lo) / s
    r0 = min(max(math.floor(v_lo), 0), n)
    r1 = min(max(math.ceil(v_hi), r0), n)
    return r0, r1, v_lo, v_hi


def _window(u_lo: torch.Tensor, width: float, n: int) -> tuple[torch.Tensor, int]:
    """Per-frame column window covering [u_lo, u_lo + width]: (first column (N,), columns)."""
    kw = min(math.ceil(width) + 2, n)
    j0 = torch.floor(u_lo).clamp_(0, n - kw)
    return j0, kw


def _paint(
    img: torch.Tensor, r0: int, j0: torch.Tensor, cover: torch.Tensor, color: torch.Tensor
) -> None:
    """Composite `color` with alpha `cover` (N, k, kw) into img[:, r0:r0+k, j0:j0+kw] in place."""
    n_frames, k, kw = cover.shape
    if k == 0:
        return
    band = img[:, r0 : r0 + k]
    cols = j0.long()[:, None] + torch.arange(kw, device=img.device)
    index = cols[:, None, :, None].expand(n_frames, k, kw, img.shape[-1])
    local = torch.gather(band, 2, index)
    local.lerp_(color.expand_as(local), cover[..., None])
    band.scatter_(2, index, local)


def _cart_cover(cx: torch.Tensor, view: View, n: int) -> tuple[int, torch.Tensor, torch.Tensor]:
    """Cart coverage: (first row, first column (N,), coverage (N, k, kw)); exact box filter."""
    s = view.width / n
    r0, r1, v_lo, v_hi = _rows(*_CART_Y, view, n)
    u_lo = (cx - _CART_HALF_W - view.left) / s
    j0, kw = _window(u_lo, 2 * _CART_HALF_W / s, n)
    cols = j0[:, None] + torch.arange(kw, device=cx.device, dtype=cx.dtype)
    ox = _overlap(u_lo[:, None], u_lo[:, None] + 2 * _CART_HALF_W / s, cols)
    rows = torch.arange(r0, r1, device=cx.device, dtype=cx.dtype)
    oy = _overlap(v_lo, v_hi, rows)
    return r0, j0, oy[None, :, None] * ox[:, None, :]


def _pole_cover(
    cx: torch.Tensor, theta: torch.Tensor, view: View, n: int
) -> tuple[int, torch.Tensor, torch.Tensor]:
    """Pole coverage (first row, first column (N,), coverage (N, k, kw)).

    The rotated rectangle's coverage is the product of its two slab coverages, each the
    overlap of the pixel's projected footprint (width a = max(|cos|, |sin|)) with the slab.
    """
    s = view.width / n
    sin, cos = torch.sin(theta), torch.cos(theta)
    across = torch.tensor([-1.0, -1.0, 1.0, 1.0], dtype=cx.dtype, device=cx.device) * _POLE_HALF_W
    along = torch.tensor(_POLE_ALONG * 2, dtype=cx.dtype, device=cx.device)
    corner_dx = across * cos[:, None] + along * sin[:, None]  # (N, 4) screen offsets
    corner_dy = -across * sin[:, None] + along * cos[:, None]
    y_lo, y_hi = _AXLE_Y + float(corner_dy.min()), _AXLE_Y + float(corner_dy.max())
    r0, r1, _, _ = _rows(y_lo, y_hi, view, n)
    u_lo = (cx + corner_dx.min(1).values - view.left) / s
    span = float((corner_dx.max(1).values - corner_dx.min(1).values).max()) / s
    j0, kw = _window(u_lo, span, n)
    # pixel centres relative to the axle, in image pixels
    dx = view.left + (j0[:, None] + torch.arange(kw, device=cx.device) + 0.5) * s - cx[:, None]
    rows = torch.arange(r0, r1, device=cx.device, dtype=cx.dtype)
    dy = view.bottom + view.width - (rows + 0.5) * s - _AXLE_Y  # (k,)
    dx, dy = dx / s, dy / s
    a = torch.maximum(sin.abs(), cos.abs())[:, None, None]
    half = 0.5 * a
    t_along = (dy[None, :] * cos[:, None])[:, :, None] + (dx * sin[:, None])[:, None, :]
    t_across = (-dy[None, :] * sin[:, None])[:, :, None] + (dx * cos[:, None])[:, None, :]
    lo, hi = _POLE_ALONG[0] / s, _POLE_ALONG[1] / s
    w = _POLE_HALF_W / s
    s_along = (t_along + half).clamp_(lo, hi) - (t_along - half).clamp_(lo, hi)
    s_across = (t_across + half).clamp_(-w, w) - (t_across - half).clamp_(-w, w)
    return r0, j0, s_along.mul_(s_across).div_(a * a)


def _disc_area_below(t: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Area of the unit disc with x <= t and y <= w (broadcast), exact."""

    def prim(z: torch.Tensor) -> torch.Tensor:  # antiderivative of sqrt(1 - z^2)
        return 0.5 * (z * torch.sqrt((1 - z * z).clamp_min(0.0)) + torch.asin(z))

    t = t.clamp(-1.0, 1.0)
    w = w.clamp(-1.0, 1.0)
    c = torch.sqrt((1 - w * w).clamp_min(0.0))
    t1 = torch.maximum(torch.minimum(t, c), -c)
    inner = w * (t1 + c) + prim(t1) + prim(c)  # |x| < c: chord part below y = w
    outer = 2 * (prim(torch.minimum(t, -c)) + math.pi / 4 + prim(torch.maximum(t, c)) - prim(c))
    return inner + torch.where(w >= 0, outer, torch.zeros_like(outer))


def _disc_cells(
    uc: torch.Tensor,
    vc: torch.Tensor,
    r: torch.Tensor,
    col0: torch.Tensor,
    row0: torch.Tensor,
    kw: int,
    k: int,
) -> torch.Tensor:
    """Exact area of discs inside the cells of pixel windows: (N, k, kw).

    Arguments:
        uc, vc, r: (N,) centres (column, row; image pixels) and radii (> 0).
        col0, row0: (N,) the windows' first column and row.
        kw, k: the windows' columns and rows.
    """
    cols = col0[:, None] + torch.arange(kw + 1, device=uc.device, dtype=uc.dtype)
    rows = row0[:, None] + torch.arange(k + 1, device=uc.device, dtype=uc.dtype)
    tt = ((cols - uc[:, None]) / r[:, None])[:, None, :]
    ww = ((rows - vc[:, None]) / r[:, None])[:, :, None]
    f = _disc_area_below(tt, ww)  # (N, k+1, kw+1)
    area = f[:, 1:, 1:] - f[:, 1:, :-1] - f[:, :-1, 1:] + f[:, :-1, :-1]
    return area.mul_((r * r)[:, None, None]).clamp_(0.0, 1.0)


def _axle_cover(cx: torch.Tensor, view: View, n: int) -> tuple[int, torch.Tensor, torch.Tensor]:
    """Axle disc coverage (first row, first column (N,), coverage (N, k, kw)); exact."""
    s = view.width / n
    r_px = _AXLE_R / s
    r0, r1, _, _ = _rows(_AXLE_Y - _AXLE_R, _AXLE_Y + _AXLE_R, view, n)
    uc = (cx - view.left) / s
    vc = torch.full_like(uc, (view.bottom + view.width - _AXLE_Y) / s)
    j0, kw = _window(uc - r_px, 2 * r_px, n)
    area = _disc_cells(uc, vc, torch.full_like(uc, r_px), j0, torch.full_like(uc, r0), kw, r1 - r0)
    return r0, j0, area


_Disc = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def _disc_windows(discs: torch.Tensor, n: int) -> list[_Disc]:
    """Each distractor slot's coverage, computed once for both layers, every slot at once.

    Arguments:
        discs: (N, K, 5) [column, row, radius, shade, front] in image pixels (radius 0: none).

    Returns:
        per slot with a disc in some frame: the flat pixel indices of its window (N, k * k),
        its coverage there (N, k * k), shade (N,) in [0, 255] and front (N,) bool.
    """
    used = (discs[..., 2] > 0).any(0)
    if not bool(used.any()):
        return []
    d = discs[:, used].transpose(0, 1).contiguous()  # (S, N, 5): a slot's rows contiguous
    r = d[..., 2]
    # a pixel is covered where its centre lies within r + 1/2 of the disc's: the columns
    # floor(u - r) .. ceil(u + r) - 1, at most ceil(2 r) + 1 of them
    kw = min(math.ceil(2 * float(r.max())) + 1, n)
    j0 = torch.floor(d[..., 0] - r).clamp_(0, n - kw)
    i0 = torch.floor(d[..., 1] - r).clamp_(0, n - kw)
    ar = torch.arange(kw, device=d.device, dtype=d.dtype) + 0.5
    du = (j0[..., None] + ar - d[..., :1]).square_()  # (S, N, kw) squared offsets of the centres
    dv = (i0[..., None] + ar - d[..., 1:2]).square_()
    # the linear-ramp coverage (1 inside r - 1/2 of the centre, 0 beyond r + 1/2): within a
    # few hundredths of the exact area per edge pixel, and 6x cheaper than it; an empty slot
    # (r = 0) gets an edge at -inf, so no coverage
    edge = torch.where(r > 0, r + 0.5, -math.inf)[..., None, None]
    dist = (dv[..., :, None] + du[..., None, :]).sqrt_()
    cover = torch.sub(edge, dist, out=dist).clamp_(0.0, 1.0).flatten(2)  # (S, N, k * k)
    cells = torch.arange(kw, device=d.device)
    offsets = (cells[:, None] * n + cells).flatten()
    flat = (i0.long() * n + j0.long())[..., None] + offsets  # (S, N, k * k)
    shade, front = 255.0 * d[..., 3], d[..., 4] > 0.5
    return list(zip(flat, cover, shade, front, strict=True))


def _paint_discs(
    img: torch.Tensor, windows: list[_Disc], front: bool, blank: torch.Tensor | None = None
) -> None:
    """Composite the distractor discs of one layer (behind or in front) into img in place.

    Arguments:
        img: (N, n, n, C) float frames, contiguous.
        windows: `_disc_windows` of the frames' discs.
        blank: (C,) the colour every pixel of img has, if it is still one colour (the
            background before the discs behind the scene): the first disc then reads no
            pixels.
    """
    n_frames, channels = img.shape[0], img.shape[-1]
    flat = img.view(n_frames, -1)  # a 2-d gather: several times faster than a 3-d one
    chan = torch.arange(channels, device=img.device)
    for idx, cover, shade, is_front in windows:
        sel = is_front if front else ~is_front
        if not bool(sel.any()):
            continue
        index = idx if channels == 1 else (idx[..., None] * channels + chan).flatten(1)
        if blank is None:
            local = torch.gather(flat, 1, index)  # (N, k * k * C)
        else:
            local = blank.repeat(index.shape[1] // channels).expand(n_frames, -1).clone()
            blank = None
        alpha = cover if bool(sel.all()) else cover * sel[:, None]
        alpha = alpha if channels == 1 else alpha.repeat_interleave(channels, dim=1)
        local.lerp_(shade[:, None].expand_as(local), alpha)
        flat.scatter_(1, index, local)


def _static_cover(
    x_lo: float, x_hi: float, y_lo: float, y_hi: float, view: View, n: int, device: torch.device
) -> torch.Tensor:
    """(n, n) coverage of a fixed screen rectangle (exact box filter)."""
    s = view.width / n
    _, _, v_lo, v_hi = _rows(y_lo, y_hi, view, n)
    cells = torch.arange(n, device=device, dtype=torch.float32)
    ox = _overlap((x_lo - view.left) / s, (x_hi - view.left) / s, cells)
    return _overlap(v_lo, v_hi, cells)[:, None] * ox[None, :]


def _quantize_torch(img: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Round half up and clamp to uint8 (both renderers; consumes `img`), into `out` if given.

    The cast truncates toward zero, which is the floor on the clamped, non-negative values.
    """
    img.add_(0.5).clamp_(0.0, 255.0)
    return img.to(torch.uint8) if out is None else out.copy_(img)


def render_raster_torch(
    states: torch.Tensor,
    *,
    image_size: int,
    channels: int,
    view: str | View = DEFAULT_VIEW,
    discs: torch.Tensor | None = None,
) -> torch.Tensor:
    """Rasterize one batch of frames on the states' device, float32, no per-frame loop.

    Arguments:
        states: (N, 4) float tensor (x, x_dot, theta, theta_dot), any device.
        image_size: output side H = W (8..256).
        channels: 1 (ITU-R 601 luma) or 3 (RGB).
        view: a `View` or a key of VIEWS.
        discs: (N, K, 5) distractor discs [column, row, radius, shade, front] in image pixels
            (`tasks.nuisance.distractor_discs`), or None: grey discs composited with their
            exact coverage, those with front 0 behind the scene, the others over it.

    Returns:
        (N, H, W, C) uint8 tensor on the states' device.
    """
    _check_size(image_size, channels)
    vw = resolve_view(view)
    if states.ndim != 2 or states.shape[1] != 4:
        raise UsageError(f"states must have shape (N, 4), got {tuple(states.shape)}")
    if not bool(torch.isfinite(states).all()):
        raise UsageError("states contain NaN or infinite values")
    n, dev = image_size, states.device
    out = torch.full((states.shape[0], n, n, channels), 255, dtype=torch.uint8, device=dev)
    if states.shape[0] == 0:
        return out
    colors = torch.tensor(_colors(channels), dtype=torch.float32, device=dev)
    st = states.to(torch.float32)
    cx = st[:, 0] * SCALE + SCREEN_WIDTH / 2
    layers = [_cart_cover(cx, vw, n), _pole_cover(cx, st[:, 2], vw, n), _axle_cover(cx, vw, n)]
    t0, t1, _, _ = _rows(*_TRACK_Y, vw, n)
    # only the rows the scene touches are composited (every row with distractors); the rest
    # stays white
    b0 = min([t0] + [r0 for r0, _, cov in layers if cov.shape[1]])
    b1 = max([t1] + [r0 + cov.shape[1] for r0, _, cov in layers if cov.shape[1]])
    if discs is not None:
        b0, b1 = 0, n
    if b1 <= b0:
        return out
    img = torch.empty((states.shape[0], b1 - b0, n, channels), dtype=torch.float32, device=dev)
    img[:] = colors[0]
    windows = []
    if discs is not None:
        windows = _disc_windows(discs.to(device=dev, dtype=torch.float32), n)
        _paint_discs(img, windows, front=False, blank=colors[0])
    for color, (r0, j0, cov) in zip(colors[1:4], layers, strict=True):
        _paint(img, r0 - b0, j0, cov, color)
    line = _static_cover(0.0, SCREEN_WIDTH, *_TRACK_Y, vw, n, dev)[t0:t1, :, None]
    img[:, t0 - b0 : t1 - b0].lerp_(colors[4].expand(line.shape[:2] + (channels,)), line)
    if vw.clip and (
        vw.left < 0
        or vw.bottom < 0
        or vw.left + vw.width > SCREEN_WIDTH
        or vw.bottom + vw.width > SCREEN_HEIGHT
    ):  # pygame clips to the screen; the rest of the region is white
        screen = _static_cover(0.0, SCREEN_WIDTH, 0.0, SCREEN_HEIGHT, vw, n, dev)[b0:b1]
        img.lerp_(colors[0].expand_as(img), (1 - screen)[..., None])
    if discs is not None:
        _paint_discs(img, windows, front=True)
    _quantize_torch(img, out[:, b0:b1])
    return out


def render_raster(
    states: np.ndarray,
    *,
    image_size: int,
    channels: int,
    view: str | View,
    device: str | torch.device = "cpu",
    discs: np.ndarray | None = None,
) -> np.ndarray:
    """Rasterize one batch of frames with torch (see `render_raster_torch`).

    Arguments:
        states: (N, 4) float states (x, x_dot, theta, theta_dot).
        image_size: output side H = W.
        channels: 1 or 3.
        view: the screen region to show.
        device: torch device to compute on.
        discs: (N, K, 5) distractor discs, or None (see `render_raster_torch`).

    Returns:
        (N, H, W, C) uint8 images.
    """
    t = torch.as_tensor(_check_states(states), device=device)
    d = None if discs is None else torch.as_tensor(np.asarray(discs, dtype=np.float32))
    out = render_raster_torch(t, image_size=image_size, channels=channels, view=view, discs=d)
    return out.cpu().numpy()


# ---------------------------------------------------------------------------------------------
# gymnasium reference
# ---------------------------------------------------------------------------------------------


def _box_weights(lo: float, size: float, n: int, length: int) -> np.ndarray:
    """(n, length) weights: output cell k = [lo + k size/n, lo + (k+1) size/n] over source
    pixels [c, c+1], c < length, each row divided by the cell size (exact area average)."""
    edges = lo + np.arange(n + 1) * (size / n)
    c = np.arange(length)
    ov = np.minimum(edges[1:, None], c + 1) - np.maximum(edges[:-1, None], c)
    return np.clip(ov, 0.0, None) / (size / n)


class _Resizer:
    """Exact box average of a gymnasium frame's view region down to (n, n, C), in torch."""

    def __init__(self, view: View, n: int, channels: int) -> None:
        # image row 0 is the top; frame row 0 is the top of the screen (y = 399..400)
        wy = _box_weights(view.bottom, view.width, n, SCREEN_HEIGHT)[::-1, ::-1]
        wx = _box_weights(view.left, view.width, n, SCREEN_WIDTH)
        rows, cols = np.nonzero(wy.any(0))[0], np.nonzero(wx.any(0))[0]
        self.rows = slice(rows[0], rows[-1] + 1) if rows.size else slice(0, 0)
        self.cols = slice(cols[0], cols[-1] + 1) if cols.size else slice(0, 0)
        self.wy = torch.tensor(wy[:, self.rows].copy(), dtype=torch.float32)
        self.wx_t = torch.tensor(wx[:, self.cols].T.copy(), dtype=torch.float32)
        inside = wy.sum(1)[:, None, None] * wx.sum(1)[None, :, None]
        self.white = torch.tensor(255.0 * (1.0 - inside), dtype=torch.float32)
        self.luma = torch.tensor(_LUMA, dtype=torch.float32)[:, None] if channels == 1 else None

    def __call__(self, frame: np.ndarray) -> torch.Tensor:
        """(400, 600, 3) uint8 frame -> (n, n, C) float32 in [0, 255]."""
        g = torch.from_numpy(frame[self.rows, self.cols].astype(np.float32))
        if self.luma is not None:
            g = g @ self.luma
        h, w, c = g.shape
        out = (self.wy @ g.reshape(h, w * c)).reshape(-1, w, c)  # (n, w, C)
        out = (out.transpose(1, 2) @ self.wx_t).transpose(1, 2)  # (n, n, C)
        return out + self.white


def render_gymnasium(
    states: np.ndarray, *, image_size: int, channels: int, view: str | View
) -> np.ndarray:
    """Reference frames: gymnasium's own `render()`, cropped and area-averaged like the raster.

    Sets `env.unwrapped.state` for each state of a CartPole-v1 env (render_mode "rgb_array",
    SDL's dummy video driver unless SDL_VIDEODRIVER is set), takes the view's square region
    (white where it leaves the 400-row screen), box-averages it to image_size and rounds.

    Arguments:
        states: (N, 4) float states.
        image_size: output side H = W.
        channels: 1 (luma) or 3 (RGB).
        view: the screen region to show.

    Returns:
        (N, H, W, C) uint8 images.
    """
    from latentbench.envs.cartpole import make_env

    arr = _check_states(states)
    _check_size(image_size, channels)
    vw = resolve_view(view)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    resize = _Resizer(vw, image_size, channels)
    out = np.empty((arr.shape[0], image_size, image_size, channels), dtype=np.uint8)
    env = make_env(render_mode="rgb_array")
    try:
        env.reset(seed=0)
        for k, state in enumerate(arr):
            env.unwrapped.state = state.copy()
            out[k] = _quantize_torch(resize(env.render())).numpy()
    finally:
        env.close()
    return out


# ---------------------------------------------------------------------------------------------
# public entry points
# ---------------------------------------------------------------------------------------------


def render(
    states: np.ndarray,
    *,
    image_size: int,
    channels: int,
    view: str | View = DEFAULT_VIEW,
    renderer: str = "raster",
    batch_size: int = 4096,
    progress: Callable[[int], None] | None = None,
    device: str | torch.device = "cpu",
    discs: np.ndarray | None = None,
) -> np.ndarray:
    """Render CartPole frames from states.

    Arguments:
        states: (N, 4) float64 states (x, x_dot, theta, theta_dot).
        image_size: output side H = W, 8..256.
        channels: 1 (grayscale, ITU-R 601 luma) or 3 (RGB).
        view: a `View` or a key of VIEWS.
        renderer: "raster" (torch) or "gymnasium" (pygame, for reference).
        batch_size: frames per raster batch, lowered so a batch holds at most 2^22 output
            values (4096 frames up to 32x32 grayscale); the gymnasium renderer reports every
            256 frames at most.
        progress: called with the number of frames just finished, after each batch.
        device: torch device of the raster renderer.
        discs: (N, K, 5) distractor discs drawn with the frames (the raster renderer only;
            see `render_raster_torch`), or None.

    Returns:
        (N, H, W, C) uint8 images.
    """
    if renderer not in RENDERERS:
        raise UsageError(f"unknown renderer {renderer!r}; choose one of {', '.join(RENDERERS)}")
    arr = _check_states(states)
    _check_size(image_size, channels)
    vw = resolve_view(view)
    if renderer == "gymnasium" and not vw.clip and not _on_screen(vw):
        raise UsageError(
            "the gymnasium renderer clips the scene to its 600x400 screen and this view leaves "
            "it (the hanging pole is cut off); use the raster renderer"
        )
    if discs is not None and renderer != "raster":
        raise UsageError("distractors are drawn by the raster renderer; use --renderer raster")
    if discs is not None and (np.ndim(discs) != 3 or len(discs) != arr.shape[0]):
        raise UsageError(f"discs must be (N, K, 5) for {arr.shape[0]} states")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise UsageError(f"batch_size must be a positive integer, got {batch_size!r}")
    if renderer == "raster":
        step = min(batch_size, max(1, _BATCH_FLOATS // (image_size * image_size * channels)))
    else:
        step = min(batch_size, 256)
    out = np.empty((arr.shape[0], image_size, image_size, channels), dtype=np.uint8)
    for start in range(0, arr.shape[0], step):
        chunk = arr[start : start + step]
        if renderer == "raster":
            out[start : start + len(chunk)] = render_raster(
                chunk,
                image_size=image_size,
                channels=channels,
                view=vw,
                device=device,
                discs=None if discs is None else discs[start : start + len(chunk)],
            )
        else:
            out[start : start + len(chunk)] = render_gymnasium(
                chunk, image_size=image_size, channels=channels, view=vw
            )
        if progress is not None:
            progress(len(chunk))
    return out


def _on_screen(view: View) -> bool:
    """Whether the view's square lies inside gymnasium's 600x400 screen."""
    return (
        view.left >= 0
        and view.bottom >= 0
        and view.left + view.width <= SCREEN_WIDTH
        and view.bottom + view.width <= SCREEN_HEIGHT
    )


def _pole_corners(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Screen coordinates (N, 4) x and y of the pole footprint's corners."""
    cx = states[:, 0] * SCALE + SCREEN_WIDTH / 2
    sin, cos = np.sin(states[:, 2])[:, None], np.cos(states[:, 2])[:, None]
    across = np.array([-1.0, -1.0, 1.0, 1.0]) * _POLE_HALF_W
    along = np.array(_POLE_ALONG * 2)
    return cx[:, None] + across * cos + along * sin, _AXLE_Y - across * sin + along * cos


def in_view(states: np.ndarray, view: str | View = DEFAULT_VIEW) -> np.ndarray:
    """Whether the cart body and the whole pole lie inside the view (drawn footprints).

    Arguments:
        states: (N, 4) float states.
        view: a `View` or a key of VIEWS.

    Returns:
        (N,) bool.
    """
    arr = _check_states(states)
    vw = resolve_view(view)
    x0, x1, y0, y1 = vw.left, vw.left + vw.width, vw.bottom, vw.bottom + vw.width
    cx = arr[:, 0] * SCALE + SCREEN_WIDTH / 2
    cart = (cx - _CART_HALF_W >= x0) & (cx + _CART_HALF_W <= x1)
    cart &= (_CART_Y[0] >= y0) & (_CART_Y[1] <= y1)
    px, py = _pole_corners(arr)
    pole = ((px >= x0) & (px <= x1) & (py >= y0) & (py <= y1)).all(1)
    return cart & pole


def motion_pixels_per_std(
    state_std: np.ndarray, *, image_size: int, view: str | View = DEFAULT_VIEW
) -> np.ndarray:
    """Image pixels that one standard deviation of each state dimension moves the picture.

    x moves the cart by std * SCALE screen pixels; theta moves the pole tip (the middle of its
    top edge, 120 screen pixels from the axle) along the chord 2 * 120 * sin(std / 2), from
    upright; a frame does not show velocities (0).

    Arguments:
        state_std: (4,) standard deviations of (x, x_dot, theta, theta_dot).
        image_size: output side in pixels.
        view: a `View` or a key of VIEWS.

    Returns:
        (4,) float64 pixels per standard deviation.
    """
    std = np.asarray(state_std, dtype=np.float64)
    if std.shape != (4,) or not np.isfinite(std).all():
        raise UsageError(f"state_std must be 4 finite numbers, got shape {std.shape}")
    _check_size(image_size, 1)
    px = image_size / resolve_view(view).width
    std = np.abs(std)
    tip = 2 * _POLE_TIP * np.sin(np.minimum(std[2], np.pi) / 2)
    return np.array([std[0] * SCALE * px, 0.0, tip * px, 0.0])
