"""The one training loop of the learned methods (`latentbench train METHOD` and `fit`).

A method supplies a `Trainer`: its model and optimizer, its batches, its loss on one batch and
its per-epoch validation. `fit` owns everything else, the same way for every method:

- seeding and random state: two generators, `noise` on the model's device (dequantization,
  particle-filter noise) and `data` on the CPU (window cuts and order), seeded from the trainer
  (one CPU generator serves both where the trainer says `shared_generator`); their states are
  saved in every checkpoint and restored on resume, so a resumed run continues the same streams;
- device placement: batches are moved to the trainer's device before its loss sees them;
- non-finite steps, one policy: a step whose loss or gradient norm is not finite, or whose loss
  raises `WorkError` (a particle filter with zero weight everywhere), is skipped with a warning;
  the trainer's `max_bad_steps` consecutive skipped steps (across epochs) stop the run with a
  `WorkError`;
- gradient clipping at the trainer's `grad_clip` (0: none; the norm is still checked);
- a learning-rate schedule where the trainer has one (`Trainer.lr_factor`): every parameter
  group's rate is its initial rate times the factor, set before each step (so resuming keeps it);
- a checkpoint after every epoch (`latentbench.checkpoint`, atomic), `resume` from it (same
  settings but `epochs`, same dataset), and a final one marked done after `Trainer.finish`;
- progress (`latentbench.progress.Bar`), a log line and a history record per epoch.

`train_with` builds a method's trainer and runs `fit`; `load_with` rebuilds the trained model
from its checkpoint (`Trainer.model_from_checkpoint`, `Trainer.check_trained`): one pair of
functions for every method, read through the method's record (`latentbench.registry`).
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from latentbench.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from latentbench.config import config_identity, identity
from latentbench.datatypes import Observations
from latentbench.errors import UsageError, WorkError
from latentbench.progress import Bar
from latentbench.torch_settings import flush_denormal, seeded

__all__ = [
    "Generators",
    "RunFiles",
    "Trainer",
    "cosine_factor",
    "fit",
    "load_trained",
    "load_with",
    "seeded",
    "train_with",
]


@dataclass
class Generators:
    """The random streams of one training run.

    Attributes:
        noise: on the model's device: dequantization and particle noise.
        data: on the CPU: window cuts and order (the same object as `noise` when shared).
    """

    noise: torch.Generator
    data: torch.Generator

    def states(self) -> list[Tensor]:
        """Generator states to checkpoint (one when shared)."""
        if self.noise is self.data:
            return [self.noise.get_state()]
        return [self.noise.get_state(), self.data.get_state()]

    def set_states(self, states: list[Tensor]) -> None:
        """Restore what `states` saved."""
        if len(states) != len(self.states()):
            raise UsageError("checkpoint holds another number of generator states")
        for gen, state in zip((self.noise, self.data), states, strict=False):
            gen.set_state(state)


@dataclass(frozen=True)
class RunFiles:
    """Where a training run writes and what it may reuse; `fit` sets it on the trainer before
    `build`, so that a trainer whose first stage is another training run (CNFPF's NFPF) can
    checkpoint, resume and share that stage alike.

    Attributes:
        out: the checkpoint, or None. resume: continue from `out`. progress: draw bars.
        dataset_checksum: the dataset's sha256. cache_dir: a compare's shared model folder
            (`latentbench.model_cache`), or None.
    """

    out: Path | None = None
    resume: bool = False
    progress: bool = False
    dataset_checksum: str = ""
    cache_dir: Path | None = None


class Trainer:
    """One method's part of training; `fit` runs it. A subclass is made from (train split,
    val split, config, device) (what `train_with` passes), sets the attributes and overrides
    `build`, `batches`, `loss` and, to be loadable, `model_from_checkpoint`; the other hooks
    have no-op defaults.

    Attributes:
        kind: checkpoint kind and progress label (e.g. "nfpf").
        config: the method's config dataclass (fields epochs and seed at least).
        grad_clip: max gradient norm (0: none), a constant of the method, not a setting.
        max_bad_steps: consecutive non-finite steps before the run stops.
        device: torch device of the model.
        model, optimizer: set by `build`. history: set by `fit`, one record per epoch.
        noise_seed, data_seed: seeds of `Generators`; shared_generator: one CPU stream for both
            (only on the CPU; on a GPU the noise stream lives on the device).
        flush_denormal: train with denormal floats flushed to zero (`latentbench.torch_settings`).
    """

    kind: str = ""
    config: Any
    device: torch.device
    model: nn.Module
    optimizer: torch.optim.Optimizer
    history: list[dict[str, float]]
    noise_seed: int = 0
    data_seed: int = 0
    shared_generator: bool = False
    flush_denormal: bool = False
    grad_clip: float = 0.0
    max_bad_steps: int = 20
    run: RunFiles = RunFiles()

    @classmethod
    def model_from_checkpoint(cls, ckpt: Checkpoint, source: Path) -> nn.Module:
        """An untrained model of a checkpoint's stored config (`source` names it in errors)."""
        raise NotImplementedError

    @classmethod
    def check_trained(cls, model: nn.Module, ckpt: Checkpoint, source: Path) -> None:
        """After its weights are loaded: restore what the weights do not hold, or raise
        UsageError when the checkpoint's model is incomplete (default: nothing to do)."""

    def build(self, checkpoint: Checkpoint | None) -> None:
        """Create `model` and `optimizer` (from `checkpoint`'s config when resuming it)."""
        raise NotImplementedError

    def initialize(self, gens: Generators) -> None:
        """Data-dependent set-up of a fresh (not resumed) run, e.g. actnorm on a real batch."""

    def steps_per_epoch(self) -> int:
        """Number of batches one epoch yields (for the progress bar)."""
        raise NotImplementedError

    def batches(self, epoch: int, gens: Generators) -> Iterator[Any]:
        """The CPU batches of one epoch (`Observations` windows, or what `to_device` moves)."""
        raise NotImplementedError

    def to_device(self, batch: Any) -> Any:
        """A CPU batch on the trainer's device (default: an `Observations` window batch, its
        observed mask with it)."""
        seen = None if batch.observed is None else batch.observed.to(self.device)
        return Observations(
            images=batch.images.to(self.device),
            controls=batch.controls.to(self.device),
            observed=seen,
        )

    def frames(self, batch: Any) -> int:
        """Frames in a batch, for the frames/s figure (default: windows x window length)."""
        return int(batch.n_traj * batch.n_steps)

    def start_epoch(self, epoch: int) -> None:
        """Before epoch `epoch` (0-based): curricula, schedules."""

    def loss(
        self, batch: Any, *, epoch: int, frac: float, gens: Generators
    ) -> tuple[Tensor, dict[str, float]]:
        """Scalar loss of one batch (on the device) and numbers to log; may raise WorkError."""
        raise NotImplementedError

    def lr_factor(self, progress: float) -> float | None:
        """Learning-rate factor at `progress` (epochs done / epochs, in [0, 1)); None: leave
        the optimizer's rates alone (the default)."""
        return None

    def after_step(self) -> None:
        """After each optimizer step (e.g. re-apply a sparsity mask)."""

    def end_epoch(self, epoch: int, gens: Generators) -> dict[str, float]:
        """After epoch `epoch`, model in eval mode: validation and diagnostics to record."""
        return {}

    def clip_parameters(self) -> Iterable[Tensor]:
        """The parameters whose gradient norm is clipped and checked."""
        return self.model.parameters()

    def checkpoint_config(self) -> dict[str, Any]:
        """Plain config the model is rebuilt from; "method" must be `asdict(config)`."""
        return {"method": asdict(self.config)}

    def extra_state(self) -> dict[str, Any]:
        """Method state to checkpoint besides weights, optimizer and generators."""
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what `extra_state` saved."""

    def finish(self, gens: Generators) -> None:
        """After the last epoch (e.g. a refit); the final checkpoint is written after it."""

    def summary(self) -> str:
        """What `latentbench train` prints after training (e.g. discovered equations)."""
        return ""


def cosine_factor(progress: float, floor: float) -> float:
    """Cosine decay from 1 at progress 0 to `floor` at progress 1."""
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * min(max(progress, 0.0), 1.0)))


def _set_lr(optimizer: torch.optim.Optimizer, factor: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = group.setdefault("initial_lr", group["lr"]) * factor


def _resumable(config: dict[str, Any]) -> dict[str, Any]:
    """The settings a resumed run must share with its checkpoint: all but `epochs`."""
    return {k: v for k, v in config.items() if k != "epochs"}


def _generators(trainer: Trainer) -> Generators:
    data = torch.Generator().manual_seed(trainer.data_seed)
    if trainer.shared_generator and trainer.device.type == "cpu":
        return Generators(noise=data, data=data)
    noise = torch.Generator(device=trainer.device).manual_seed(trainer.noise_seed)
    return Generators(noise=noise, data=data)


def _step(
    trainer: Trainer, batch: Any, epoch: int, frac: float, gens: Generators
) -> dict[str, float] | None:
    """One gradient step; the logged numbers, or None when it was skipped (non-finite)."""
    opt = trainer.optimizer
    factor = trainer.lr_factor((epoch + frac) / max(int(trainer.config.epochs), 1))
    if factor is not None:
        _set_lr(opt, factor)
    opt.zero_grad(set_to_none=True)
    try:
        loss, logged = trainer.loss(batch, epoch=epoch, frac=frac, gens=gens)
    except WorkError:
        return None
    if not torch.isfinite(loss):
        return None
    loss.backward()
    clip = float(trainer.grad_clip)
    norm = nn.utils.clip_grad_norm_(list(trainer.clip_parameters()), clip if clip > 0 else math.inf)
    if not torch.isfinite(norm):
        opt.zero_grad(set_to_none=True)
        return None
    opt.step()
    trainer.after_step()
    return {"loss": float(loss.detach()), **logged}


def _save(trainer: Trainer, path: Path, state: dict[str, Any], checksum: str) -> None:
    save_checkpoint(
        path,
        kind=trainer.kind,
        tensors=dict(trainer.model.state_dict()),
        config=trainer.checkpoint_config(),
        dataset_checksum=checksum,
        state={**state, "optimizer": trainer.optimizer.state_dict(), **trainer.extra_state()},
    )


def fit(
    trainer: Trainer,
    *,
    out: Path | None = None,
    resume: bool = False,
    progress: bool = False,
    dataset_checksum: str = "",
    cache_dir: Path | None = None,
    generators: Generators | None = None,
) -> list[dict[str, float]]:
    """Train `trainer` for `trainer.config.epochs` epochs; checkpoint to `out` after each.

    Arguments:
        trainer: the method's trainer (not yet built).
        out: checkpoint file, or None. resume: continue from `out` when it exists.
        progress: draw a progress bar.
        dataset_checksum: sha256 of the dataset, recorded in (and checked against) `out`.
        cache_dir: a compare's shared model folder, for a trainer with a shared first stage.
        generators: the random streams to draw from, for a stage of another trainer's run
            (NFPF's staged fits); None: the trainer's own, seeded from `noise_seed` and
            `data_seed`. Either way their states go into the checkpoints and come back on
            resume.

    Returns:
        the history: one dict per epoch (epoch, loss and the method's logged numbers averaged
        over the epoch's steps, frames_per_s, seconds, skipped, and `end_epoch`'s numbers).

    Raises:
        WorkError: `max_bad_steps` consecutive skipped steps. UsageError: a checkpoint with
        other settings or another dataset.
    """
    trainer.run = RunFiles(out, resume, progress, dataset_checksum, cache_dir)
    with flush_denormal(trainer.flush_denormal):
        return _fit(trainer, out, resume, progress, dataset_checksum, generators)


def _fit(
    trainer: Trainer,
    out: Path | None,
    resume: bool,
    progress: bool,
    dataset_checksum: str,
    generators: Generators | None,
) -> list[dict[str, float]]:
    cfg = trainer.config
    log = logging.getLogger(f"latentbench.{trainer.kind}")
    ckpt = None
    if resume and out is not None and Path(out).exists():
        ckpt = load_checkpoint(out, kind=trainer.kind)
        stored = ckpt.config.get("method", {})
        if _resumable(identity(type(cfg), stored)) != _resumable(config_identity(cfg)):
            raise UsageError(f"{out}: checkpoint was trained with other settings; cannot resume")
        if ckpt.dataset_checksum != dataset_checksum:
            raise UsageError(f"{out}: checkpoint was trained on another dataset; cannot resume")
    trainer.build(ckpt)
    gens = _generators(trainer) if generators is None else generators
    start, history = 0, []
    if ckpt is not None:
        trainer.model.load_state_dict(ckpt.tensors)
        trainer.optimizer.load_state_dict(ckpt.state["optimizer"])
        gens.set_states(list(ckpt.state["generators"]))
        trainer.load_extra_state(ckpt.state)
        start, history = int(ckpt.state["epoch"]), list(ckpt.state["history"])
        if ckpt.state.get("done", False) and start >= cfg.epochs:  # finished: nothing to redo
            trainer.history = history
            trainer.model.eval()
            return history
    else:
        trainer.initialize(gens)
    n_steps = trainer.steps_per_epoch()
    bad = 0  # consecutive skipped steps, across epochs
    with Bar(
        trainer.kind, cfg.epochs * n_steps, completed=start * n_steps, enabled=progress
    ) as bar:
        for epoch in range(start, cfg.epochs):
            trainer.model.train()
            trainer.start_epoch(epoch)
            logged: dict[str, list[float]] = {}
            skipped, frames, t0 = 0, 0, time.perf_counter()
            for i, cpu_batch in enumerate(trainer.batches(epoch, gens)):
                got = _step(trainer, trainer.to_device(cpu_batch), epoch, i / n_steps, gens)
                if got is None:
                    skipped, bad = skipped + 1, bad + 1
                    warnings.warn(
                        f"{trainer.kind}: epoch {epoch + 1} step {i + 1}: non-finite loss or "
                        "gradient, step skipped",
                        RuntimeWarning,
                        stacklevel=2,
                    )
                    if bad >= trainer.max_bad_steps:
                        raise WorkError(
                            f"{trainer.kind}: training diverged: {bad} consecutive non-finite "
                            f"steps at epoch {epoch + 1}; try a lower lr"
                        )
                    continue
                bad = 0
                for k, v in got.items():
                    logged.setdefault(k, []).append(v)
                frames += trainer.frames(cpu_batch)
                fps = frames / (time.perf_counter() - t0)
                info = " ".join(f"{k} {v:.4g}" for k, v in got.items())
                bar.advance(info=f"epoch {epoch + 1} {info} {fps:.0f} frames/s")
            seconds = time.perf_counter() - t0
            trainer.model.eval()
            rec: dict[str, float] = {
                "epoch": epoch + 1,
                **{k: float(np.mean(v)) for k, v in logged.items()},
                "frames_per_s": frames / max(seconds, 1e-9),
                "seconds": seconds,
                "skipped": skipped,
                **trainer.end_epoch(epoch, gens),
            }
            history.append(rec)
            trainer.history = history
            log.info(f"{trainer.kind}: " + " ".join(f"{k} {v:.4g}" for k, v in rec.items()))
            if out is not None:
                state = {"epoch": epoch + 1, "history": history, "done": False}
                _save(trainer, Path(out), {**state, "generators": gens.states()}, dataset_checksum)
    trainer.history = history
    trainer.finish(gens)
    trainer.model.eval()
    if out is not None:
        state = {"epoch": cfg.epochs, "history": history, "done": True}
        _save(trainer, Path(out), {**state, "generators": gens.states()}, dataset_checksum)
    return history


def load_trained(
    path: Path, *, kind: str, build: Callable[[Checkpoint], nn.Module], device: str
) -> tuple[nn.Module, Checkpoint]:
    """A trained model from its checkpoint, in eval mode on `device`.

    Arguments:
        path: the checkpoint. kind: the method that must have written it.
        build: an untrained model from the checkpoint's config (it may raise UsageError).
        device: where the model goes.

    Returns:
        (model, checkpoint); `checkpoint.state` has the history and the method's extra state.

    Raises:
        UsageError: a missing, foreign, tampered or mismatching checkpoint, or one whose
        training did not finish.
    """
    ckpt = load_checkpoint(path, kind=kind)
    try:
        model = build(ckpt)
        model.load_state_dict(ckpt.tensors)
    except (KeyError, TypeError, RuntimeError, ValueError) as exc:
        msg = str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__
        raise UsageError(f"{path}: checkpoint does not match the {kind} model ({msg})") from None
    if not ckpt.state.get("done", False):
        raise UsageError(f"{path}: training did not finish; resume it first")
    return model.to(device).eval(), ckpt


def train_with(
    trainer_class: type[Trainer],
    train: Any,
    val: Any,
    cfg: Any,
    *,
    device: str = "cpu",
    out: Path | None = None,
    resume: bool = False,
    progress: bool = False,
    dataset_checksum: str = "",
    cache_dir: Path | None = None,
) -> Trainer:
    """Make `trainer_class(train, val, cfg, device)` and train it with `fit`.

    Returns:
        the trained trainer (`.model`, `.history`, `.summary()`).
    """
    # every Trainer subclass is made from (train, val, cfg, device); the base has no __init__
    trainer = trainer_class(train, val, cfg, device)  # type: ignore[call-arg]
    fit(
        trainer, out=out, resume=resume, progress=progress, dataset_checksum=dataset_checksum,
        cache_dir=cache_dir,
    )  # fmt: skip
    return trainer


def load_with(
    trainer_class: type[Trainer], path: Path, device: str = "cpu"
) -> tuple[nn.Module, Checkpoint]:
    """The model a `trainer_class` run wrote to `path`: (model in eval mode on `device`, its
    checkpoint). UsageError as `load_trained`, or from `Trainer.check_trained`."""
    path = Path(path)
    model, ckpt = load_trained(
        path,
        kind=trainer_class.kind,
        build=lambda c: trainer_class.model_from_checkpoint(c, path),
        device=device,
    )
    trainer_class.check_trained(model, ckpt, path)
    return model, ckpt
