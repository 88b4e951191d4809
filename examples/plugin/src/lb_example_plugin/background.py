"""A trainable latentbench plug-in: the centroid of the pixels darker than a learned level.

`BackgroundConfig` (settings), `BackgroundTrainer` (a `latentbench.training.Trainer`) and
`BackgroundEstimator` (with `config_class` and `trainer_class`) are all a method needs for
`latentbench compare --methods background` and `latentbench train background` alike.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from latentbench.checkpoint import Checkpoint, config_from_dict
from latentbench.config import config_params, option
from latentbench.data import SplitData
from latentbench.errors import UsageError
from latentbench.estimators.base import Estimator, FilterOutput, Observations, ParamSpec
from latentbench.training import Generators, Trainer, load_with, train_with


@dataclass
class BackgroundConfig:
    """Settings of the background fit (`latentbench train background`)."""

    epochs: int = option(1, "passes over the train frames")
    batch: int = option(256, "frames per step")
    lr: float = option(0.01, "Adam learning rate")
    seed: int = option(0, "seed of the frame order")

    def validate(self) -> None:
        """Nothing can be wrong but a non-positive budget."""
        if self.epochs < 1 or self.batch < 1:
            raise UsageError("background: epochs and batch must be positive")


class Background(nn.Module):
    """One number: the frames' mean darkness, the level a pixel must pass to count."""

    def __init__(self, image_shape: tuple[int, int, int]) -> None:
        super().__init__()
        self.image_shape = image_shape
        self.level = nn.Parameter(torch.zeros(()))


class BackgroundTrainer(Trainer):
    """Least squares of the train frames' pixel darkness on one level, by Adam."""

    kind = "background"

    def __init__(
        self, train: SplitData, val: SplitData, cfg: BackgroundConfig, device: str
    ) -> None:
        self.train, self.config, self.device = train, cfg, torch.device(device)
        self.data_seed = self.noise_seed = cfg.seed
        self.image_shape = tuple(int(s) for s in train.images.shape[1:])

    @classmethod
    def model_from_checkpoint(cls, ckpt: Checkpoint, source: Path) -> Background:
        config_from_dict(BackgroundConfig, ckpt.config["method"], source=source)
        return Background(tuple(ckpt.config["image_shape"]))  # type: ignore[arg-type]

    def build(self, checkpoint: Checkpoint | None) -> None:
        self.model = Background(self.image_shape).to(self.device)  # type: ignore[arg-type]
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.config.lr)

    def steps_per_epoch(self) -> int:
        return math.ceil(self.train.n_frames / self.config.batch)

    def batches(self, epoch: int, gens: Generators) -> Iterator[Observations]:
        order = torch.randperm(self.train.n_frames, generator=gens.data)
        for a in range(0, len(order), self.config.batch):
            idx = order[a : a + self.config.batch]
            yield Observations(self.train.images[idx][:, None], torch.zeros(len(idx), 1, 1))

    def loss(
        self, batch: Observations, *, epoch: int, frac: float, gens: Generators
    ) -> tuple[Tensor, dict[str, float]]:
        return (1.0 - batch.float_images() - self.model.level).pow(2).mean(), {}

    def checkpoint_config(self) -> dict[str, Any]:
        return {"method": asdict(self.config), "image_shape": list(self.image_shape)}


class BackgroundEstimator(Estimator):
    """Latent z_t = (row, column) centroid of the darkness above the learned level."""

    name = "background"
    description = "centroid of the darkness above a learned level (example plug-in)"
    params: ClassVar[dict[str, ParamSpec]] = config_params(BackgroundConfig)
    config_class: ClassVar[type] = BackgroundConfig
    trainer_class = BackgroundTrainer

    def fit(self, train: SplitData, val: SplitData, *, seed: int, device: str) -> None:
        trainer = train_with(BackgroundTrainer, train, val, self.config(seed), device=device)
        self.model = trainer.model.cpu()

    def load_checkpoint(self, path: Path, *, device: str) -> None:
        self.model, _ = load_with(BackgroundTrainer, path)  # filtered on the CPU

    @torch.no_grad()
    def filter(self, obs: Observations, *, seed: int) -> FilterOutput:
        """(N, T, C, H, W) frames -> means (N, T, 2)."""
        diff = (1.0 - obs.float_images().mean(dim=2) - self.model.level).clamp_min(0)
        h, w = diff.shape[-2:]
        mass = diff.sum(dim=(-2, -1)).clamp_min(1e-6)
        rows = (diff.sum(-1) * torch.arange(h)).sum(-1) / mass
        cols = (diff.sum(-2) * torch.arange(w)).sum(-1) / mass
        return FilterOutput(means=torch.stack((rows, cols), dim=-1))
