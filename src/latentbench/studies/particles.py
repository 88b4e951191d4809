"""The particle sweep (`latentbench particles`): what CNFPF's learned proposal buys over the
bootstrap proposal on the very same model.

One trained CNFPF checkpoint is filtered with its learned proposal (``flow``) and with the
transition prior of the same model (``bootstrap``, the bootstrap filter) at several particle counts
M, each with several filter seeds. Per (proposal, M, filter seed) it records the probe R^2 of each
state dimension, coverage90, bits/dim, the mean ESS / M, ms per trajectory-step and the
log-evidence estimate of every test segment. The probe of each (proposal, M) is fitted once, on
train segments filtered with the first seed, as `compare` fits it, and scores every seed's test
output.

The summary gives, per (proposal, M), the means over filter seeds and the variance across filter
seeds of the log-evidence estimate (per test segment, then averaged over segments): the standard
measure of a proposal's quality, since the estimate of Z is unbiased for every valid proposal and
a better proposal only makes it less variable. Every filter sees the same dequantized images
(`DEQUANT_SEED`), so the seeds differ only in the filter's own draws.

Files in the output folder: ``runs.csv`` (one row per proposal, M, seed), ``log_evidence.csv``
(one row per segment of each run), ``summary.csv``, ``summary.md`` (with the issue's targets),
``particles.png`` and ``sweep.json`` (inputs and settings). Each is written atomically, the
tables after every run, so an interrupted sweep keeps what it finished.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from latentbench.errors import LatentbenchError, UsageError
from latentbench.io import atomic_path, atomic_write_text
from latentbench.metrics import STATE_NAMES

__all__ = ["PROPOSALS", "SweepSettings", "run_sweep", "summarize", "write_summary_md"]

#: the proposals compared on one model: CNFPF's learned one, the bootstrap filter, and (where the
#: NFPF model has one) NFPF's hand-made codes proposal, a reference
PROPOSALS: tuple[str, ...] = ("flow", "bootstrap", "codes")
_PROPOSAL_NAMES = {
    "flow": "CNFPF (learned proposal)",
    "bootstrap": "bootstrap (same model)",
    "codes": "NFPF codes proposal (same model)",
}
#: the filter seed of the train segments that fit each probe (the test seeds are 0, 1, ...)
PROBE_SEED = 1_000_000
R2_COLUMNS = tuple(f"r2_{name}" for name in STATE_NAMES)
#: the seed of the dequantization noise, one for every filter: otherwise the log-evidence would
#: vary across seeds with the dequantized images themselves, not only with the filter's draws
#: (quick, NFPF's codes proposal at 100 particles: 4.2e4 nats^2 per 50-frame segment with the
#: dequantization drawn per seed, 1.4e4 with it fixed)
DEQUANT_SEED = 7_000_001


@dataclass(frozen=True)
class SweepSettings:
    """What the sweep filters and how.

    Attributes:
        counts: particle counts M. filter_seeds: filter seeds per (proposal, M).
        eval_length, burn_in, probe_segments: as `compare` (the preset's).
        test_segments: the first this many test segments (0: all).
        device: torch device. threads: torch threads (0: torch's default).
    """

    counts: tuple[int, ...] = (10, 30, 100, 300, 1000)
    filter_seeds: int = 5
    eval_length: int = 100
    burn_in: int = 5
    probe_segments: int = 60
    test_segments: int = 0
    device: str = "cpu"
    threads: int = 0

    def validate(self) -> None:
        """Raise UsageError naming the first impossible setting."""
        if not self.counts or min(self.counts) < 1:
            raise UsageError(f"--counts must be positive particle counts, got {self.counts}")
        if self.filter_seeds < 2:
            raise UsageError(
                f"--filter-seeds must be at least 2 (a variance across seeds), got "
                f"{self.filter_seeds}"
            )
        if self.test_segments < 0:
            raise UsageError(f"--segments must be 0 (all) or positive, got {self.test_segments}")


def _filter_timed(est: Any, obs: Any, seed: int) -> tuple[Any, float]:
    """(filter output, seconds) of one filter run; the dequantization noise is the same for
    every seed (`DEQUANT_SEED`)."""
    t0 = time.perf_counter()
    out = est.filter(obs, seed=seed, dequant_seed=DEQUANT_SEED)
    if est.device.type == "cuda":
        import torch

        torch.cuda.synchronize()
    return out, time.perf_counter() - t0


def _segments(data: Path, settings: SweepSettings) -> tuple[Any, Any]:
    """(test segments, probe segments) as `compare` cuts them, with their states."""
    import torch

    from latentbench.data import load_dataset
    from latentbench.runner import probe_subset

    ds = load_dataset(data)
    test = ds.split("test").segments(settings.eval_length)
    if settings.test_segments:
        test = test.subset(torch.arange(min(settings.test_segments, test.n_traj)))
    probe = probe_subset(
        ds.split("train").segments(settings.eval_length), settings.probe_segments, 0
    )
    return test, probe


def sweep_cell(
    checkpoint: Path, data: Path, settings: SweepSettings, proposal: str, m: int
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """One (proposal, M): the probe fitted once, then every filter seed on the test segments.

    A top-level function of picklable arguments, so local processes can run cells side by
    side. Returns (runs rows, log-evidence rows).
    """
    from latentbench.methods.cnfpf.estimator import CNFPFEstimator
    from latentbench.scoring import score
    from latentbench.torch_settings import isolated

    test, probe = _segments(data, settings)
    assert test.states is not None and probe.states is not None
    test_states, probe_states = test.states.numpy(), probe.states.numpy()
    test_obs, probe_obs = test.without_states(), probe.without_states()
    n_pixels = int(np.prod(test_obs.images.shape[2:]))
    rows: list[dict[str, Any]] = []
    evidence: list[dict[str, Any]] = []
    with isolated(settings.threads):
        est = CNFPFEstimator(particles=m, filter_proposal=proposal)
        est.load_checkpoint(checkpoint, device=settings.device)
        try:
            probe_out, _ = _filter_timed(est, probe_obs, PROBE_SEED)
            probe_error = ""
        except LatentbenchError as exc:  # no probe: every seed of this cell is an error row
            probe_error = "probe segments: " + str(exc).splitlines()[0]
        for seed in range(settings.filter_seeds):
            row: dict[str, Any] = {"proposal": proposal, "particles": m, "seed": seed}
            if probe_error:
                row.update(status="error", reason=probe_error)
                rows.append(row)
                continue
            try:
                test_out, secs = _filter_timed(est, test_obs, seed)
                metrics, _ = score(
                    probe_out, probe_states, test_out, test_states,
                    burn_in=settings.burn_in, n_pixels=n_pixels,
                )  # fmt: skip
            except LatentbenchError as exc:  # e.g. zero weight everywhere
                row.update(status="error", reason=str(exc).splitlines()[0])
            else:
                assert test_out.ess is not None and test_out.log_evidence is not None
                row.update(status="ok", reason="")
                row.update({k: metrics[k] for k in (*R2_COLUMNS, "coverage90", "bpd")})
                row["ess_over_m"] = float(test_out.ess.float().mean()) / m
                row["ms_per_step"] = 1000.0 * secs / (test_obs.n_traj * test_obs.n_steps)
                for i, value in enumerate(test_out.log_evidence.tolist()):
                    evidence.append({**row, "segment": i, "log_evidence": value})
            rows.append(row)
    return rows, evidence


def run_sweep(
    checkpoint: Path,
    data: Path,
    out: Path,
    settings: SweepSettings,
    *,
    jobs: int = 1,
    progress: bool = True,
) -> pd.DataFrame:
    """Run the sweep and write its files into `out`; returns the summary table.

    Arguments:
        checkpoint: a CNFPF checkpoint (`latentbench train cnfpf`) trained on `data`.
        data: the dataset file. out: the output folder. settings: counts, seeds, evaluation.
        jobs: (proposal, M) cells run side by side in this many local processes (each with
            `settings.threads` torch threads); the tables are written as cells finish.
    """
    from latentbench.checkpoint import load_checkpoint
    from latentbench.data import load_dataset
    from latentbench.progress import Bar
    from latentbench.runner import git_info

    settings.validate()
    if jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {jobs}")
    ckpt = load_checkpoint(checkpoint, kind="cnfpf")
    ds = load_dataset(data)
    if ckpt.dataset_checksum and ckpt.dataset_checksum != ds.checksum:
        raise UsageError(f"{checkpoint}: the CNFPF checkpoint was trained on another dataset")
    test, probe = _segments(data, settings)
    linear = ckpt.config["method"]["transition"] == "linear"
    has_codes = ckpt.config["nfpf"].get("recipe") == "staged" and linear
    proposals = [p for p in PROPOSALS if p != "codes" or has_codes]
    commit, dirty = git_info()
    info = {
        "checkpoint": str(checkpoint),
        "dataset": str(data),
        "dataset_checksum": ds.checksum,
        "git_commit": commit,
        "git_dirty": dirty,
        "settings": asdict(settings),
        "jobs": jobs,
        "proposals": proposals,
        "test_segments": test.n_traj,
        "probe_segments": probe.n_traj,
        "steps_per_segment": test.n_steps,
    }
    atomic_write_text(out / "sweep.json", json.dumps(info, indent=2) + "\n")
    # the largest counts first, so that side-by-side cells finish together
    cells = sorted(((p, m) for p in proposals for m in settings.counts), key=lambda c: -c[1])
    done: dict[tuple[str, int], tuple[list[dict[str, Any]], list[dict[str, Any]]]] = {}

    def finished(cell: tuple[str, int], got: Any) -> None:
        done[cell] = got
        order = [c for p in proposals for c in ((p, m) for m in settings.counts) if c in done]
        _write_tables(
            out,
            [r for c in order for r in done[c][0]],
            [e for c in order for e in done[c][1]],
        )

    with Bar("particles", len(cells), enabled=progress) as bar:
        if jobs == 1:
            for cell in cells:
                bar.update(info=f"{cell[0]} M={cell[1]}")
                finished(cell, sweep_cell(checkpoint, data, settings, *cell))
                bar.advance()
        else:
            from concurrent.futures import FIRST_COMPLETED, wait

            from joblib.externals.loky import get_reusable_executor

            ex = get_reusable_executor(max_workers=jobs, timeout=60)
            futures = {ex.submit(sweep_cell, checkpoint, data, settings, *c): c for c in cells}
            while futures:
                ready, _ = wait(list(futures), return_when=FIRST_COMPLETED)
                for fut in ready:
                    cell = futures.pop(fut)
                    finished(cell, fut.result())
                    bar.advance(info=f"{cell[0]} M={cell[1]} done")
    return report_sweep(out)


def report_sweep(out: Path) -> pd.DataFrame:
    """Rebuild summary.csv, summary.md and particles.png from a sweep folder's runs.csv,
    log_evidence.csv and sweep.json; returns the summary."""
    runs = pd.read_csv(out / "runs.csv", keep_default_na=False, na_values=[""])
    evidence = pd.read_csv(out / "log_evidence.csv")
    info = json.loads((out / "sweep.json").read_text())
    summary = summarize(runs, evidence)
    atomic_write_text(out / "summary.csv", summary.to_csv(index=False))
    atomic_write_text(out / "summary.md", write_summary_md(summary, info))
    plot_sweep(summary, out / "particles.png")
    return summary


def _write_tables(out: Path, rows: list[dict[str, Any]], evidence: list[dict[str, Any]]) -> None:
    """runs.csv and log_evidence.csv, atomically."""
    atomic_write_text(out / "runs.csv", pd.DataFrame(rows).to_csv(index=False))
    cols = ["proposal", "particles", "seed", "segment", "log_evidence"]
    table = pd.DataFrame(evidence, columns=cols) if evidence else pd.DataFrame(columns=cols)
    atomic_write_text(out / "log_evidence.csv", table[cols].to_csv(index=False))


def summarize(runs: pd.DataFrame, evidence: pd.DataFrame) -> pd.DataFrame:
    """Per (proposal, particles): means (and stds) over the ok filter seeds, and the
    log-evidence variance across seeds (per segment, mean over segments).

    Arguments:
        runs: runs.csv's rows. evidence: log_evidence.csv's rows.

    Returns:
        one row per (proposal, particles) with `n_seeds`, `<metric>_mean`, `<metric>_std`,
        `log_evidence_var` (nats^2) and `log_evidence_var_median`.
    """
    ok = runs[runs["status"] == "ok"]
    metrics = [*R2_COLUMNS, "coverage90", "bpd", "ess_over_m", "ms_per_step"]
    out = []
    for (proposal, m), g in ok.groupby(["proposal", "particles"], sort=False):
        rec: dict[str, Any] = {"proposal": proposal, "particles": int(m), "n_seeds": len(g)}
        for col in metrics:
            vals = pd.to_numeric(g[col], errors="coerce")
            rec[f"{col}_mean"] = float(vals.mean())
            rec[f"{col}_std"] = float(vals.std(ddof=1)) if len(g) > 1 else math.nan
        ev = evidence[(evidence["proposal"] == proposal) & (evidence["particles"] == m)]
        var = ev.groupby("segment")["log_evidence"].var(ddof=1) if len(g) > 1 else pd.Series([])
        rec["log_evidence_var"] = float(var.mean()) if len(var) else math.nan
        rec["log_evidence_var_median"] = float(var.median()) if len(var) else math.nan
        out.append(rec)
    return pd.DataFrame(out)


def _value(summary: pd.DataFrame, proposal: str, m: int, col: str) -> float:
    sel = summary[(summary["proposal"] == proposal) & (summary["particles"] == m)]
    return float(sel[col].iloc[0]) if len(sel) else math.nan


def targets(summary: pd.DataFrame) -> list[tuple[str, str, bool | None]]:
    """The issue's targets on a summary: (target, measured, met; None when not measured).

    1. At 30 particles the learned proposal reaches, on every dimension within 0.02, the R^2
       the bootstrap filter has at 300 particles; or
    2. its log-evidence variance is at least 4x lower than the bootstrap's at 30 and at 100.
    3. Its cost per step at 100 particles is at most 2x the bootstrap's.
    """
    out: list[tuple[str, str, bool | None]] = []
    gaps = [
        _value(summary, "flow", 30, f"{c}_mean") - _value(summary, "bootstrap", 300, f"{c}_mean")
        for c in R2_COLUMNS
    ]
    met = None if any(math.isnan(g) for g in gaps) else all(g >= -0.02 for g in gaps)
    text = ", ".join(f"{n} {g:+.3f}" for n, g in zip(STATE_NAMES, gaps, strict=True))
    out.append(("R^2 of CNFPF at 30 minus bootstrap at 300, each >= -0.02", text, met))
    var, med = "log_evidence_var", "log_evidence_var_median"
    ratios = [
        _value(summary, "bootstrap", m, var) / _value(summary, "flow", m, var) for m in (30, 100)
    ]
    medians = [
        _value(summary, "bootstrap", m, med) / _value(summary, "flow", m, med) for m in (30, 100)
    ]
    met = None if any(math.isnan(r) for r in ratios) else all(r >= 4.0 for r in ratios)
    text = ", ".join(
        f"M={m} {r:.3g}x (medians {q:.3g}x)"
        for m, r, q in zip((30, 100), ratios, medians, strict=True)
    )
    out.append(("log-evidence variance, bootstrap / CNFPF, >= 4x at 30 and 100", text, met))
    cost = _value(summary, "flow", 100, "ms_per_step_mean") / _value(
        summary, "bootstrap", 100, "ms_per_step_mean"
    )
    met = None if math.isnan(cost) else cost <= 2.0
    out.append(("ms/step at 100, CNFPF / bootstrap, <= 2x", f"{cost:.2f}x", met))
    return out


def write_summary_md(summary: pd.DataFrame, info: dict[str, Any]) -> str:
    """The summary as a markdown table with the targets below it."""
    head = (
        "| proposal | M | seeds | R2 x | R2 x_dot | R2 theta | R2 theta_dot | ESS/M | "
        "var log Z: mean | median | coverage90 | bits/dim | ms/step |"
    )
    lines = [
        f"# Particle sweep: {info['checkpoint']} on {info['dataset']}",
        "",
        f"{info['test_segments']} test segments of {info['steps_per_segment']} steps, "
        f"{info['settings']['filter_seeds']} filter seeds per row, probe fitted on "
        f"{info['probe_segments']} train segments; commit {info['git_commit']}"
        f"{' (dirty)' if info['git_dirty'] else ''}. Means over the seeds; var log Z is the "
        "variance across seeds of each segment's log-evidence estimate, averaged over segments "
        "(nats^2), every filter seeing the same dequantized images; its median over segments is "
        "the typical segment's, the mean is dominated by the segments a filter loses.",
        "",
        head,
        "|" + "---|" * 13,
    ]
    for _, r in summary.iterrows():
        cells = [
            _PROPOSAL_NAMES.get(str(r["proposal"]), str(r["proposal"])),
            str(int(r["particles"])),
            str(int(r["n_seeds"])),
            *(f"{r[f'{c}_mean']:.3f}" for c in R2_COLUMNS),
            f"{r['ess_over_m_mean']:.3f}",
            f"{r['log_evidence_var']:.4g}",
            f"{r['log_evidence_var_median']:.4g}",
            f"{r['coverage90_mean']:.3f}",
            f"{r['bpd_mean']:.4f}",
            f"{r['ms_per_step_mean']:.2f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "| target | measured | met |", "|---|---|---|"]
    for name, measured, met in targets(summary):
        verdict = "n/a" if met is None else ("yes" if met else "no")
        lines.append(f"| {name} | {measured} | {verdict} |")
    return "\n".join(lines) + "\n"


def plot_sweep(summary: pd.DataFrame, path: Path) -> None:
    """Eight panels against the particle count (log axis), one line per proposal, +-1 std
    across seeds: R^2 of each dimension, ESS / M, log-evidence variance, coverage90, ms/step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        *((f"{c}_mean", f"R2 {n}", False) for c, n in zip(R2_COLUMNS, STATE_NAMES, strict=True)),
        ("ess_over_m_mean", "ESS / M", False),
        ("log_evidence_var", "var of log Z across seeds [nats^2]", True),
        ("coverage90_mean", "coverage90", False),
        ("ms_per_step_mean", "ms / step", True),
    ]
    fig, axes = plt.subplots(2, 4, figsize=(14, 6.5))
    for ax, (col, title, log_y) in zip(np.ravel(axes), panels, strict=True):
        for proposal, color in zip(PROPOSALS, ("tab:red", "tab:blue", "tab:gray"), strict=True):
            g = summary[summary["proposal"] == proposal].sort_values("particles")
            if not len(g):
                continue
            y = g[col].to_numpy(float)
            std_col = col.replace("_mean", "_std")
            if col.endswith("_mean") and std_col in g:
                err = np.nan_to_num(g[std_col].to_numpy(float))
                ax.fill_between(g["particles"], y - err, y + err, color=color, alpha=0.15, lw=0)
            ax.plot(g["particles"], y, "o-", color=color, label=_PROPOSAL_NAMES[proposal])
        ax.set_xscale("log")
        if log_y:
            ax.set_yscale("log")
        if col == "coverage90_mean":
            ax.axhline(0.9, color="gray", lw=0.8, ls="--")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("particles M")
    np.ravel(axes)[0].legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
