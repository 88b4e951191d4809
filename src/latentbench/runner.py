"""The run grid: one job per (method label, parameters, dataset, seed), executed and stored.

A run is identified by its label, resolved parameters, dataset checksum and replicate seed; its
seed is hashed from that identity, so results do not depend on the order jobs run in
(docs/design.md section 7). `execute_run` is a top-level function of picklable arguments so any
backend (sequential, local processes, dask, ray: `latentbench.backends`) can run it; it writes its
own result file `runs/<run_id>.json` atomically the moment it ends. A run that raises, or yields a
non-finite output, becomes an error row with the reason; the grid goes on.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import subprocess
import threading
import time
import traceback
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from latentbench import __version__
from latentbench.config import ParamValue, at_backfill
from latentbench.datatypes import FilterOutput, Observations
from latentbench.errors import LatentbenchError, UsageError
from latentbench.estimators.base import Estimator
from latentbench.heap import keep_freed_memory, release_freed_memory
from latentbench.io import atomic_path, atomic_write_text
from latentbench.model_cache import take_waited_s
from latentbench.registry import MethodSpec, format_value, get_class
from latentbench.torch_settings import flush_denormal, isolated

__all__ = [
    "RunSpec",
    "CompareContext",
    "run_seed",
    "build_grid",
    "execute_run",
    "store_run",
    "load_run",
    "git_info",
    "base_row",
    "probe_subset",
    "probe_indices",
    "longest_first",
    "next_ready",
    "prerequisites",
    "seed_label",
]


@dataclass(frozen=True)
class RunSpec:
    """One job of the grid (picklable)."""

    method: str
    label: str
    params: dict[str, ParamValue]  # resolved: preset defaults overridden by explicit ones
    replicate: int  # the user's seed value (--seeds)
    seed: int  # hashed run seed
    run_id: str


@dataclass(frozen=True)
class CompareContext:
    """What every run of one compare needs (picklable)."""

    dataset_path: str
    dataset_checksum: str
    out_dir: str
    eval_length: int = 50
    burn_in: int = 5
    probe_segments: int = 40
    device: str = "cpu"
    torch_threads: int = 0  # torch threads in each run; 0 = leave torch's setting
    checkpoints: dict[str, str] = field(default_factory=dict)
    #: method -> the training settings its checkpoint was written with (`checkpoint_params`),
    #: which a row that loads it reports in its p_ columns
    checkpoint_params: dict[str, dict[str, Any]] = field(default_factory=dict)
    control_episodes: int = 0  # closed-loop control episodes per run after scoring; 0 = off
    model_cache: str = ""  # folder of models shared between runs (`model_cache`); "" = none


def checkpoint_params(method: str, path: Path) -> dict[str, Any]:
    """The training settings a built-in method's checkpoint was written with, by parameter
    name (nested ones dotted, the seed left out; a nested config from the checkpoint's own key
    of that name where it has one, as CNFPF's "nfpf"): what a row loading it reports. {} for a
    method without a config class or a file `load_checkpoint` cannot read (the run's own load
    then reports it)."""
    from latentbench.checkpoint import config_from_dict, load_checkpoint
    from latentbench.config import config_params

    cls = get_class(method)
    if cls.config_class is None:
        return {}
    try:
        ckpt = load_checkpoint(path)
        cfg = asdict(config_from_dict(cls.config_class, ckpt.config["method"], source=path))
        for f in fields(cls.config_class):
            inner = f.metadata.get("nested")
            if isinstance(inner, type) and isinstance(ckpt.config.get(f.name), dict):
                # the model's own copy (CNFPF's NFPF, which --init-checkpoint may replace)
                cfg[f.name] = asdict(config_from_dict(inner, ckpt.config[f.name], source=path))
    except (LatentbenchError, KeyError, TypeError):
        return {}
    out: dict[str, Any] = {}
    for name in config_params(cls.config_class):
        value: Any = cfg
        for part in name.split("."):
            value = value[part]
        out[name] = value
    return out


def run_seed(base_seed: int, label: str, checksum: str, replicate: int) -> int:
    """Seed hashed from the run's identity (independent of execution order), in [0, 2**31)."""
    h = hashlib.sha256(f"{base_seed}|{label}|{checksum}|{replicate}".encode()).digest()
    return int.from_bytes(h[:4], "little") & 0x7FFFFFFF


def _seed_chain(method: str) -> list[str]:
    """The methods along `method`'s `seed_as` chain, nearest first (CNFPF: nfpf, ae-kf)."""
    chain: list[str] = []
    nxt = get_class(method).seed_as
    while nxt is not None:
        if nxt in chain or nxt == method:
            raise UsageError(f"method {method!r}: seed_as loops back to {nxt!r}")
        chain.append(nxt)
        nxt = get_class(nxt).seed_as
    return chain


def seed_label(method: str) -> str | None:
    """The method whose run seed a run of `method` takes: the end of its `seed_as` chain (CNFPF
    takes NFPF's, which takes ae-kf's), or None (its own label's)."""
    chain = _seed_chain(method)
    return chain[-1] if chain else None


def prerequisites(spec: RunSpec, runs: list[RunSpec]) -> list[RunSpec]:
    """The runs of `runs` whose models `spec`'s run may reuse: those of its replicate whose
    method is on its `seed_as` chain."""
    chain = _seed_chain(spec.method)
    return [r for r in runs if r.method in chain and r.replicate == spec.replicate]


def build_grid(
    specs: list[MethodSpec],
    seeds: list[int],
    checksum: str,
    method_defaults: dict[str, dict[str, Any]] | None = None,
) -> list[RunSpec]:
    """Expand methods x seeds into RunSpecs with resolved parameters and hashed seeds."""
    method_defaults = method_defaults or {}
    runs = []
    for spec in specs:
        cls = get_class(spec.name)
        params: dict[str, ParamValue] = {k: s.default for k, s in cls.params.items()}
        params.update(method_defaults.get(spec.name, {}))
        params.update(spec.params)
        for rep in seeds:
            ident = json.dumps(
                [
                    spec.label,
                    {  # a backfilled field at its old value leaves the id as it was
                        k: format_value(v)
                        for k, v in sorted(params.items())
                        if k not in cls.params or not at_backfill(cls.params[k].backfill, v)
                    },
                    checksum,
                    rep,
                ],
                sort_keys=True,
            )
            run_id = hashlib.sha256(ident.encode()).hexdigest()[:16]
            runs.append(
                RunSpec(
                    spec.name,
                    spec.label,
                    params,
                    rep,
                    run_seed(0, seed_label(spec.name) or spec.label, checksum, rep),
                    run_id,
                )
            )
    return runs


_DATA_CACHE: dict[str, Any] = {}


def _dataset(ctx: CompareContext) -> Any:
    """Load (once per process) and validate the dataset; check it is the expected one."""
    from latentbench.data import load_dataset

    ds = _DATA_CACHE.get(ctx.dataset_path)
    if ds is None:
        ds = load_dataset(ctx.dataset_path)
        _DATA_CACHE.clear()
        _DATA_CACHE[ctx.dataset_path] = ds
    if ds.checksum != ctx.dataset_checksum:
        raise UsageError(f"{ctx.dataset_path}: checksum changed since the compare started")
    return ds


class _PeakRSS:
    """Samples this process's resident memory in a thread; `peak_mb` after `stop()`."""

    def __init__(self, interval: float = 0.05) -> None:
        import psutil

        self._proc = psutil.Process()
        self._interval = interval
        self.peak = self._proc.memory_info().rss
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.wait(self._interval):
            self.peak = max(self.peak, self._proc.memory_info().rss)

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._proc.memory_info().rss)
        return self.peak / 2**20


