"""The rasterizer against gymnasium's own render(), the geometry it must show, and its API."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

from latentbench import render as R
from latentbench.errors import UsageError

# Near the crop's edges (x = +-1), near termination (theta = +-0.2), upright, and in between.
STATES = np.array(
    [
        [0.0, 0.0, 0.0, 0.0],
        [1.0, 0.3, 0.2, -0.5],
        [-1.0, -0.3, -0.2, 0.5],
        [0.5, 0.0, -0.1, 0.0],
        [-0.3, 1.0, 0.15, 2.0],
        [0.93, 0.0, -0.19, 0.0],
    ]
)
TILTED = np.abs(STATES[:, 2]) >= 0.1

# Mean absolute difference per frame, as a fraction of 255. Measured raster vs gymnasium on
# these states: at most 0.11% (crop) and 0.03% (full), the residue of pygame rounding vertices
# to whole screen pixels. The bounds leave 2-3x headroom yet stay below what a wrong picture
# costs: flipping theta (|theta| >= 0.1) costs 0.76-1.1% in the crop and 0.13-0.26% in the full
# view, shifting x by 0.2 m at least 1.3% and 0.6%, RGB written as BGR 0.40%, the pole painted
# in the axle's colour 0.37% (64x64 crop). The pole covers only ~1.5% of the crop, so a bound
# of 1.5% would pass a flipped pole; the bound has to be this tight to mean anything.
BOUND = {"crop": 0.0025, "full": 0.001}


@functools.cache
def reference(image_size: int, channels: int, view: str) -> np.ndarray:
    return R.render_gymnasium(STATES, image_size=image_size, channels=channels, view=R.VIEWS[view])


def mad(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-frame mean absolute difference as a fraction of 255."""
    return np.abs(a.astype(np.float64) - b).mean(axis=(1, 2, 3)) / 255.0


CASES = [(32, 1, "crop"), (32, 3, "crop"), (64, 1, "crop"), (64, 3, "crop"), (32, 1, "full")]


@pytest.mark.parametrize(("image_size", "channels", "view"), CASES)
def test_raster_matches_gymnasium(image_size: int, channels: int, view: str) -> None:
    ref = reference(image_size, channels, view)
    img = R.render(STATES, image_size=image_size, channels=channels, view=view)
    assert img.shape == ref.shape == (len(STATES), image_size, image_size, channels)
    assert (mad(img, ref) < BOUND[view]).all(), mad(img, ref)


@pytest.mark.parametrize(("image_size", "channels", "view"), CASES)
def test_wrong_state_exceeds_bound(image_size: int, channels: int, view: str) -> None:
    ref = reference(image_size, channels, view)[TILTED]
    flipped = STATES[TILTED] * np.array([1.0, 1.0, -1.0, 1.0])
    shifted = STATES[TILTED] + np.array([0.2, 0.0, 0.0, 0.0])
    for wrong in (flipped, shifted):
        img = R.render(wrong, image_size=image_size, channels=channels, view=view)
        assert (mad(img, ref) > BOUND[view]).all(), mad(img, ref)


@pytest.mark.parametrize("image_size", [32, 64])
def test_wrong_colours_exceed_bound(image_size: int, monkeypatch: pytest.MonkeyPatch) -> None:
    ref = reference(image_size, 3, "crop")
    bgr = R.render(STATES, image_size=image_size, channels=3)[..., ::-1]
    assert (mad(bgr, ref) > BOUND["crop"]).all(), mad(bgr, ref)
    monkeypatch.setattr(R, "_POLE_RGB", R._AXLE_RGB)
    img = R.render(STATES, image_size=image_size, channels=3)
    assert (mad(img, ref) > BOUND["crop"]).all(), mad(img, ref)


