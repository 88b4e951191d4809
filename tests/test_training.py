"""The shared training loop (`latentbench.training.fit`) with a toy trainer: resume continues
the same random streams, one non-finite-step policy, batches on the device, done checkpoints."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from torch import Tensor, nn

from latentbench.checkpoint import Checkpoint
from latentbench.config import option
from latentbench.data import SplitData
from latentbench.datatypes import Observations
from latentbench.errors import UsageError, WorkError
from latentbench.training import Generators, Trainer, cosine_factor, fit, load_trained, seeded


@dataclass
class ToyConfig:
    epochs: int = option(3, "passes")
    seed: int = option(0, "seed")
    lr: float = option(0.05, "learning rate")


def _split() -> SplitData:
    gen = torch.Generator().manual_seed(0)
    images = torch.randint(0, 255, (60, 1, 2, 2), generator=gen, dtype=torch.uint8)
    controls = torch.randn(60, 1, generator=gen)
    return SplitData(images, controls, torch.tensor([20, 20, 20]))


class ToyTrainer(Trainer):
    """Regress the controls on the mean pixel, with noise from `gens.noise`."""

    kind = "toy"
    grad_clip = 1.0
    max_bad_steps = 3

    def __init__(self, cfg: ToyConfig, *, nan_steps: int = 0) -> None:
        self.config, self.device, self.train = cfg, torch.device("cpu"), _split()
        self.noise_seed, self.data_seed = cfg.seed + 1, cfg.seed
        self.nan_steps, self.devices_seen = nan_steps, set()

    def build(self, checkpoint: Checkpoint | None) -> None:
        with seeded(self.config.seed):
            self.model = nn.Linear(1, 1)
        self.optimizer = torch.optim.SGD(self.model.parameters(), lr=self.config.lr)

    def steps_per_epoch(self) -> int:
        return math.ceil(len(self.train.window_starts(5)) / 2)

    def batches(self, epoch: int, gens: Generators) -> Iterator[Observations]:
        return self.train.windows(5, 2, generator=gens.data)

    def loss(
        self, batch: Observations, *, epoch: int, frac: float, gens: Generators
    ) -> tuple[Tensor, dict[str, float]]:
        self.devices_seen.add(batch.images.device.type)
        x = batch.float_images().mean((2, 3, 4))[..., None]
        noise = torch.randn(x.shape, generator=gens.noise)
        loss = (self.model(x + 0.01 * noise) - batch.controls).pow(2).mean()
        if self.nan_steps > 0:
            self.nan_steps -= 1
            loss = loss * math.nan
        return loss, {"mse": float(loss.detach())}

    def end_epoch(self, epoch: int, gens: Generators) -> dict[str, float]:
        return {"weight": float(self.model.weight.detach())}


def test_resume_continues_the_same_random_streams(tmp_path: Path) -> None:
    full = ToyTrainer(ToyConfig(epochs=3))
    fit(full)
    path = tmp_path / "toy.pt"
    fit(ToyTrainer(ToyConfig(epochs=1)), out=path, dataset_checksum="abc")
    resumed = ToyTrainer(ToyConfig(epochs=3))
    fit(resumed, out=path, resume=True, dataset_checksum="abc")
    assert [h["weight"] for h in resumed.history] == [h["weight"] for h in full.history]
    for a, b in zip(full.model.parameters(), resumed.model.parameters(), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(UsageError, match="another dataset"):
        fit(ToyTrainer(ToyConfig(epochs=4)), out=path, resume=True, dataset_checksum="xyz")
    with pytest.raises(UsageError, match="other settings"):
        fit(ToyTrainer(ToyConfig(epochs=4, lr=0.1)), out=path, resume=True, dataset_checksum="abc")


def test_non_finite_steps_are_skipped_then_stop_the_run() -> None:
    trainer = ToyTrainer(ToyConfig(epochs=2), nan_steps=2)
    with pytest.warns(RuntimeWarning, match="non-finite loss or gradient, step skipped"):
        fit(trainer)
    assert [h["skipped"] for h in trainer.history] == [2, 0]
    assert all(torch.isfinite(p).all() for p in trainer.model.parameters())
    with pytest.warns(RuntimeWarning), pytest.raises(WorkError, match="3 consecutive"):
        fit(ToyTrainer(ToyConfig(epochs=2), nan_steps=10**6))


def test_batches_reach_the_loss_on_the_trainer_device() -> None:
    trainer = ToyTrainer(ToyConfig(epochs=1))
    fit(trainer)
    assert trainer.devices_seen == {"cpu"}


def test_only_a_finished_checkpoint_loads(tmp_path: Path) -> None:
    path = tmp_path / "toy.pt"
    trainer = ToyTrainer(ToyConfig(epochs=2))
    fit(trainer, out=path)

    def build(ckpt: Checkpoint) -> nn.Module:
        return nn.Linear(1, 1)

    model, ckpt = load_trained(path, kind="toy", build=build, device="cpu")
    assert ckpt.state["done"] and len(ckpt.state["history"]) == 2
    assert torch.equal(model.weight, trainer.model.weight)

    class Interrupted(ToyTrainer):
        def finish(self, gens: Generators) -> None:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(Interrupted(ToyConfig(epochs=1)), out=path)
    with pytest.raises(UsageError, match="did not finish"):
        load_trained(path, kind="toy", build=build, device="cpu")


class CosineToy(ToyTrainer):
    """ToyTrainer with the cosine schedule; records the rate each step ran with, and can be
    interrupted before epoch `stop_at` (0-based) as a killed run would be."""

    stop_at: int | None = None

    def lr_factor(self, progress: float) -> float | None:
        return cosine_factor(progress, 0.1)

    def start_epoch(self, epoch: int) -> None:
        if epoch == self.stop_at:
            raise KeyboardInterrupt

    def loss(self, batch, *, epoch, frac, gens):  # type: ignore[no-untyped-def]
        self.rates = [*getattr(self, "rates", []), self.optimizer.param_groups[0]["lr"]]
        return super().loss(batch, epoch=epoch, frac=frac, gens=gens)


def test_cosine_schedule_sets_every_step_and_survives_resume(tmp_path: Path) -> None:
    """The rate starts at lr, decays monotonically towards floor * lr, and a run interrupted
    after its first epoch and resumed steps with the rates of an uninterrupted one."""
    assert cosine_factor(0.0, 0.1) == 1.0 and math.isclose(cosine_factor(1.0, 0.1), 0.1)
    full = CosineToy(ToyConfig(epochs=3))
    fit(full)
    rates = full.rates
    assert rates[0] == pytest.approx(0.05)
    assert all(a >= b for a, b in zip(rates, rates[1:], strict=False)) and rates[-1] < 0.012
    part = CosineToy(ToyConfig(epochs=3))
    part.stop_at = 1
    with pytest.raises(KeyboardInterrupt):
        fit(part, out=tmp_path / "c.pt")
    rest = CosineToy(ToyConfig(epochs=3))
    fit(rest, out=tmp_path / "c.pt", resume=True)
    assert part.rates + rest.rates == pytest.approx(rates)
    for a, b in zip(full.model.parameters(), rest.model.parameters(), strict=True):
        assert torch.equal(a, b)