def git_info() -> tuple[str, bool | None]:
    """(commit, dirty) of the latentbench source tree; ("", None) outside a git checkout."""
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(here), "status", "--porcelain", "--", "."],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout
        return commit, bool(dirty.strip())
    except (OSError, subprocess.SubprocessError):
        return "", None


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _seed_all(seed: int) -> None:
    import random

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def longest_first(runs: list[RunSpec]) -> list[RunSpec]:
    """The runs in the order that keeps every core busy to the end: the longest first
    (`Estimator.standard_cost_s`, an unknown cost first of all), a run that reuses other
    methods' models of its replicate (`Estimator.seed_as`, followed to its end) after those
    methods' runs, ties in grid order. Results do not depend on the order (each run's seed is
    hashed from its identity)."""

    def cost(spec: RunSpec) -> float:
        c = get_class(spec.method).standard_cost_s
        return math.inf if c is None else float(c)

    order = sorted(range(len(runs)), key=lambda i: -cost(runs[i]))
    index = {id(r): i for i, r in enumerate(runs)}
    out: list[RunSpec] = []
    placed: set[int] = set()

    def place(i: int) -> None:
        if i in placed:
            return
        placed.add(i)
        needs = prerequisites(runs[i], runs)
        for j in sorted((index[id(r)] for r in needs), key=lambda j: -cost(runs[j])):
            place(j)  # the runs it reuses, and theirs, go first
        out.append(runs[i])

    for i in order:
        place(i)
    return out


