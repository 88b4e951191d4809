"""The online filters (`Estimator.online`) and the closed-loop control experiment."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from latentbench.control import (
    CTRL_COLUMNS,
    control_columns,
    design_lqr,
    random_episodes,
    run_episodes,
)
from latentbench.datatypes import Observations, SplitData
from latentbench.estimators.ekf import EKFEstimator
from latentbench.estimators.lgssm import LGSSMEstimator
from latentbench.estimators.pca import PCAEstimator
from latentbench.estimators.readout import ReadoutEstimator
from latentbench.methods.cnfpf.config import CNFPFConfig
from latentbench.methods.cnfpf.estimator import CNFPFEstimator
from latentbench.methods.cnfpf.model import CNFPFModel
from latentbench.methods.nfpf.config import FROM_SCRATCH, NFPFConfig
from latentbench.methods.nfpf.estimator import NFPFEstimator
from latentbench.methods.nfpf.model import NFPFModel
from latentbench.metrics import Probe
from latentbench.online import OnlineFilter, step_through
from latentbench.torch_settings import flush_denormal


def _split(episodes: int, seed: int, length: int = 30, size: int = 8) -> SplitData:
    """Random-walk blobs on size x size frames with +-1 controls and made-up states."""
    gen = torch.Generator().manual_seed(seed)
    cols = torch.arange(float(size))
    images, controls = [], []
    for _ in range(episodes):
        p = size / 2 + torch.rand((), generator=gen) - 0.5
        for t in range(length):
            u = 1.0 if torch.rand((), generator=gen) < 0.5 else -1.0
            frame = torch.zeros(size, size)
            frame[size // 2 - 1 : size // 2 + 1] = 230 * torch.exp(-0.5 * ((cols - p) / 0.8) ** 2)
            images.append(frame.round().to(torch.uint8)[None])
            controls.append(0.0 if t == length - 1 else u)
            p = (p + 0.3 * u).clamp(0.5, size - 1.5)
    n = episodes * length
    return SplitData(
        images=torch.stack(images),
        controls=torch.tensor(controls)[:, None],
        lengths=torch.full((episodes,), length),
        states=torch.randn(n, 4, generator=gen, dtype=torch.float64) * 0.05,
        name="blob",
    )


def _one(obs: Observations, i: int) -> Observations:
    states = None if obs.states is None else obs.states[i : i + 1]
    return Observations(obs.images[i : i + 1], obs.controls[i : i + 1], states)


def _check_online(est: object, obs: Observations, seed: int = 11, atol: float = 0.0) -> None:
    """Stepping `online(seed)` through each trajectory gives `filter(seed)`'s means on it."""
    online = est.online(seed)  # type: ignore[attr-defined]
    assert isinstance(online, OnlineFilter)
    for i in range(obs.n_traj):
        one = _one(obs, i)
        want = est.filter(one, seed=seed).means[0]  # type: ignore[attr-defined]
        got = step_through(online, one)
        assert got.shape == want.shape
        if atol == 0.0:
            assert torch.equal(got.to(want.dtype), want), (i, (got - want).abs().max())
        else:
            torch.testing.assert_close(got.to(want.dtype), want, atol=atol, rtol=0)


def test_ekf_online_equals_filter() -> None:
    obs = _split(2, 0).segments(30)
    for measure in ("positions", "full"):
        _check_online(EKFEstimator(measure=measure), obs)


@pytest.mark.parametrize("stack", [1, 2])
def test_pca_online_equals_filter(stack: int) -> None:
    est = PCAEstimator(components=4, stack=stack)
    est.fit(_split(4, 1), _split(1, 2), seed=0, device="cpu")
    _check_online(est, _split(2, 3).segments(30).without_states())


def test_lgssm_online_equals_filter() -> None:
    est = LGSSMEstimator(latent_dim=4, em_iters=3)
    est.fit(_split(4, 1), _split(1, 2), seed=0, device="cpu")
    # the same filter on a shorter prefix: equal up to float64 rounding of the batched products
    _check_online(est, _split(2, 3).segments(30).without_states(), atol=1e-12)


def test_readout_online_equals_filter() -> None:
    est = ReadoutEstimator(model="ridge", frames=3)
    est.fit(_split(4, 1), _split(1, 2).without_states(), seed=0, device="cpu")
    _check_online(est, _split(2, 3).segments(30).without_states(), atol=1e-12)  # float64 rounding


def _nfpf_model() -> NFPFModel:
    torch.manual_seed(0)
    cfg = dataclasses.replace(
        NFPFConfig(**FROM_SCRATCH),  # type: ignore[arg-type]
        levels=1, blocks=1, hidden_channels=8, flow_warmup=0,
    )  # fmt: skip
    model = NFPFModel(cfg, (1, 8, 8))
    model.flow.initialize(_split(2, 5).images.float().div(255) + 0.002)
    return model.eval()


@pytest.mark.parametrize("proposal", ["bootstrap", "encoder"])
def test_nfpf_online_equals_filter(proposal: str) -> None:
    est = NFPFEstimator(particles=64, filter_proposal=proposal)
    est.model = _nfpf_model()
    # bootstrap: bit-identical (the flow's encoding of one frame equals the batched one); the
    # diagnostic encoder proposal's conv features round differently in a batch (about 1e-6)
    atol = 0.0 if proposal == "bootstrap" else 1e-4
    with flush_denormal():
        _check_online(est, _split(2, 6).segments(30).without_states(), atol=atol)