def screen_rows(view: R.View, image_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Screen y of the bottom and top edge of each image row (row 0 at the top)."""
    s = view.width / image_size
    top = view.bottom + view.width - np.arange(image_size) * s
    return top - s, top


@pytest.mark.parametrize("renderer", R.RENDERERS)
@pytest.mark.parametrize("image_size", [32, 64])
def test_cart_centroid_follows_x(renderer: str, image_size: int) -> None:
    view = R.VIEWS["crop"]
    xs = np.linspace(-0.9, 0.9, 7 if renderer == "raster" else 4)
    states = np.zeros((len(xs), 4))
    states[:, 0] = xs
    states[:, 2] = np.linspace(-0.2, 0.2, len(xs))
    img = R.render(states, image_size=image_size, channels=1, renderer=renderer)[..., 0]
    lo, hi = screen_rows(view, image_size)
    rows = (hi <= 100.0) & (hi > 85.0)  # below the track line and the pole: cart and white only
    dark = 255.0 - img[:, rows].astype(np.float64)
    centroid = (dark.sum(1) * np.arange(image_size)).sum(1) / dark.sum((1, 2))
    s = view.width / image_size
    predicted = (xs * R.SCALE + R.SCREEN_WIDTH / 2 - view.left) / s - 0.5
    # raster: the box-filtered box's centroid is exact up to uint8 rounding. gymnasium:
    # pygame truncates the cart position to whole screen pixels (up to 1/s image pixels).
    tol = 0.02 if renderer == "raster" else 0.5
    np.testing.assert_allclose(centroid, predicted, atol=tol)


@pytest.mark.parametrize("renderer", R.RENDERERS)
def test_pole_leans_right_for_positive_theta(renderer: str) -> None:
    view, n = R.VIEWS["crop"], 64
    thetas = np.array([0.15, -0.15, 0.05, 0.0])
    states = np.zeros((4, 4))
    states[:, 2] = thetas
    img = R.render(states, image_size=n, channels=1, renderer=renderer)[..., 0]
    lo, hi = screen_rows(view, n)
    rows = (lo >= 140.0) & (hi <= 220.0)  # inside the pole's length, above the cart
    dark = 255.0 - img[:, rows].astype(np.float64)
    col = (dark * np.arange(n)).sum(2) / dark.sum(2)  # (frames, rows) darkness centroid
    s = view.width / n
    height = (lo[rows] + hi[rows]) / 2 - 107.5  # row centre above the axle
    predicted = (R.SCREEN_WIDTH / 2 + height[None] * np.tan(thetas)[:, None] - view.left) / s
    # raster: uint8 rounding and the linear edge profile of the rotated pole (measured 0.05);
    # gymnasium: pygame's vertex rounding moves the pole by up to a screen pixel (0.21 here)
    tol = 0.1 if renderer == "raster" else 0.3
    np.testing.assert_allclose(col, predicted - 0.5, atol=tol)
    assert (col[0] > col[3]).all() and (col[1] < col[3]).all()  # right of upright for theta > 0
    assert col[0, 0] - col[3, 0] > 3.0  # near the tip: 120 sin(0.15) screen pixels = 3.8 pixels


def test_in_view() -> None:
    states = np.zeros((4, 4))
    states[1, 0] = 1.3
    states[2, 2] = 0.21
    states[3, 0] = -0.99
    np.testing.assert_array_equal(R.in_view(states), [True, False, True, True])
    np.testing.assert_array_equal(R.in_view(states, "full"), [True, True, True, True])
    states[3, 0] = -1.0  # cart body (51 pixels drawn) crosses the crop's left edge
    assert not R.in_view(states[3:])[0]


def test_motion_pixels_per_std() -> None:
    std = np.array([0.5, 1.0, 0.05, 2.0])
    got = R.motion_pixels_per_std(std, image_size=64)
    tip = 2 * 120 * np.sin(0.025)
    np.testing.assert_allclose(got, [0.5 * 125 * 64 / 300, 0.0, tip * 64 / 300, 0.0], rtol=1e-12)
    full = R.motion_pixels_per_std(std, image_size=32, view="full")
    np.testing.assert_allclose(full, got * (32 / 600) / (64 / 300), rtol=1e-12)


@pytest.mark.parametrize("channels", [1, 3])
def test_shapes_batches_and_progress(channels: int) -> None:
    seen: list[int] = []
    img = R.render(STATES, image_size=24, channels=channels, batch_size=4, progress=seen.append)
    assert img.shape == (6, 24, 24, channels) and img.dtype == np.uint8
    assert seen == [4, 2]
    # batching must not change a single pixel
    np.testing.assert_array_equal(img, R.render(STATES, image_size=24, channels=channels))
    empty = R.render(np.zeros((0, 4)), image_size=8, channels=channels)
    assert empty.shape == (0, 8, 8, channels) and empty.dtype == np.uint8


def test_large_images_are_rendered_in_smaller_batches() -> None:
    seen: list[int] = []
    states = np.zeros((22, 4))
    img = R.render(states, image_size=256, channels=3, progress=seen.append)
    assert seen == [21, 1]  # 2^22 values per batch at most
    np.testing.assert_array_equal(img[0], img[-1])


def test_torch_entry_point_matches_numpy() -> None:
    t = torch.as_tensor(STATES)
    out = R.render_raster_torch(t, image_size=40, channels=3, view="full")
    assert out.dtype == torch.uint8 and out.shape == (6, 40, 40, 3)
    np.testing.assert_array_equal(
        out.numpy(), R.render_raster(STATES, image_size=40, channels=3, view=R.VIEWS["full"])
    )


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu() -> None:
    cpu = R.render(STATES, image_size=64, channels=3)
    gpu = R.render(STATES, image_size=64, channels=3, device="cuda")
    assert np.abs(cpu.astype(int) - gpu).max() <= 1


@pytest.mark.parametrize(
    "kwargs",
    [
        {"renderer": "pygame"},
        {"view": "wide"},
        {"image_size": 7},
        {"image_size": 257},
        {"image_size": 32.0},
        {"channels": 2},
        {"batch_size": 0},
        {"states": np.zeros((3, 3))},
        {"states": np.zeros(4)},
        {"states": np.array([[0.0, np.nan, 0.0, 0.0]])},
        {"states": np.array([[np.inf, 0.0, 0.0, 0.0]])},
    ],
)
def test_bad_inputs_raise_usage_error(kwargs: dict) -> None:
    args = {"states": STATES[:1], "image_size": 32, "channels": 1} | kwargs
    with pytest.raises(UsageError):
        R.render(**args)


def test_bad_views_and_stds_raise_usage_error() -> None:
    with pytest.raises(UsageError):
        R.render_raster_torch(torch.zeros(2, 3), image_size=32, channels=1)
    with pytest.raises(UsageError):
        R.render_raster_torch(torch.full((2, 4), torch.nan), image_size=32, channels=1)
    with pytest.raises(UsageError):
        R.View(width=-1.0)
    with pytest.raises(UsageError):
        R.in_view(STATES, "nope")
    with pytest.raises(UsageError):
        R.motion_pixels_per_std(np.ones(3), image_size=32)


# The swing-up view at large angles, every pole corner still on gymnasium's screen (y >= 0 up
# to |theta| = 2.5), beside whole turns (theta + 2 pi k must draw the same pole). Measured raster
# vs gymnasium: at most 0.07% of full scale per frame (32x32 and 64x64); flipping theta costs at
# least 0.38%, turning it by 0.1 rad 0.17%, shifting x by 0.2 m 0.59%.
LARGE = np.array(
    [
        [0.0, 0.0, 0.6, 0.0],
        [0.8, 0.0, -1.2, 0.0],
        [-0.8, 0.0, 1.57, 0.0],
        [0.3, 0.0, -2.0, 0.0],
        [-0.5, 0.0, 2.5, 0.0],
        [0.1, 0.0, 2.3 + 2 * np.pi, 0.0],
        [0.0, 0.0, -2.3 - 4 * np.pi, 0.0],
        [0.6, 0.0, -2.5, 0.0],
    ]
)
SWINGUP_BOUND = 0.0012


@pytest.mark.parametrize(("image_size", "channels"), [(32, 1), (64, 1), (64, 3)])
def test_swingup_view_matches_gymnasium_at_large_angles(image_size: int, channels: int) -> None:
    view = R.VIEWS["swingup"]
    ref = R.render_gymnasium(LARGE, image_size=image_size, channels=channels, view=view)
    img = R.render(LARGE, image_size=image_size, channels=channels, view="swingup")
    assert (mad(img, ref) < SWINGUP_BOUND).all(), mad(img, ref)
    for wrong in (LARGE * np.array([1, 1, -1, 1]), LARGE + np.array([0, 0, 0.1, 0])):
        bad = R.render(wrong, image_size=image_size, channels=channels, view="swingup")
        assert (mad(bad, ref) > SWINGUP_BOUND).all(), mad(bad, ref)


def test_swingup_view_shows_the_hanging_pole_whole() -> None:
    view, n = R.VIEWS["swingup"], 64
    states = np.array([[0.0, 0.0, np.pi, 0.0], [0.0, 0.0, 0.0, 0.0]])
    img = R.render(states, image_size=n, channels=1, view="swingup")[..., 0].astype(np.float64)
    lo, hi = screen_rows(view, n)
    s = view.width / n
    pole_dark = 255.0 - float(np.array(R._POLE_RGB) @ np.array(R._LUMA))
    width = 2 * R._POLE_HALF_W
    below = hi <= 85.0  # under the cart: only the hanging pole (and white)
    top = R._AXLE_Y - R._POLE_ALONG[1]  # the hanging pole's end, below the screen (y < 0)
    expected = (85.0 - top) * width / s**2 * pole_dark
    assert (255.0 - img[0, below]).sum() == pytest.approx(expected, rel=0.03)
    assert (255.0 - img[1, below]).sum() == 0.0  # upright: nothing under the cart
    assert R.in_view(states, "swingup").all() and not R.in_view(states[:1], "crop")[0]
    theta = np.linspace(-np.pi, np.pi, 73)
    every = np.stack([np.zeros_like(theta), theta * 0, theta, theta * 0], 1)
    assert R.in_view(every, "swingup").all()


def test_gymnasium_renderer_refuses_the_unclipped_view() -> None:
    with pytest.raises(UsageError, match="raster"):
        R.render(LARGE[:1], image_size=32, channels=1, view="swingup", renderer="gymnasium")
