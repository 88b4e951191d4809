"""Tests of the CNFPF estimator and trainer on a tiny synthetic dataset (8x8 frames)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from latentbench.data import SplitData
from latentbench.errors import WorkError
from latentbench.estimators.base import Observations
from latentbench.methods.cnfpf.config import CNFPFConfig
from latentbench.methods.cnfpf.estimator import CNFPFEstimator
from latentbench.methods.cnfpf.model import CNFPFModel
from latentbench.methods.cnfpf.train import CNFPFTrainer
from latentbench.methods.nfpf.config import FROM_SCRATCH, NFPFConfig
from latentbench.methods.nfpf.model import NFPFModel
from latentbench.methods.nfpf.train import NFPFTrainer
from latentbench.models.encoders import FrameEncoder
from latentbench.models.flow import ImageFlow
from latentbench.training import load_with, train_with

torch.set_num_threads(1)

#: NFPF's from-scratch recipe, one epoch on the PF bound, the Glow blocks free from the start
SCRATCH = {**FROM_SCRATCH, "epochs": 1, "flow_warmup": 0}
SCRATCH.update(window=8, batch=8, train_particles=4)
TINY = CNFPFConfig(  # the PF-bound objective end to end on a from-scratch NFPF
    nfpf=NFPFConfig(**SCRATCH),  # type: ignore[arg-type]
    objective="joint",
    epochs=1,
    window=8,
    batch=8,
    train_particles=4,
    embed_dim=8,
    flow_layers=2,
    flow_hidden=16,
    defensive=0.0,
)
pytestmark = pytest.mark.usefixtures("small_validation")


def _split(episodes: int, seed: int, length: int = 24) -> SplitData:
    """A bright column on an 8x8 frame moved by the controls: position p, velocity v."""
    gen = torch.Generator().manual_seed(seed)
    images, controls = [], []
    cols = torch.arange(8.0)
    for _ in range(episodes):
        p, v = 3.5 + torch.rand((), generator=gen) - 0.5, torch.zeros(())
        for t in range(length):
            u = 1.0 if torch.rand((), generator=gen) < 0.5 else -1.0
            frame = (220 * torch.exp(-0.5 * ((cols - p) / 0.7) ** 2)).expand(8, 8)
            images.append(frame.round().to(torch.uint8)[None])
            controls.append(0.0 if t == length - 1 else u)
            v = 0.8 * v + 0.2 * u
            p = (p + v).clamp(0.5, 6.5)
    return SplitData(
        images=torch.stack(images),
        controls=torch.tensor(controls)[:, None],
        lengths=torch.full((episodes,), length),
        name="tiny",
    )


def _untrained(dynamics: str = "linear") -> CNFPFModel:
    """A CNFPF model over a data-initialized (untrained) tiny NFPF model."""
    torch.manual_seed(0)
    cfg = dataclasses.replace(
        NFPFConfig(**FROM_SCRATCH),  # type: ignore[arg-type]
        levels=1, blocks=1, hidden_channels=8, flow_warmup=0,
    )  # fmt: skip
    nfpf = NFPFModel(cfg, (1, 8, 8))
    nfpf.flow.initialize(_split(2, 5).images.float().div(255) + 0.002)
    return CNFPFModel(dataclasses.replace(TINY, transition=dynamics), nfpf).eval()


def _obs(n: int = 3) -> Observations:
    seg = _split(n, 9).segments(24)
    return Observations(images=seg.images, controls=seg.controls)


def _run(model: torch.nn.Module, obs: Observations, **kw: bool) -> object:
    with torch.no_grad():
        return model.evidence(obs, particles=32, generator=torch.Generator().manual_seed(4), **kw)


@pytest.mark.parametrize("dynamics", ["linear", "flow"])
def test_prior_proposal_is_exactly_nfpfs_bootstrap_filter(dynamics: str) -> None:
    model, obs = _untrained(dynamics), _obs()
    boot = _run(model.nfpf, obs, proposal=False, keep=True)  # NFPF's own bootstrap PF
    for module in model.new_modules():  # a random, non-identity proposal (and dynamics flow)
        with torch.no_grad():
            for p in module.parameters():
                p.normal_(0.0, 0.05)
    moved = _run(model, obs, proposal=True, keep=True)
    assert not torch.allclose(moved.log_evidence, boot.log_evidence)
    model.proposal.reset_to_prior()
    if model.flow_dynamics is not None:
        model.flow_dynamics.flow.reset_to_identity()
    same = _run(model, obs, proposal=True, keep=True)
    for field in ("means", "particles", "log_weights", "log_evidence", "ess", "resampled"):
        assert torch.equal(getattr(same, field), getattr(boot, field)), field


def test_image_flow_and_encoder_run_once_per_frame(monkeypatch: pytest.MonkeyPatch) -> None:
    model, obs, calls = _untrained(), _obs(3), []
    for cls, name in ((ImageFlow, "encode"), (FrameEncoder, "forward")):
        original = getattr(cls, name)

        def counted(self: object, v: torch.Tensor, _o: object = original, _n: str = name) -> object:
            calls.append((_n, v.shape[0]))
            return _o(self, v)  # type: ignore[operator]

        monkeypatch.setattr(cls, name, counted)
    _run(model, obs, proposal=True)
    assert sorted(calls) == [("encode", 3 * 24), ("forward", 3 * 24)]


def test_train_writes_a_checkpoint_the_estimator_filters_with(tmp_path: Path) -> None:
    out = tmp_path / "cnfpf.pt"
    # the defensive mixture in training, and the default objective, which keeps NFPF fixed
    cfg = dataclasses.replace(TINY, defensive=0.1, objective=CNFPFConfig().objective)
    trainer = train_with(CNFPFTrainer,
        _split(6, 0), _split(2, 1), cfg, dataset_checksum="abc", out=out, resume=False,
        device="cpu", progress=False,
    )  # fmt: skip
    model = trainer.model
    assert out.exists() and (tmp_path / "cnfpf.nfpf.pt").exists()
    rec = trainer.history[-1]
    assert rec["epoch"] == 1 and rec["val_ess"] > 0
    est = CNFPFEstimator(particles=16)
    est.load_checkpoint(out, device="cpu")
    obs = _obs(2)
    res = est.filter(obs, seed=3)
    res.validate(2, 24)
    assert res.ess is not None and tuple(res.ess.shape) == (2, 24)
    assert res.particles is not None and tuple(res.particles.shape) == (2, 24, 16, 4)
    assert res.predict is not None and tuple(res.predict(5).shape) == (2, 19, 4)
    # the loaded model is the trained one: the same filter output as the in-memory model, to
    # the bit (its parameters' requires_grad flags too, which choose CPU kernels)
    again = _run(model, obs, proposal=True)
    loaded = _run(est.model, obs, proposal=True)
    assert torch.equal(again.log_evidence, loaded.log_evidence)
    assert torch.equal(again.means, loaded.means)
    flags = {n: p.requires_grad for n, p in model.named_parameters()}
    assert flags == {n: p.requires_grad for n, p in est.model.named_parameters()}
    assert est.extra_columns()["cnfpf_val_ess"] == rec["val_ess"]
    mats = est.dynamics_matrices()
    assert mats is not None and mats[0].shape == (4, 4) and mats[1].shape == (4, 1)


def test_resume_reproduces_an_uninterrupted_run(tmp_path: Path) -> None:
    train, val = _split(6, 0), _split(2, 1)
    kw = dict(dataset_checksum="abc", resume=True, device="cpu", progress=False)
    two = dataclasses.replace(TINY, epochs=2)
    full = train_with(CNFPFTrainer, train, val, two, out=tmp_path / "a.pt", **kw).model  # type: ignore[arg-type]
    train_with(CNFPFTrainer, train, val, TINY, out=tmp_path / "b.pt", **kw)  # type: ignore[arg-type]
    resumed = train_with(CNFPFTrainer, train, val, two, out=tmp_path / "b.pt", **kw).model  # type: ignore[arg-type]
    for (k, a), b in zip(full.state_dict().items(), resumed.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, msg=k)
    assert load_with(CNFPFTrainer, tmp_path / "b.pt")[1].state["epoch"] == 2


def test_freeze_model_learns_only_the_proposal(tmp_path: Path) -> None:
    train, val = _split(6, 0), _split(2, 1)
    kw = dict(dataset_checksum="abc", resume=False, device="cpu", progress=False)
    train_with(CNFPFTrainer, train, val, TINY, out=tmp_path / "c.pt", **kw)  # type: ignore[arg-type]
    cfg = dataclasses.replace(TINY, objective="bound", epochs=2)
    cfg = dataclasses.replace(cfg, init_checkpoint=str(tmp_path / "c.nfpf.pt"))
    tuned = train_with(CNFPFTrainer, train, val, cfg, out=None, **kw).model  # type: ignore[arg-type]
    nfpf_before = load_with(NFPFTrainer, tmp_path / "c.nfpf.pt")[0].state_dict()
    for k, v in tuned.nfpf.state_dict().items():
        assert torch.equal(v, nfpf_before[k]), k
    fresh = CNFPFModel(cfg, load_with(NFPFTrainer, tmp_path / "c.nfpf.pt")[0])
    pairs = zip(tuned.proposal.parameters(), fresh.proposal.parameters(), strict=True)
    assert any(not torch.equal(a, b) for a, b in pairs)


def _nan_after(monkeypatch: pytest.MonkeyPatch, good: int) -> None:
    """Make CNFPFModel.evidence return a NaN evidence after `good` training calls."""
    original, count = CNFPFModel.evidence, [0]

    def evidence(self: CNFPFModel, obs: Observations, **kw: object) -> object:
        res = original(self, obs, **kw)  # type: ignore[arg-type]
        if kw.get("differentiable"):
            count[0] += 1
            if count[0] > good:
                res.log_evidence = res.log_evidence * float("nan")
        return res

    monkeypatch.setattr(CNFPFModel, "evidence", evidence)


def test_nan_step_is_skipped_and_repeated_nans_stop_the_run(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    train, val = _split(6, 0), _split(2, 1)
    kw = dict(dataset_checksum="", out=None, resume=False, device="cpu", progress=False)
    init = tmp_path / "n.pt"
    train_with(NFPFTrainer, train, val, TINY.nfpf_config(), out=init)
    _nan_after(monkeypatch, 1)
    cfg = dataclasses.replace(TINY, epochs=2)
    cfg = dataclasses.replace(cfg, init_checkpoint=str(init))
    with pytest.warns(RuntimeWarning, match="non-finite loss or gradient, step skipped"):
        trainer = train_with(CNFPFTrainer, train, val, cfg, **kw)  # type: ignore[arg-type]
    skipped = sum(int(r["skipped"]) for r in trainer.history)
    assert skipped >= 2 and trainer.history[0]["loss"] == trainer.history[0]["loss"]  # not NaN
    assert all(torch.isfinite(p).all() for p in trainer.model.parameters())
    _nan_after(monkeypatch, 0)
    monkeypatch.setattr(CNFPFTrainer, "max_bad_steps", 3)
    cfg = dataclasses.replace(TINY, epochs=5, init_checkpoint=str(init))
    with pytest.warns(RuntimeWarning), pytest.raises(WorkError, match="3 consecutive"):
        train_with(CNFPFTrainer, train, val, cfg, **kw)  # type: ignore[arg-type]


def test_estimator_params_map_to_the_config() -> None:
    est = CNFPFEstimator(train_particles=7, objective="bound", transition="flow", epochs=2)
    cfg = est.config(seed=5)
    assert (cfg.train_particles, cfg.freeze_model, cfg.transition, cfg.epochs, cfg.seed) == (
        7, True, "flow", 2, 5,
    )  # fmt: skip
    assert not CNFPFEstimator(objective="joint").config(seed=0).freeze_model


_DEVICES = [
    "cpu",
    pytest.param(
        "cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
    ),
]


@pytest.mark.parametrize("objective", ["joint", "inclusive"])
@pytest.mark.parametrize("device", _DEVICES)
def test_every_tensor_of_a_training_step_is_on_the_configured_device(
    device: str, objective: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every tensor an op of a training step (loss, backward, clipping, Adam) reads or writes,
    and the noise generator, are on `device` (on a CUDA machine the same test runs on cuda)."""
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils._pytree import tree_flatten

    from latentbench import training

    train, val = _split(6, 0), _split(2, 1)
    init = tmp_path / "n.pt"
    train_with(NFPFTrainer, train, val, TINY.nfpf_config(), out=init)
    seen: set[str] = set()
    generators: set[str] = set()

    class Devices(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
            out = func(*args, **(kwargs or {}))
            for t in tree_flatten((args, kwargs, out))[0]:
                if isinstance(t, torch.Tensor):
                    seen.add(t.device.type)
            return out

    step = training._step

    def watched(trainer: object, batch: object, epoch: int, frac: float, gens: object) -> object:
        generators.add(gens.noise.device.type)  # type: ignore[attr-defined]
        with Devices():
            return step(trainer, batch, epoch, frac, gens)  # type: ignore[arg-type]

    monkeypatch.setattr(training, "_step", watched)
    cfg = dataclasses.replace(
        TINY, init_checkpoint=str(init), objective=objective, defensive=0.1,
    )  # fmt: skip
    trainer = train_with(CNFPFTrainer, train, val, cfg, device=device)
    assert trainer.history[-1]["skipped"] < trainer.steps_per_epoch()  # steps were taken
    assert seen == {device} and generators == {device}, (seen, generators)
