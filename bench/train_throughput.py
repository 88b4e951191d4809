"""Training throughput per core: frames/s and achieved FLOP rate of each learned method's steps.

Run: `.venv/bin/python bench/train_throughput.py [--data data/quick.h5] [--steps 20]
[--threads 1]`. Each stage's steps run through its own `Trainer` (batches, loss, backward, Adam
step) on the train split, at the standard preset's settings, from an untrained model (a
step's cost does not depend on the weights): the autoencoder stage and its joint epochs
(ae-kf; SINDy-AE's are the same stage), NFPF's base fit and flow fit (the staged recipe's
stages 5 and 6), and NFPF's particle-filter bound (the optional PF epochs). The FLOPs of one
step (forward and backward) are counted by torch's FlopCounterMode (matmuls and
convolutions), and the core's peak is a large float32 matmul timed in the same process, so
the distance to the physical limit is on the page. The first `--warmup` steps are not timed.
The C heap is set as the CLI sets it (`heap.keep_freed_memory`).
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from latentbench.config import config_from_params
from latentbench.data import load_dataset
from latentbench.heap import keep_freed_memory
from latentbench.presets import get_preset
from latentbench.registry import get_class
from latentbench.torch_settings import flush_denormal
from latentbench.training import Generators, Trainer


def peak_flops(n: int = 2048, reps: int = 5) -> float:
    """FLOP/s of an n x n float32 matmul, the best of `reps` (the core's practical peak)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = 0.0
    for _ in range(reps):
        t0 = time.perf_counter()
        a @ b
        best = max(best, 2 * n**3 / (time.perf_counter() - t0))
    return best


def step_once(trainer: Trainer, batch: Any, gens: Generators, epoch: int) -> None:
    """One training step as `training.fit` takes it (loss, backward, optimizer step)."""
    trainer.optimizer.zero_grad(set_to_none=True)
    loss, _ = trainer.loss(trainer.to_device(batch), epoch=epoch, frac=0.0, gens=gens)
    loss.backward()
    trainer.optimizer.step()
    trainer.after_step()


def _endless(trainer: Trainer, epoch: int, gens: Generators) -> Iterator[Any]:
    """The epoch's batches over and over: a small dataset's epoch may hold fewer than the steps
    timed (the particle-filter bound's segments on the quick preset)."""
    while True:
        yield from trainer.batches(epoch, gens)


def measure(
    name: str, trainer: Trainer, gens: Generators, epoch: int, steps: int, warmup: int, peak: float
) -> float:
    """Time `steps` steps of epoch `epoch`'s batches, print one row, return its frames/s."""
    trainer.start_epoch(epoch)
    trainer.model.train()
    batches = _endless(trainer, epoch, gens)
    with flush_denormal(trainer.flush_denormal):
        for _ in range(warmup):
            step_once(trainer, next(batches), gens, epoch)
        counter = FlopCounterMode(display=False)
        with counter:
            first = next(batches)
            step_once(trainer, first, gens, epoch)
        flops = counter.get_total_flops()
        frames, t0 = 0, time.perf_counter()
        for _ in range(steps):
            batch = next(batches)
            step_once(trainer, batch, gens, epoch)
            frames += trainer.frames(batch)
        dt = time.perf_counter() - t0
    rate = flops * steps / dt
    print(
        f"{name:<24} {frames / dt:>10,.0f} {1000 * dt / steps:>9.1f} {flops / 1e9:>9.3f} "
        f"{rate / 1e9:>8.2f} {100 * rate / peak:>6.1f}%"
    )
    return frames / dt


def _generators(trainer: Trainer) -> Generators:
    data = torch.Generator().manual_seed(0)
    return Generators(noise=data, data=data)


def autoencoder(train: Any, val: Any) -> tuple[Trainer, Generators, int]:
    """ae-kf's trainer at the standard preset's settings, and its first joint epoch."""
    cls = get_class("ae-kf")
    params = {k: s.default for k, s in cls.params.items()}
    params.update(get_preset("standard").compare.method_params.get("ae-kf", {}))
    cfg = config_from_params(cls.config_class, params, seed=0)
    assert cls.trainer_class is not None
    trainer = cls.trainer_class(train, val, cfg, "cpu")
    trainer.build(None)
    gens = _generators(trainer)
    trainer.initialize(gens)
    return trainer, gens, int(cfg.epochs - cfg.finetune_epochs)


def nfpf_stages(train: Any, val: Any) -> dict[str, tuple[Trainer, Generators]]:
    """NFPF's base and flow fits on random smoothed latents, and its PF-bound trainer."""
    from latentbench.methods.nfpf.config import FROM_SCRATCH, GRAD_CLIP
    from latentbench.methods.nfpf.model import NFPFModel
    from latentbench.methods.nfpf.pretrain import BaseFit, FlowFit, StageConfig, ae_config_of

    cls = get_class("nfpf")
    params = {k: s.default for k, s in cls.params.items()}
    params.update(get_preset("standard").compare.method_params.get("nfpf", {}))
    cfg = config_from_params(cls.config_class, params, seed=0)
    shape = tuple(int(s) for s in train.images.shape[1:])
    model = NFPFModel(cfg, shape, ae_config_of(cfg))  # type: ignore[arg-type]
    model.flow.initialize(train.images[:256].float().div(255) + 0.002)
    g = torch.Generator().manual_seed(0)
    states = torch.randn(train.n_frames, cfg.latent_dim, generator=g)
    out: dict[str, tuple[Trainer, Generators]] = {}
    for name, stage, steps, batch, clip in (  # as `pretrain_from_ae_kf` sets them
        ("nfpf base fit", BaseFit, cfg.base_steps, cfg.base_batch, 0.0),
        ("nfpf flow fit", FlowFit, cfg.flow_steps, cfg.flow_batch, GRAD_CLIP),
    ):
        sc = StageConfig(steps, batch, cfg.pretrain_lr, clip, "bench")
        trainer = stage(model, train, states, sc)
        trainer.build(None)
        out[name] = (trainer, _generators(trainer))
    assert cls.trainer_class is not None
    scratch = config_from_params(cls.config_class, {**params, **FROM_SCRATCH}, seed=0)
    pf = cls.trainer_class(train, val, scratch, "cpu")
    pf.build(None)
    gens = _generators(pf)
    pf.initialize(gens)
    out["nfpf PF bound"] = (pf, gens)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data/quick.h5"))
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    keep_freed_memory()  # as the CLI and every run's worker do (bench/heap.py measures it)
    torch.set_num_threads(args.threads)
    if not args.data.exists():
        raise SystemExit(f"{args.data}: no such dataset (run `latentbench collect` first)")
    ds = load_dataset(args.data)
    train, val = ds.split("train").without_states(), ds.split("val")
    peak = peak_flops()
    print(
        f"torch {torch.__version__}, {args.threads} thread(s), load average "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; {args.data} ({train.n_frames} "
        f"train frames); peak (2048^2 float32 matmul): {peak / 1e9:.1f} GFLOP/s"
    )
    head = ("step", "frames/s", "ms/step", "GFLOP/st", "GFLOP/s", "peak")
    print("{:<24} {:>10} {:>9} {:>9} {:>8} {:>7}".format(*head))
    ae, gens, joint = autoencoder(train, val)
    measure("autoencoder", ae, gens, 0, args.steps, args.warmup, peak)
    try:
        measure("autoencoder joint", ae, gens, joint, args.steps, args.warmup, peak)
    except Exception as exc:  # the joint epochs fit the codes' model first
        print(f"{'autoencoder joint':<24} not measured: {type(exc).__name__}: {exc}")
    for name, (trainer, g) in nfpf_stages(train, val).items():
        measure(name, trainer, g, 0, args.steps, args.warmup, peak)


if __name__ == "__main__":
    main()
