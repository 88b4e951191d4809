"""Tests of the NFPF estimator and its trainer on a tiny synthetic dataset (8x8 frames)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from latentbench.checkpoint import load_checkpoint, save_checkpoint
from latentbench.data import SplitData
from latentbench.dequant import dequantize
from latentbench.errors import UsageError, WorkError
from latentbench.estimators.base import Observations
from latentbench.methods.nfpf.config import FROM_SCRATCH, NFPFConfig
from latentbench.methods.nfpf.estimator import NFPFEstimator
from latentbench.methods.nfpf.model import DEQUANT_SEED_OFFSET, NFPFModel, evidence_bpd
from latentbench.methods.nfpf.train import NFPFTrainer
from latentbench.training import load_with, train_with

# the from-scratch recipe, trained on the PF bound (the staged default: test_nfpf_pretrain.py)
TINY = dataclasses.replace(
    NFPFConfig(**FROM_SCRATCH),  # type: ignore[arg-type]
    epochs=3,
    window=8,
    batch=8,
    train_particles=4,
    levels=1,
    blocks=1,
    hidden_channels=8,
    width=32,
    flow_warmup=1,
    lr=1e-2,
)
pytestmark = pytest.mark.usefixtures("small_validation")


def _split(episodes: int, seed: int, length: int = 40) -> SplitData:
    """A blob on a row of an 8x8 frame, pushed left/right by the controls (double integrator)."""
    gen = torch.Generator().manual_seed(seed)
    images, controls, states = [], [], []
    cols = torch.arange(8.0)
    for _ in range(episodes):
        p, v = 3.5 + torch.rand((), generator=gen) - 0.5, torch.zeros(())
        for t in range(length):
            u = 1.0 if torch.rand((), generator=gen) < 0.5 else -1.0
            row = 230 * torch.exp(-0.5 * ((cols - p) / 0.8) ** 2)
            frame = torch.zeros(8, 8)
            frame[3:5] = row
            images.append(frame.round().clamp(0, 255).to(torch.uint8)[None])
            controls.append(0.0 if t == length - 1 else u)
            states.append(torch.stack([p, v, p * 0, v * 0]))
            v = 0.9 * v + 0.15 * u
            p = (p + v).clamp(0.5, 6.5)
    return SplitData(
        images=torch.stack(images),
        controls=torch.tensor(controls)[:, None],
        lengths=torch.full((episodes,), length),
        states=torch.stack(states).double(),
        name="tiny",
    )


@pytest.fixture(scope="module")
def trainer() -> NFPFTrainer:
    torch.set_num_threads(1)
    return train_with(NFPFTrainer, _split(8, 0), _split(2, 1), TINY, dataset_checksum="x")


@pytest.fixture(scope="module")
def trained(trainer: NFPFTrainer) -> NFPFModel:
    return trainer.model


def test_training_loss_falls(trainer: NFPFTrainer) -> None:
    hist = trainer.history
    assert len(hist) == 3 and all(h["skipped"] == 0 for h in hist)
    assert hist[-1]["loss"] < hist[0]["loss"] - 0.1
    assert hist[-1]["val_bpd"] < hist[0]["val_bpd"]


def _estimator(model: NFPFModel, particles: int) -> NFPFEstimator:
    est = NFPFEstimator(particles=particles)
    est.model = model
    return est


def test_filter_runs_the_flow_once_per_frame(
    trained: NFPFModel, monkeypatch: pytest.MonkeyPatch
) -> None:
    frames: list[int] = []
    original = trained.flow.encode

    def counting(y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        frames.append(int(y.shape[0]))
        return original(y)

    monkeypatch.setattr(trained.flow, "encode", counting)
    obs = _split(2, 5, length=12).segments(10)
    out = _estimator(trained, 50).filter(obs, seed=0)
    out.validate(obs.n_traj, 10)
    assert sum(frames) == obs.n_traj * 10  # N * T frames, not N * T * M
    assert out.particles is not None and out.particles.shape == (obs.n_traj, 10, 50, 4)
    assert out.log_evidence is not None and out.ess is not None


def test_log_evidence_is_the_dequantized_density(trained: NFPFModel) -> None:
    """With one particle the PF evidence is exactly sum_t log p(y_t | x_t) on [0, 1]^D."""
    obs = _split(1, 6, length=10).segments(10)
    out = _estimator(trained, 1).filter(obs, seed=4)
    # the test-time filter's dequantization stream (its own, so an online filter draws the same)
    y = dequantize(obs.images, torch.Generator().manual_seed(4 + DEQUANT_SEED_OFFSET))
    assert out.particles is not None and out.log_evidence is not None
    with torch.no_grad():
        terms = [trained.flow.log_prob(y[:, t], out.particles[:, t]) for t in range(10)]
        expected = torch.stack(terms).sum(0)
    torch.testing.assert_close(out.log_evidence.float(), expected[:, 0], rtol=1e-5, atol=1e-3)
    bpd = evidence_bpd(out.log_evidence, 10, 64)
    assert bpd == pytest.approx(
        float(
            -(out.log_evidence - 640 * torch.log(torch.tensor(256.0)))
            / (640 * torch.log(torch.tensor(2.0)))
        ),
        rel=1e-6,
    )


def test_predict_rolls_the_learned_dynamics(trained: NFPFModel) -> None:
    obs = _split(2, 7, length=12).segments(12)
    out = _estimator(trained, 30).filter(obs, seed=1)
    assert out.predict is not None
    pred = out.predict(3)
    assert pred.shape == (obs.n_traj, 9, 4)
    u = obs.controls.float()
    A, B = (m.detach() for m in trained.dynamics.matrices())
    x = out.means[:, :9]
    for j in range(3):  # linear dynamics: the mean of the rolled particles is the rolled mean
        x = x @ A.T + u[:, j : j + 9] @ B.T
    torch.testing.assert_close(pred, x.detach(), rtol=1e-4, atol=1e-4)
    with pytest.raises(UsageError):
        out.predict(12)


def _nan_after(monkeypatch: pytest.MonkeyPatch, bad_calls: int) -> None:
    original = NFPFModel.evidence
    state = {"n": 0}

    def evidence(self: NFPFModel, obs: Observations, **kw: object) -> object:
        res = original(self, obs, **kw)  # type: ignore[arg-type]
        if kw.get("differentiable") and state["n"] < bad_calls:
            state["n"] += 1
            res.log_evidence = res.log_evidence * float("nan")
        return res

    monkeypatch.setattr(NFPFModel, "evidence", evidence)


def test_nan_loss_step_is_skipped_with_a_warning(monkeypatch: pytest.MonkeyPatch) -> None:
    _nan_after(monkeypatch, 2)
    cfg = dataclasses.replace(TINY, epochs=1)
    with pytest.warns(RuntimeWarning, match="non-finite loss or gradient, step skipped"):
        trainer = train_with(NFPFTrainer, _split(8, 0), _split(2, 1), cfg)
    assert trainer.history[0]["skipped"] == 2
    assert all(torch.isfinite(p).all() for p in trainer.model.parameters())


def test_repeated_nan_loss_stops_the_run(monkeypatch: pytest.MonkeyPatch) -> None:
    _nan_after(monkeypatch, 10**6)
    monkeypatch.setattr(NFPFTrainer, "max_bad_steps", 3)
    cfg = dataclasses.replace(TINY, epochs=1)
    with pytest.warns(RuntimeWarning), pytest.raises(WorkError, match="3 consecutive"):
        train_with(NFPFTrainer, _split(8, 0), _split(2, 1), cfg)


def test_checkpoint_resume_and_load(tmp_path: Path) -> None:
    path = tmp_path / "nfpf.pt"
    train, val = _split(8, 0), _split(2, 1)
    one = dataclasses.replace(TINY, epochs=1)
    train_with(NFPFTrainer, train, val, one, out=path, dataset_checksum="abc")
    two = dataclasses.replace(TINY, epochs=2)
    with pytest.raises(UsageError, match="cannot resume"):
        train_with(NFPFTrainer, train, val, two, out=path, resume=True, dataset_checksum="other")
    with pytest.raises(UsageError, match="cannot resume"):
        train_with(
            NFPFTrainer,
            train,
            val,
            dataclasses.replace(two, lr=0.5),
            out=path,
            resume=True,
            dataset_checksum="abc",
        )
    resumed = train_with(
        NFPFTrainer, train, val, two, out=path, resume=True, dataset_checksum="abc"
    )
    full = train_with(NFPFTrainer, train, val, two, dataset_checksum="abc")
    hist_r, hist_f = resumed.history, full.history
    assert len(hist_r) == 2
    assert hist_r[1]["loss"] == pytest.approx(hist_f[1]["loss"], rel=1e-4)
    est = NFPFEstimator(particles=20)
    est.load_checkpoint(path, device="cpu")
    obs = _split(1, 3, length=10).segments(10)
    a, b = est.filter(obs, seed=2), _estimator(resumed.model, 20).filter(obs, seed=2)
    torch.testing.assert_close(a.means, b.means)
    assert est.dynamics_matrices() is not None and est.extra_columns()["nfpf_val_bpd"] > 0


def test_checkpoint_of_another_config_version_is_refused(tmp_path: Path) -> None:
    """A stored config without a field (an older version) must not be filled with defaults."""
    path = tmp_path / "nfpf.pt"
    train_with(
        NFPFTrainer, _split(8, 0), _split(2, 1), dataclasses.replace(TINY, epochs=1), out=path
    )
    load_with(NFPFTrainer, path)  # the untouched checkpoint loads
    ckpt = load_checkpoint(path)
    old = dict(
        ckpt.config, method={k: v for k, v in ckpt.config["method"].items() if k != "levels"}
    )
    save_checkpoint(path, kind=ckpt.kind, tensors=ckpt.tensors, config=old, state=ckpt.state)
    with pytest.raises(UsageError, match="lacks levels; it was written by another latentbench"):
        load_with(NFPFTrainer, path)
    new = dict(ckpt.config, method=dict(ckpt.config["method"], future_width=8))
    save_checkpoint(path, kind=ckpt.kind, tensors=ckpt.tensors, config=new, state=ckpt.state)
    with pytest.raises(UsageError, match="has unknown future_width"):
        NFPFEstimator(particles=4).load_checkpoint(path, device="cpu")


def test_estimator_params_map_to_the_config() -> None:
    est = NFPFEstimator(train_particles=8, epochs=2, dynamics="state")
    cfg = est.config(seed=5)
    assert (cfg.train_particles, cfg.epochs, cfg.dynamics, cfg.seed) == (8, 2, "state", 5)
    with pytest.raises(UsageError):
        NFPFEstimator(recipe="bogus")
    with pytest.raises(UsageError, match="fit or load_checkpoint"):
        NFPFEstimator().filter(_split(1, 0, 10).segments(10), seed=0)