def next_ready(queue: list[RunSpec], in_flight: list[RunSpec]) -> int | None:
    """Index in `queue` of the run to start next: the first that would not wait for a model an
    in-flight run is still training (`prerequisites`); None if each would (start it when a
    run ends). With nothing in flight, the first."""
    for k, spec in enumerate(queue):
        if not any(r in in_flight for r in prerequisites(spec, queue + in_flight)):
            return k
    return None if in_flight else (0 if queue else None)


def probe_indices(n: int, k: int, seed: int) -> torch.Tensor:
    """(min(n, k),) sorted indices of the trajectories `probe_subset` keeps."""
    if n <= k:
        return torch.arange(n)
    g = torch.Generator().manual_seed(seed)
    return torch.randperm(n, generator=g)[:k].sort().values


def probe_subset(obs: Observations, k: int, seed: int) -> Observations:
    """At most k trajectories of `obs`, chosen with a seeded generator."""
    return obs if obs.n_traj <= k else obs.subset(probe_indices(obs.n_traj, k, seed))


def _check_output(out: FilterOutput, obs: Observations, what: str) -> None:
    try:
        out.validate(obs.n_traj, obs.n_steps)
    except ValueError as exc:
        raise RuntimeError(f"{what}: {exc}") from None


def base_row(spec: RunSpec, ctx: CompareContext) -> dict[str, Any]:
    """The identity columns of a run's CSV row (status ok until something else happens)."""
    commit, dirty = git_info()
    row: dict[str, Any] = {
        "run_id": spec.run_id,
        "run_date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "git_commit": commit,
        "git_dirty": dirty,
        "latentbench_version": __version__,
        "torch_version": torch.__version__,
        "device": ctx.device,
        "dataset_path": ctx.dataset_path,
        "dataset_checksum": ctx.dataset_checksum,
        "n_train_episodes": math.nan,
        "n_test_episodes": math.nan,
        "method": spec.method,
        "method_label": spec.label,
    }
    trained = ctx.checkpoint_params.get(spec.method, {})
    for k, v in sorted(spec.params.items()):
        row[f"p_{k}"] = trained.get(k, v)
    row.update({"seed": spec.replicate, "run_seed": spec.seed, "status": "ok", "reason": ""})
    return row


def execute_run(spec: RunSpec, ctx: CompareContext) -> tuple[dict[str, Any], dict[str, Any]]:
    """Fit, filter and score one run.

    Returns:
        the CSV row (status ok, error or skipped) and the plot trajectory arrays (empty unless
        ok). Nothing is written here: the caller stores both with `store_run` as soon as the
        run ends, wherever it ran.
    """

    keep_freed_memory()  # every backend's worker is a process of its own; idempotent
    release_freed_memory()  # so peak_mem_mb starts from this run's own memory
    with isolated(ctx.torch_threads):  # no run leaks a process-wide torch setting
        return _execute(spec, ctx)


def _execute(spec: RunSpec, ctx: CompareContext) -> tuple[dict[str, Any], dict[str, Any]]:
    from latentbench.results import METRIC_COLUMNS

    row = base_row(spec, ctx)
    row.update({c: math.nan for c in METRIC_COLUMNS})
    traj: dict[str, Any] = {}
    try:
        row.update(_run_body(spec, ctx, row, traj))
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # a failed run becomes an error row; the grid goes on
        row["status"] = "error"
        row["reason"] = _reason(exc)
        if os.environ.get("LATENTBENCH_DEBUG"):
            row["traceback"] = traceback.format_exc()
        traj.clear()
    return row, traj


def _reason(exc: BaseException) -> str:
    msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if isinstance(exc, LatentbenchError):
        return msg[:300]
    return f"{type(exc).__name__}: {msg}"[:300]


