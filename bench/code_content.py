"""What a trained autoencoder's codes hold, before any filter: probes of the codes themselves.

Run: `.venv/bin/python bench/code_content.py CHECKPOINT DATASET [--figure out.png] [--method
sindy-ae]` with an ae-kf checkpoint (`latentbench train ae-kf`, or a compare's
`cache/ae-kf-*.pt`) or, with `--method sindy-ae`, a SINDy-AE one (the same autoencoder).
Encodes every frame of the train and test splits (`encode_split`, no Kalman filter), fits the
affine probe (`metrics.fit_probe`) and the cubic one (`nonlinear_probe.fit_nonlinear_probe`,
one group per episode) on the train frames' codes and prints their test R^2 for the position
targets: x, and cos / sin / abs(sin) of the angle (abs(sin) says whether a code sees how far
the pole leans but not to which side). It then prints, per number of the code, its squared
correlation over the test frames with x, sin theta, cos theta, x cos theta and sin theta cos
theta: which state each number carries (on swing-up's folded mirror codes both odd numbers
are x, and sin theta cos theta, which vanishes at horizontal, is what is left of the pole's
side). Last, label-free, it prints the tail of the val frames' reconstruction error (each
frame's mean squared error in standardized pixels: mean, 90th, 99th, 99.9th percentile, max),
which after the joint epochs tells swing-up's folded codes from the separated ones.
`--figure` draws eight test frames at angles from -2.5 to 3.1 rad above the decoder's image of
their codes. A checkpoint of an unfinished training (`train` stopped after some epochs) is read
as it stands. docs/ae_kf.md holds the numbers (swing-up).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from latentbench.checkpoint import load_checkpoint
from latentbench.circular import COS, SIN, circular_targets, wrap_angle
from latentbench.data import load_dataset
from latentbench.methods.ae_kf.model import encode_split
from latentbench.metrics import fit_probe, r2_per_dim
from latentbench.nonlinear_probe import fit_nonlinear_probe
from latentbench.registry import get_class
from latentbench.training import load_with

NAMES = ("x", "cos", "sin", "abs_sin")
#: the functions of the state each code number is correlated with
FEATURES = ("x", "sin", "cos", "x_cos", "sin_cos")
ANGLES = (-2.5, -1.6, -0.8, 0.0, 0.8, 1.6, 2.5, 3.1)


def _targets(states: np.ndarray) -> np.ndarray:
    """(n, 4) states -> (n, 4) x, cos theta, sin theta, |sin theta|."""
    c = circular_targets(states)
    return np.stack([c[:, 0], c[:, COS], c[:, SIN], np.abs(c[:, SIN])], 1)


def coordinate_r2(codes: np.ndarray, states: np.ndarray) -> np.ndarray:
    """(n, p) codes, (n, 4) states -> (p, len(FEATURES)) squared correlation of each code number
    with each of `FEATURES`."""
    x, th = states[:, 0], states[:, 2]
    feats = np.stack([x, np.sin(th), np.cos(th), x * np.cos(th), np.sin(th) * np.cos(th)], 1)
    zc, fc = codes - codes.mean(0), feats - feats.mean(0)
    cov = zc.T @ fc
    return cov**2 / np.outer((zc**2).sum(0), (fc**2).sum(0))


def _codes(model: torch.nn.Module, split) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Codes (n, p), targets (n, 4) and episode index (n,) of a split's frames."""
    codes = encode_split(model, split)
    groups = np.concatenate([np.full(len(c), i) for i, c in enumerate(codes)])
    return np.concatenate(codes), _targets(split.states.numpy()), groups


def _load(method: str, path: Path) -> tuple[torch.nn.Module, str]:
    """The model of a checkpoint, finished or not, and a note on how far its training got."""
    trainer_class = get_class(method).trainer_class
    ckpt = load_checkpoint(path, kind=trainer_class.kind)
    if ckpt.state.get("done", False):
        return load_with(trainer_class, path)[0], "finished"
    model = trainer_class.model_from_checkpoint(ckpt, path)
    model.load_state_dict(ckpt.tensors)
    return model.eval(), f"unfinished, after epoch {ckpt.state.get('epoch', 0)}"


@torch.no_grad()
def frame_errors(model: torch.nn.Module, split) -> np.ndarray:
    """(n,) each frame's mean squared reconstruction error in standardized pixels (n: the
    split's frames, every episode from its first frame)."""
    out = []
    for i in range(split.n_episodes):
        x = split.episode(i).float_images("cpu")[0]  # (T, C, H, W)
        drawn = model.decode(model.encode(x[None])[0])
        out.append((drawn - model.standardize(x)).pow(2).flatten(1).mean(1).double().numpy())
    return np.concatenate(out)


def _figure(model: torch.nn.Module, split, path: Path) -> None:
    """Eight test frames (top) and the decoder's image of their codes (bottom)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st = split.states.numpy()
    th = wrap_angle(st[:, 2])
    picks = [int(np.argmin(np.abs(th - a) + 5 * np.abs(st[:, 0]))) for a in ANGLES]
    frames = split.images[picks].float() / 255.0  # (8, C, H, W)
    with torch.no_grad():
        codes = model.encode(frames[:, None])[:, 0]
        drawn = model.decode(codes) * model.pix_scale + model.pix_mean
    fig, ax = plt.subplots(2, len(picks), figsize=(1.6 * len(picks), 3.6))
    for j, i in enumerate(picks):
        ax[0, j].imshow(frames[j, 0], cmap="gray", vmin=0, vmax=1)
        ax[0, j].set_title(f"theta {th[i]:.2f}", fontsize=8)
        ax[1, j].imshow(drawn[j, 0].clamp(0, 1), cmap="gray", vmin=0, vmax=1)
        for a in ax[:, j]:
            a.axis("off")
    ax[1, 0].set_title("decoded code", fontsize=8, loc="left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--figure", type=Path, default=None)
    ap.add_argument("--method", choices=("ae-kf", "sindy-ae"), default="ae-kf")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = load_dataset(args.dataset)
    model, how_far = _load(args.method, args.checkpoint)
    z_tr, y_tr, g_tr = _codes(model, ds.split("train"))
    z_te, y_te, _ = _codes(model, ds.split("test"))
    affine = r2_per_dim(fit_probe(z_tr, y_tr).apply(z_te), y_te)
    cubic = r2_per_dim(fit_nonlinear_probe(z_tr, y_tr, g_tr).apply(z_te), y_te)
    print(f"{args.checkpoint.name} ({how_far}): code_dim {z_tr.shape[1]}, test R^2 of the codes")
    for name, probe in (("affine", affine), ("cubic", cubic)):
        print(
            f"  {name:6s} " + "  ".join(f"{n} {v:.3f}" for n, v in zip(NAMES, probe, strict=True))
        )
    corr = coordinate_r2(z_te, ds.split("test").states.numpy())
    print("  squared correlation of each code number over the test frames:")
    for j, row in enumerate(corr):
        print(f"    z{j}: " + "  ".join(f"{n} {v:.2f}" for n, v in zip(FEATURES, row, strict=True)))
    err = frame_errors(model, ds.split("val"))
    q = np.quantile(err, [0.9, 0.99, 0.999])
    print(
        f"  val reconstruction error per frame ({len(err)} frames): mean {err.mean():.4f}  "
        f"p90 {q[0]:.4f}  p99 {q[1]:.4f}  p99.9 {q[2]:.4f}  max {err.max():.4f}"
    )
    if args.figure is not None:
        _figure(model, ds.split("test"), args.figure)
        print(f"wrote {args.figure}")


if __name__ == "__main__":
    main()
