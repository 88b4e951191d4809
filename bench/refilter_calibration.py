"""Calibration of a trained Kalman row (ae-kf, SINDy-AE) under changes of its code model alone.

Run: `.venv/bin/python bench/refilter_calibration.py METHOD CHECKPOINT DATASET [--length 100]`
(a checkpoint from `latentbench train METHOD`). No retraining: each variant changes the fitted
model of the codes (Q, R), filters the train probe segments and the test segments again and
scores them exactly as `compare` does (`scoring.score`, the probe refitted per variant, 60 train
segments, burn-in 5). Variants: as trained; Q, R and P0 scaled together by a (the Kalman means,
so every R^2, unchanged; the covariances times a), with a from the validation codes' normalized
innovations (NIS, state-free) and fixed; the code noise R floored; the process noise's
eigenvalues floored (`kalman.with_q_floor`). Each line prints the mean NIS per code dimension on
val and train (1 where the model of the codes is consistent), the four R^2, coverage90 pooled
and per target, ANEES and per-target NEES. docs/ae_kf.md and docs/sindy_ae.md hold the numbers.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import torch

from latentbench import kalman
from latentbench.data import load_dataset
from latentbench.datatypes import Observations
from latentbench.registry import get_class
from latentbench.runner import probe_subset
from latentbench.scoring import score

KEYS = ["r2_x", "r2_x_dot", "r2_theta", "r2_theta_dot", "coverage90", "cov90_x", "cov90_x_dot",
        "cov90_theta", "cov90_theta_dot", "anees", "nees_x", "nees_x_dot", "nees_theta",
        "nees_theta_dot"]  # fmt: skip


def nis(params: kalman.LGSSMParams, codes: np.ndarray, obs: Observations) -> np.ndarray:
    """(p,) mean normalized innovation squared per code dimension, after 5 steps."""
    res = kalman.kalman_filter(params, codes, obs.controls.double().numpy())
    e = (codes - res.pred_means @ params.C.T - params.c)[:, 5:]
    s = np.einsum("pi,...ij,qj->...pq", params.C, res.pred_covs, params.C)
    s = np.broadcast_to(s + np.diag(params.R_diag), codes.shape[:2] + s.shape[-2:])[:, 5:]
    return (e**2 / np.diagonal(s, axis1=-2, axis2=-1)).mean((0, 1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("method", choices=["ae-kf", "sindy-ae"])
    ap.add_argument("checkpoint")
    ap.add_argument("dataset")
    ap.add_argument("--length", type=int, default=100, help="segment length (eval_length)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = load_dataset(args.dataset)
    train, val, test = ds.split("train"), ds.split("val"), ds.split("test")
    probe = probe_subset(train.segments(args.length), 60, 0)
    val_obs, test_obs = val.segments(args.length), test.segments(args.length)
    est = get_class(args.method)()
    est.load_checkpoint(args.checkpoint, device="cpu")
    model = est._model()
    base = model.lgssm()
    codes_val, codes_train = est.encode(val_obs), est.encode(probe)
    print(f"R {base.R_diag}, eigenvalues of Q {np.linalg.eigvalsh(base.Q)}")

    def run(params: kalman.LGSSMParams, tag: str) -> None:
        model.set_lgssm(params)
        out_a = est.filter(probe.without_states(), seed=1)
        out_b = est.filter(test_obs.without_states(), seed=2)
        assert probe.states is not None and test_obs.states is not None
        row, _ = score(out_a, probe.states.numpy(), out_b, test_obs.states.numpy(),
                       burn_in=5, n_pixels=int(np.prod(test_obs.images.shape[2:])))  # fmt: skip
        nv, nt = nis(params, codes_val, val_obs), nis(params, codes_train, probe)
        cells = " ".join(f"{k} {row[k]:.3f}" for k in KEYS)
        print(f"{tag:24s} NIS val {np.round(nv, 2)} train {np.round(nt, 2)} | {cells}", flush=True)

    def scaled(a: float) -> kalman.LGSSMParams:
        return replace(base, Q=base.Q * a, R_diag=base.R_diag * a, P0=base.P0 * a)

    run(base, "as trained")
    a = float(nis(base, codes_val, val_obs).mean())
    run(scaled(a), f"Q, R, P0 x {a:.2f} (NIS)")
    for a in (4.0, 16.0):
        run(scaled(a), f"Q, R, P0 x {a:g}")
    for floor in (1e-3, 1e-2, 3e-2):
        run(replace(base, R_diag=np.maximum(base.R_diag, floor)), f"R floor {floor:g}")
    for floor in (1e-5, 1e-4, 3e-4, 1e-3):
        run(kalman.with_q_floor(base, floor), f"Q floor {floor:g}")


if __name__ == "__main__":
    main()