def _run_body(
    spec: RunSpec,
    ctx: CompareContext,
    row: dict[str, Any],
    traj: dict[str, Any],
    keep: dict[str, Any] | None = None,
) -> dict[str, Any]:
    ds = _dataset(ctx)
    cls = get_class(spec.method)
    with flush_denormal(cls.flush_denormal):  # for fit, filter, scoring and control
        return _run_estimator(cls, spec, ctx, ds, row, traj, keep)


def run_one(
    spec: RunSpec, ctx: CompareContext, keep: dict[str, Any] | None = None
) -> dict[str, Any]:
    """One run in this process, raising on failure (`latentbench control`).

    Returns the metric columns; `keep` (if given) receives the fitted "estimator" and
    "probe", and its "record" (a `control.EpisodeRecord`) the first control episode.
    """
    row = base_row(spec, ctx)
    with isolated(ctx.torch_threads):
        return _run_body(spec, ctx, row, {}, keep)


def _run_estimator(
    cls: type[Estimator],
    spec: RunSpec,
    ctx: CompareContext,
    ds: Any,
    row: dict[str, Any],
    traj: dict[str, Any],
    keep: dict[str, Any] | None = None,
) -> dict[str, Any]:
    from latentbench.scoring import distractor_r2, score, trajectory_for_plot
    from latentbench.tasks import task_of
    from latentbench.tasks.nuisance import distractor_targets, step_groups

    task = task_of(ds.attrs)
    est: Estimator = cls(**spec.params)
    reason = est.skip(dict(ds.attrs))
    if reason:
        return {"status": "skipped", "reason": reason}
    train, val, test = ds.split("train"), ds.split("val"), ds.split("test")
    row["n_train_episodes"], row["n_test_episodes"] = train.n_episodes, test.n_episodes
    test_obs = test.segments(ctx.eval_length)
    train_segments = train.segments(ctx.eval_length)
    probe_idx = probe_indices(train_segments.n_traj, ctx.probe_segments, spec.seed)
    probe_obs = probe_subset(train_segments, ctx.probe_segments, spec.seed)
    # the file frames of every scored step: the nuisance arrays, for the harness alone
    test_frames = ds.split_frames("test")[test.segment_frames(ctx.eval_length).numpy()]
    probe_frames = ds.split_frames("train")[train.segment_frames(ctx.eval_length).numpy()]
    probe_frames = probe_frames[probe_idx.numpy()]
    assert test_obs.states is not None and probe_obs.states is not None  # from the file
    # the scores are on the task's probe targets (the states themselves on the standard task)
    test_states = task.targets(test_obs.states.numpy())
    probe_states = task.targets(probe_obs.states.numpy())
    if not cls.needs_states:  # the harness enforces: estimators see images and controls only
        if not cls.needs_train_states:  # a supervised readout keeps the train split's states
            train = train.without_states()
        elif task.circular:  # ... as the probe targets it is scored on
            train = _with_targets(train, task)
        val = val.without_states()
        test_obs, probe_obs = test_obs.without_states(), probe_obs.without_states()

    _seed_all(spec.seed)
    mem = _PeakRSS()
    try:
        take_waited_s()
        t0 = time.perf_counter()
        ckpt = ctx.checkpoints.get(spec.method)
        if ckpt:
            est.load_checkpoint(Path(ckpt), device=ctx.device)
        else:
            est.cache_dir = Path(ctx.model_cache) if ctx.model_cache else None
            est.fit(train, val, seed=spec.seed, device=ctx.device)
        _sync(ctx.device)
        # the run's own seconds (not those it waited for another run's shared model), plus the
        # training seconds of the shared models it loaded
        fit_s = time.perf_counter() - t0 - take_waited_s() + est.reused_fit_s
        probe_out = est.filter(probe_obs, seed=spec.seed + 1)
        _check_output(probe_out, probe_obs, "filter on train segments")
        _sync(ctx.device)
        t0 = time.perf_counter()
        test_out = est.filter(test_obs, seed=spec.seed + 2)
        _sync(ctx.device)
        filter_s = time.perf_counter() - t0
        _check_output(test_out, test_obs, "filter on test segments")
    finally:
        peak_mb = mem.stop()
    n_pixels = int(np.prod(test_obs.images.shape[2:]))
    severity = float(ds.attrs.get("collect_config", {}).get("severity", 0.0))
    metrics, probe = score(
        probe_out,
        probe_states,
        test_out,
        test_states,
        burn_in=ctx.burn_in,
        n_pixels=n_pixels,
        names=task.target_names,
        step_groups=step_groups(task.nuisance, ds.nuisance, test_frames, severity),
        observed=None if test_obs.observed is None else test_obs.observed.numpy(),
    )
    if "distractors" in ds.nuisance:
        metrics["r2_distractor"] = distractor_r2(
            probe_out,
            distractor_targets(ds.nuisance, probe_frames),
            test_out,
            distractor_targets(ds.nuisance, test_frames),
            burn_in=ctx.burn_in,
        )
    traj.update(trajectory_for_plot(test_out, test_states, probe))
    bad = [k for k in ("r2_x", "nrmse") if not math.isfinite(metrics[k])]
    if bad:
        raise RuntimeError(f"non-finite metric(s) {', '.join(bad)}")
    out: dict[str, Any] = dict(metrics)
    out.update(
        {
            "fit_s": fit_s,
            # the part of fit_s another run of the compare spent (a shared model it loaded)
            "fit_reused_s": est.reused_fit_s,
            # per trajectory-step: the test segments are filtered as one batch
            "filter_ms_per_step": 1000.0 * filter_s / (test_obs.n_traj * test_obs.n_steps),
            "peak_mem_mb": peak_mb,
            "particles": math.nan if test_out.particles is None else test_out.particles.shape[2],
            "ess_mean": math.nan if test_out.ess is None else float(test_out.ess.float().mean()),
        }
    )
    if test_out.predict is None:
        out["vpt_reason"] = "no learned dynamics (the method has no predict)"
    ab = est.dynamics_matrices()
    if ab is not None:
        from latentbench.physics import controllability_rank, spectral_radius

        a, b = (np.asarray(m, dtype=np.float64) for m in ab)
        out["spectral_radius"] = spectral_radius(a)
        out["ctrb_rank"] = controllability_rank(a, b)
        if task.physics_reason:
            from latentbench.results import EXTRA_COLUMNS

            phys = [c for c in EXTRA_COLUMNS if c.startswith("phys_") and c != "phys_reason"]
            out.update({c: math.nan for c in phys} | {"phys_reason": task.physics_reason})
        else:
            out.update(_physics(a, b, probe))
    if ctx.control_episodes > 0 and task.control_reason:
        from latentbench.control import CTRL_COLUMNS

        out.update({c: math.nan for c in CTRL_COLUMNS} | {"ctrl_reason": task.control_reason})
    elif ctx.control_episodes > 0:  # after scoring, with its probe; not part of filter timing
        from latentbench.control import control_columns

        record = None if keep is None else keep.get("record")
        out.update(
            control_columns(
                est,
                probe,
                dict(ds.attrs),
                episodes=ctx.control_episodes,
                seed=spec.seed + 3,
                record=record,
            )
        )
    if keep is not None:
        keep.update(estimator=est, probe=probe)
    out.update(est.extra_columns())
    return out


