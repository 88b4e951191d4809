"""The online filters (`Estimator.online`) and the closed-loop control experiment."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from latentbench.datatypes import Observations, SplitData
from latentbench.estimators.ekf import EKFEstimator
from latentbench.estimators.pca import PCAEstimator
from latentbench.methods.cnfpf.config import CNFPFConfig
from latentbench.methods.cnfpf.estimator import CNFPFEstimator
from latentbench.methods.cnfpf.model import CNFPFModel
from latentbench.methods.nfpf.config import NFPFConfig
from latentbench.methods.nfpf.estimator import NFPFEstimator
from latentbench.methods.nfpf.model import NFPFModel
from latentbench.methods.sindy_ae.config import SindyAEConfig
from latentbench.methods.sindy_ae.estimator import SindyAEEstimator
from latentbench.methods.sindy_ae.model import SindyAE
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


@pytest.mark.parametrize("smooth", [0.0, 0.3])
def test_sindy_ae_online_equals_filter(smooth: float) -> None:
    torch.manual_seed(0)
    cfg = SindyAEConfig(latent_dim=2, frames=1, poly_order=1, include_sine=False, width=8)
    est = SindyAEEstimator(smooth=smooth)
    est.model = SindyAE(cfg, (1, 16, 16)).eval()
    with torch.no_grad():
        est.model.refit.coefficients.normal_(0, 0.1)
    # the conv encoder rounds a batch of one frame differently from a batch of T (about 1e-6)
    _check_online(est, _split(2, 4, size=16).segments(30).without_states(), atol=1e-5)


def _nfpf_model() -> NFPFModel:
    torch.manual_seed(0)
    cfg = NFPFConfig(levels=1, blocks=1, hidden_channels=8, flow_warmup=0, proposal_frames=2)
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


@pytest.mark.parametrize("proposal", ["flow", "prior"])
def test_cnfpf_online_equals_filter(proposal: str) -> None:
    cfg = dataclasses.replace(
        CNFPFConfig(), embed_dim=8, flow_layers=2, flow_hidden=16, defensive=0.1
    )
    est = CNFPFEstimator(particles=64, filter_proposal=proposal)
    est.model = CNFPFModel(cfg, _nfpf_model()).eval()
    with flush_denormal():
        _check_online(est, _split(2, 7).segments(30).without_states())
