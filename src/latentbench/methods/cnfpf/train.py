"""Training of the CNFPF: its `Trainer` for the shared loop (`latentbench.training.fit`).

The trainer (i) gets an NFPF model, either from ``init_checkpoint`` or by training a short one
with NFPF's own trainer (the ``nfpf`` settings; checkpointed beside ``out`` as
``<out stem>.nfpf<suffix>``), then (ii) adds a `FlowProposal` (and, with ``transition="flow"``, a
`FlowDynamics` over NFPF's linear transition), both starting at the identity, and maximizes the
differentiable particle-filter estimate of log p(y_k:k+K | u) / (K D) computed with that
proposal. Samples are reparameterized, so the proposal gets gradients through them; ancestor
indices are not differentiated (see `latentbench.filtering`). Only the new modules learn, but
with ``objective="joint"``: then everything learns end to end, the NFPF parameters at
``MODEL_LR`` times the rate.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import Tensor

from latentbench.checkpoint import Checkpoint, config_from_dict
from latentbench.datatypes import Observations, SplitData
from latentbench.errors import UsageError, WorkError
from latentbench.methods.cnfpf.config import CNFPFConfig
from latentbench.methods.cnfpf.model import CNFPFModel
from latentbench.methods.nfpf.config import GRAD_CLIP, Validation
from latentbench.methods.nfpf.model import build_nfpf, evidence_bpd
from latentbench.model_cache import train_shared
from latentbench.registry import get_class
from latentbench.training import Generators, Trainer, load_with, train_with

__all__ = ["KIND", "CNFPFTrainer", "build_cnfpf"]

KIND = "cnfpf"
MODEL_LR = 0.5  #: learning-rate factor of the NFPF parameters, trained end to end


def build_cnfpf(ckpt: Checkpoint, source: Path) -> CNFPFModel:
    """An untrained CNFPF model of a checkpoint's config (`source` names the file in errors)."""
    nfpf = build_nfpf(
        ckpt.config["nfpf"], ckpt.config["image_shape"], source, ckpt.config.get("nfpf_ae")
    )
    return CNFPFModel(config_from_dict(CNFPFConfig, ckpt.config["method"], source=source), nfpf)


@torch.no_grad()
def validate(model: CNFPFModel, val: SplitData, settings: Validation) -> dict[str, float]:
    """Validation bits/dim and mean ESS of the PF with the proposal and of the bootstrap PF, on
    `settings`' val segments, both at the training particle count."""
    cfg = model.cfg
    length = min(settings.length, int(val.lengths.max()))
    segs = val.segments(length)
    dev = next(model.parameters()).device
    n = settings.segments
    seen = None if segs.observed is None else segs.observed[:n].to(dev)
    obs = Observations(segs.images[:n].to(dev), segs.controls[:n].to(dev), observed=seen)
    out = {}
    for name, use in (("", True), ("_bootstrap", False)):
        gen = torch.Generator(device=dev).manual_seed(cfg.seed + 7)
        try:
            res = model.evidence(obs, particles=cfg.train_particles, generator=gen, proposal=use)
        except WorkError:  # a segment with zero likelihood everywhere: record NaN, go on
            out[f"val_bpd{name}"] = out[f"val_ess{name}"] = math.nan
            continue
        out[f"val_bpd{name}"] = evidence_bpd(res.log_evidence, length, model.nfpf.flow.n_dims)
        out[f"val_ess{name}"] = float(res.ess.mean())
    return out