def _with_targets(split: Any, task: Any) -> Any:
    """`split` (SplitData with states) with its states replaced by the task's probe targets."""
    return split.with_states(torch.from_numpy(task.targets(split.states.numpy())))


def _physics(a: np.ndarray, b: np.ndarray, probe: Any) -> dict[str, float]:
    """The physics-recovery columns: (A, B) read through the probe against the true ones."""
    from latentbench.physics import physics_columns

    return physics_columns(a, b, probe.linear)


def store_run(row: dict[str, Any], traj: dict[str, Any], out_dir: str | Path) -> None:
    """Write a finished run: runs/<run_id>.traj.npz (if any), then runs/<run_id>.json.

    The JSON file is written last, so its presence means the run is complete.
    """
    runs = Path(out_dir) / "runs"
    if traj:
        with atomic_path(runs / f"{row['run_id']}.traj.npz") as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **traj)
    path = runs / f"{row['run_id']}.json"
    atomic_write_text(path, json.dumps(_jsonable(row), sort_keys=True, indent=1) + "\n")


def _jsonable(row: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in row.items():
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, float) and not math.isfinite(v):
            v = None
        out[k] = v
    return out


def load_run(path: Path) -> dict[str, Any] | None:
    """A stored run row, or None if the file is unreadable (then the run is redone)."""
    try:
        row = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return {k: (math.nan if v is None else v) for k, v in row.items()}


def spec_dict(spec: RunSpec) -> dict[str, Any]:
    """A RunSpec as plain JSON data (for the experiment manifest)."""
    return asdict(spec)