@pytest.mark.parametrize("proposal", ["flow", "bootstrap"])
def test_cnfpf_online_equals_filter(proposal: str) -> None:
    cfg = dataclasses.replace(
        CNFPFConfig(), embed_dim=8, flow_layers=2, flow_hidden=16, defensive=0.1
    )
    est = CNFPFEstimator(particles=64, filter_proposal=proposal)
    est.model = CNFPFModel(cfg, _nfpf_model()).eval()
    with flush_denormal():
        _check_online(est, _split(2, 7).segments(30).without_states())


# --- the closed-loop control experiment ------------------------------------------------------

ATTRS = {"image_size": 32, "channels": 1, "renderer": "raster", "view": {"name": "crop"}}


def _identity_probe() -> Probe:
    return Probe(np.vstack([np.eye(4), np.zeros((1, 4))]))


def test_ekf_oracle_balances_the_pole() -> None:
    """The oracle's own filter on the noisy true state, LQR on the true linearisation."""
    est = EKFEstimator()
    lqr = design_lqr(*est.dynamics_matrices(), _identity_probe())
    row = run_episodes(est, lqr, ATTRS, episodes=3, seed=0)
    assert row["ctrl_steps_mean"] >= 450
    assert 0.0 <= row["ctrl_success"] <= 1.0 and row["ctrl_steps_min"] <= row["ctrl_steps_mean"]
    assert row["ctrl_ms_per_step"] > 0


def test_latent_lqr_pulls_the_cost_back_through_the_probe() -> None:
    """A latent that is the state scaled and shifted gives the physical LQR's pushes."""
    from latentbench.policies import lqr_gain

    a, b = EKFEstimator().dynamics_matrices()
    scale, shift = np.diag([2.0, 0.5, 4.0, 1.0]), np.array([0.1, -0.2, 0.3, 0.0])
    # z = S x + c  =>  x = S^-1 (z - c): probe linear (d, S) = S^-T, bias = -S^-1 c
    inv = np.linalg.inv(scale)
    probe = Probe(np.vstack([inv.T, -(inv @ shift)[None]]))
    lqr = design_lqr(scale @ a @ inv, scale @ b, probe)
    np.testing.assert_allclose(lqr.z_star, shift, atol=1e-12)
    k_phys = lqr_gain()[0]  # per newton, on the physical state
    rng = np.random.default_rng(0)
    for x in rng.normal(scale=0.05, size=(20, 4)):
        want = -k_phys @ x
        assert lqr.action(scale @ x + shift) == (1 if want > 0 else 0)


def test_unstabilizable_model_gives_nan_and_a_reason() -> None:
    class Unstable(EKFEstimator):
        def dynamics_matrices(self) -> tuple[np.ndarray, np.ndarray]:
            return 1.5 * np.eye(4), np.zeros((4, 1))  # unstable and uncontrollable

    row = control_columns(Unstable(), _identity_probe(), ATTRS, episodes=2, seed=0)
    assert all(math.isnan(row[c]) for c in CTRL_COLUMNS)
    assert "LQR" in row["ctrl_reason"]


def test_methods_without_dynamics_or_online_filter_get_a_reason() -> None:
    class NoDynamics(EKFEstimator):
        def dynamics_matrices(self) -> None:  # type: ignore[override]
            return None

    class NoOnline(EKFEstimator):
        def online(self, seed: int) -> None:  # type: ignore[override]
            return None

    for cls, needle in ((NoDynamics, "no linear dynamics"), (NoOnline, "no online filter")):
        row = control_columns(cls(), _identity_probe(), ATTRS, episodes=1, seed=0)
        assert math.isnan(row["ctrl_steps_mean"]) and needle in row["ctrl_reason"]


def test_random_reference_is_about_22_steps() -> None:
    steps = random_episodes(100, 0)
    assert steps.shape == (100,) and 15 <= steps.mean() <= 30


def test_compare_control_columns(tmp_path: Path, tiny_dataset: Path) -> None:
    from latentbench.compare import run_compare
    from latentbench.presets import PRESETS
    from latentbench.registry import parse_methods

    def compare(out: Path, control: int) -> pd.DataFrame:
        run_compare(
            data=tiny_dataset,
            specs=parse_methods("ekf,pca"),
            seeds=[0],
            out=out,
            preset=PRESETS["quick"],
            progress=False,
            control_episodes=control,
        )
        return pd.read_csv(out / "runs.csv").set_index("method")

    df = compare(tmp_path / "on", 2)
    assert (df["status"] == "ok").all()
    assert df.loc["ekf", "ctrl_steps_mean"] >= 450
    assert df.loc["pca", "ctrl_steps_mean"] >= 1 or isinstance(df.loc["pca", "ctrl_reason"], str)
    off = compare(tmp_path / "off", 0)
    assert off[list(CTRL_COLUMNS)].isna().all().all()


def test_control_command_writes_a_gif(tmp_path: Path, tiny_dataset: Path) -> None:
    import subprocess
    import sys

    from PIL import Image

    gif = tmp_path / "ekf.gif"
    res = subprocess.run(
        [sys.executable, "-m", "latentbench", "control", "--data", str(tiny_dataset),
         "--method", "ekf", "--episodes", "1", "--video", str(gif)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "ctrl_steps_mean 500" in res.stdout and "random actions" in res.stdout
    with Image.open(gif) as im:
        assert im.n_frames == 500