class CNFPFTrainer(Trainer):
    """CNFPF's part of the shared training loop.

    Arguments:
        train, val: splits (val only for validation bits/dim and ESS, a diagnostic).
        cfg: settings. device: torch device.

    The NFPF pre-training follows the run's files (`Trainer.run`): it checkpoints beside the
    CNFPF checkpoint and resumes with it, or, in a compare (`cache_dir`), is shared with the
    replicate's nfpf row.
    """

    kind = KIND
    flush_denormal = True
    grad_clip = GRAD_CLIP
    validation: ClassVar[Validation] = Validation()
    shared_generator = True  # one CPU stream for windows and noise (a GPU gets its own noise)

    @classmethod
    def model_from_checkpoint(cls, ckpt: Checkpoint, source: Path) -> CNFPFModel:
        """An untrained CNFPF model of the checkpoint's config (NFPF's inside it)."""
        return build_cnfpf(ckpt, source)

    @classmethod
    def check_trained(cls, model: Any, ckpt: Checkpoint, source: Path) -> None:
        """Whether NFPF's Glow blocks were released (not held in the weights)."""
        model.nfpf.flow.active = bool(ckpt.state.get("flow_active", True))

    def __init__(self, train: SplitData, val: SplitData, cfg: CNFPFConfig, device: str) -> None:
        cfg.validate()
        self.train, self.val, self.config = train.without_states(), val, cfg
        self.device = torch.device(device)
        self.noise_seed = self.data_seed = cfg.seed + 1000
        #: seconds of the NFPF pre-training, and those of them spent by another run (a compare)
        self.nfpf_fit_s, self.nfpf_reused_s = math.nan, 0.0
        self.model: CNFPFModel

    def _nfpf(self) -> Any:
        """The NFPF model from ``init_checkpoint`` or from a short NFPF training run."""
        cfg, run = self.config, self.run
        nfpf = get_class("nfpf").trainer_class  # NFPF's own training, by its record
        assert nfpf is not None
        if cfg.init_checkpoint:
            model, ckpt = load_with(nfpf, Path(cfg.init_checkpoint), str(self.device))
            checksum = run.dataset_checksum
            if checksum and ckpt.dataset_checksum and ckpt.dataset_checksum != checksum:
                raise UsageError(
                    f"{cfg.init_checkpoint}: NFPF checkpoint was trained on another dataset"
                )
            return model
        if run.cache_dir is not None:  # a compare: the replicate's nfpf row trains the same
            model, _, self.nfpf_fit_s, self.nfpf_reused_s = train_shared(
                nfpf, self.train, self.val, cfg.nfpf_config(), run.cache_dir,
                device=str(self.device),
            )  # fmt: skip
            return model
        out = None if run.out is None else Path(run.out)
        path = None if out is None else out.with_name(out.stem + ".nfpf" + out.suffix)
        t0 = time.perf_counter()
        model = train_with(
            nfpf, self.train, self.val, cfg.nfpf_config(), out=path, resume=run.resume,
            device=str(self.device), progress=run.progress,
            dataset_checksum=run.dataset_checksum,
        ).model  # fmt: skip
        self.nfpf_fit_s = time.perf_counter() - t0
        return model

    def build(self, checkpoint: Checkpoint | None) -> None:
        """The model (a resumed run rebuilds it from its checkpoint) and Adam: the new modules at
        lr, the used NFPF parts (flow, dynamics) at lr * MODEL_LR."""
        if checkpoint is not None:
            model = build_cnfpf(checkpoint, Path(str(self.run.out)))
            model.cfg = self.config
        else:
            model = CNFPFModel(self.config, self._nfpf())
        self.model = model.to(self.device)
        cfg = self.config
        groups = [
            {"params": [p for m in model.new_modules() for p in m.parameters()], "lr": cfg.lr}
        ]
        if not cfg.freeze_model:  # NFPF's parameters require grad (CNFPFModel sets it)
            used = list(model.nfpf.flow.parameters()) + list(model.nfpf.dynamics.parameters())
            groups.append({"params": [p for p in used if p.requires_grad], "lr": cfg.lr * MODEL_LR})
        self.optimizer = torch.optim.Adam(groups)

    def steps_per_epoch(self) -> int:
        return math.ceil(len(self.train.window_starts(self.config.window)) / self.config.batch)

    def batches(self, epoch: int, gens: Generators) -> Iterator[Observations]:
        return self.train.windows(self.config.window, self.config.batch, generator=gens.data)

    def loss(
        self, batch: Observations, *, epoch: int, frac: float, gens: Generators
    ) -> tuple[Tensor, dict[str, float]]:
        """-PF bound with the learned proposal / (K D), or the inclusive-KL surrogate; logs
        train bits/dim.

        ``objective=inclusive`` (NASMC, Gu, Ghahramani & Turner 2015): with the draws detached
        and the model frozen, d log Z^ / d theta = -sum_t sum_i W_t^i d log q(x_t^i) / d theta
        (W the normalized weights), so *minimizing* the same estimate log Z^ at detached draws
        is a step of maximum weighted likelihood of q at the filter's particles: q learns to
        cover the posterior instead of being pulled by the reparameterized path.
        """
        inclusive = self.config.objective == "inclusive"
        res = self.model.evidence(
            batch, particles=self.config.train_particles, generator=gens.noise,
            differentiable=True, detach=inclusive,
        )  # fmt: skip
        k, dims = batch.n_steps, self.model.nfpf.flow.n_dims
        bound = res.log_evidence.mean() / (k * dims)
        return (bound if inclusive else -bound), {
            "train_bpd": evidence_bpd(res.log_evidence, k, dims)
        }

    def clip_parameters(self) -> Iterable[Tensor]:
        return [p for g in self.optimizer.param_groups for p in g["params"]]

    def end_epoch(self, epoch: int, gens: Generators) -> dict[str, float]:
        return validate(self.model, self.val, self.validation)

    def checkpoint_config(self) -> dict[str, Any]:
        return {
            "method": asdict(self.config),
            "nfpf": asdict(self.model.nfpf.cfg),
            "nfpf_ae": asdict(self.model.nfpf.ae_config),
            "image_shape": list(self.model.nfpf.image_shape),
        }

    def extra_state(self) -> dict[str, Any]:
        """The flow's state, and the NFPF pre-training's seconds (a resumed or cached run
        reports them from here)."""
        return {"flow_active": self.model.nfpf.flow.active, "nfpf_fit_s": self.nfpf_fit_s}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.model.nfpf.flow.active = bool(state["flow_active"])
        self.nfpf_fit_s = float(state.get("nfpf_fit_s", math.nan))
