"""Figures of a compare: probed trajectories against the truth, and headline bars by method."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from latentbench.io import atomic_path

__all__ = [
    "plot_trajectory",
    "plot_bars",
    "plot_brackets",
    "plot_reliability",
    "plot_nonlinear_probe",
    "plot_study_grid",
    "write_plots",
    "BRACKETS",
]

_DIM_LABELS = ("x [m]", "x_dot [m/s]", "theta [rad]", "theta_dot [rad/s]")
#: the probe targets of a task whose pole rotates (`latentbench.circular`)
_CIRCULAR_LABELS = ("x [m]", "x_dot [m/s]", "cos theta", "sin theta", "theta_dot [rad/s]")
_DT = 0.02


def _savefig(fig: object, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)  # type: ignore[attr-defined]


def plot_trajectory(traj: dict[str, np.ndarray], title: str, path: Path) -> None:
    """One panel per probe target: the probed filtered state (mean, +-2 std band if any) and
    the true state.

    Arguments:
        traj: true (T, S), mean (T, S) and optionally std (T, S); S = 4 (the state) or 5 (the
            circular targets).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    true, mean = traj["true"], traj["mean"]
    t = np.arange(len(true)) * _DT
    labels = _CIRCULAR_LABELS if true.shape[1] == len(_CIRCULAR_LABELS) else _DIM_LABELS
    fig, axes = plt.subplots(len(labels), 1, figsize=(7, 2 * len(labels)), sharex=True)
    for d, ax in enumerate(axes):
        ax.plot(t, true[:, d], color="black", lw=1.5, label="true state")
        ax.plot(t, mean[:, d], color="tab:blue", lw=1.2, label="filtered (probed)")
        if "std" in traj:
            s = traj["std"][:, d]
            ax.fill_between(
                t,
                mean[:, d] - 2 * s,
                mean[:, d] + 2 * s,
                color="tab:blue",
                alpha=0.2,
                lw=0,
                label="+-2 std",
            )
        ax.set_ylabel(labels[d])
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("time [s] (one test trajectory)")
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)


def plot_bars(summary: pd.DataFrame, path: Path) -> None:
    """Bar chart of headline metrics by method label (mean with std error bars)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("r2_x", "R2 x"),
        ("r2_theta", "R2 theta"),
        ("r2_cos_theta", "R2 cos theta"),
        ("r2_sin_theta", "R2 sin theta"),
        ("r2_x_dot", "R2 x_dot"),
        ("r2_theta_dot", "R2 theta_dot"),
        ("nrmse", "nRMSE"),
        ("bpd", "bits/dim"),
        ("pred_rmse_k10", "10-step pred nRMSE"),
        ("filter_ms_per_step", "ms / step"),
    ]
    panels = [p for p in panels if f"{p[0]}_mean" in summary.columns]
    if "r2_cos_theta_mean" in summary.columns:  # the pole rotates: no raw-angle panel
        panels = [p for p in panels if p[0] != "r2_theta"]
    labels = summary["method_label"].astype(str).tolist()
    fig, axes = plt.subplots(2, math.ceil(len(panels) / 2), figsize=(3.2 * len(panels) / 2, 6.5))
    for ax, (col, title) in zip(np.ravel(axes), panels, strict=False):
        mean = pd.to_numeric(summary[f"{col}_mean"], errors="coerce").to_numpy(float)
        std = pd.to_numeric(summary[f"{col}_std"], errors="coerce").to_numpy(float)
        x = np.arange(len(labels))
        ax.bar(x, np.nan_to_num(mean), yerr=np.nan_to_num(std), color="tab:blue", capsize=3)
        for i, m in enumerate(mean):
            if math.isnan(m):
                ax.text(i, 0, "n/a", ha="center", va="bottom", fontsize=8)
        ax.set_xticks(x, labels, rotation=45, ha="right", fontsize=7)
        ax.set_title(title, fontsize=9)
    for ax in np.ravel(axes)[len(panels) :]:
        ax.axis("off")
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)


#: the reference rows that bracket every learned method: (label, role, colour)
BRACKETS = (
    ("pca", "floor (pca)", "tab:gray"),
    ("lgssm", "classical (lgssm)", "tab:orange"),
    ("readout", "ceiling (readout, supervised)", "tab:green"),
    ("ekf", "oracle (ekf, on the true state)", "black"),
)
_R2_PANELS = (("r2_x", "x"), ("r2_x_dot", "x_dot"), ("r2_theta", "theta"), ("r2_theta_dot",
    "theta_dot"))  # fmt: skip
_R2_CIRCULAR = (("r2_x", "x"), ("r2_x_dot", "x_dot"), ("r2_cos_theta", "cos theta"),
    ("r2_sin_theta", "sin theta"), ("r2_theta_dot", "theta_dot"))  # fmt: skip
_R2_LEFT = -0.5  # R^2 below this is drawn at the edge, with its value


def plot_brackets(summary: pd.DataFrame, path: Path) -> bool:
    """One panel per state dimension: each method's test R^2 (mean, std across seeds as a bar)
    against the floor, classical, ceiling and oracle rows (`BRACKETS`, vertical lines).

    Returns False (and writes nothing) when no bracketing row is in the summary.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = summary["method_label"].astype(str).tolist()
    refs = [b for b in BRACKETS if b[0] in labels]
    if not refs:
        return False
    rows = summary[~summary["method_label"].isin([b[0] for b in BRACKETS])]
    y = np.arange(len(rows))[::-1]
    panels = _R2_CIRCULAR if "r2_cos_theta_mean" in summary.columns else _R2_PANELS
    width = 13 * len(panels) / 4
    fig, axes = plt.subplots(1, len(panels), figsize=(width, 0.45 * len(rows) + 2.2), sharey=True)
    for ax, (col, title) in zip(axes, panels, strict=True):
        for label, role, colour in refs:
            ref = summary.loc[summary["method_label"] == label, f"{col}_mean"].astype(float)
            v = float(ref.iloc[0])
            ax.axvline(max(v, _R2_LEFT), color=colour, lw=1 if label == "ekf" else 2,
                       ls=":" if label == "ekf" else "--", label=role)  # fmt: skip
            if v < _R2_LEFT:
                ax.text(_R2_LEFT + 0.02, len(rows) - 0.45, f"{v:.2f}", color=colour, fontsize=7)
        mean = rows[f"{col}_mean"].astype(float).to_numpy()
        std = np.nan_to_num(rows[f"{col}_std"].astype(float).to_numpy())
        shown = np.maximum(mean, _R2_LEFT)
        ax.errorbar(shown, y, xerr=std, fmt="o", color="tab:blue", capsize=3)
        for yi, m, s in zip(y, mean, shown, strict=True):
            text = f"{m:.2f}" if m >= _R2_LEFT else f"< {_R2_LEFT} ({m:.2f})"
            ax.annotate(text, (s, yi), xytext=(4, 5), textcoords="offset points", fontsize=7)
        ax.set_xlim(_R2_LEFT - 0.05, 1.08)
        ax.set_title(f"R2 {title}")
        ax.grid(axis="x", alpha=0.3)
        ax.set_xlabel("test R2 (1 = exact)")
    axes[0].set_yticks(y, rows["method_label"].astype(str).tolist())
    axes[0].set_ylim(-0.7, len(rows) - 0.3)
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=len(refs), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    _savefig(fig, path)
    plt.close(fig)
    return True


def plot_reliability(summary: pd.DataFrame, path: Path) -> bool:
    """Observed against nominal coverage of the central interval, one line per method label
    with a posterior (mean over seeds, the seeds' std as a band); False (nothing written) when
    no label has the reliability columns."""
    levels = np.arange(10, 100, 10)
    cols = [f"rel{p}_mean" for p in levels]
    if not set(cols) <= set(summary.columns):
        return False
    rows = summary.dropna(subset=cols)
    if rows.empty:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nominal = levels / 100
    fig, ax = plt.subplots(figsize=(5.2, 4.6))
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="calibrated")
    for _, r in rows.iterrows():
        mean = r[cols].to_numpy(dtype=float)
        (line,) = ax.plot(nominal, mean, marker="o", ms=3, label=str(r["method_label"]))
        std = np.array([r.get(f"rel{p}_std", math.nan) for p in levels], dtype=float)
        if np.isfinite(std).all():
            ax.fill_between(nominal, mean - std, mean + std, color=line.get_color(), alpha=0.15)
    ax.set_xlabel("nominal coverage of the central interval")
    ax.set_ylabel("observed coverage (test, all targets)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title("reliability of the probed posterior")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)
    return True


def plot_nonlinear_probe(summary: pd.DataFrame, path: Path) -> bool:
    """One panel per probe target: each method's test R^2 through the affine probe (bar) and
    through the nonlinear one (`r2nl_*`, a marker); False (nothing written) without them.
    R^2 below `_R2_LEFT` is drawn at the edge."""
    every: tuple[tuple[str, str], ...] = (
        _R2_CIRCULAR if "r2_cos_theta_mean" in summary.columns else _R2_PANELS
    )
    panels = tuple(p for p in every if f"r2nl_{p[0][3:]}_mean" in summary.columns)
    if not panels or summary.empty:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = summary["method_label"].astype(str).tolist()
    y = np.arange(len(labels))
    fig, axes = plt.subplots(1, len(panels), figsize=(2.6 * len(panels), 0.4 * len(labels) + 1.6))
    for ax, (col, title) in zip(np.atleast_1d(axes), panels, strict=True):
        affine = pd.to_numeric(summary[f"{col}_mean"], errors="coerce").to_numpy(float)
        curved = pd.to_numeric(summary[f"r2nl_{col[3:]}_mean"], errors="coerce").to_numpy(float)
        ax.barh(y, np.clip(affine, _R2_LEFT, 1) - _R2_LEFT, left=_R2_LEFT, color="tab:blue",
                alpha=0.6, label="affine probe")  # fmt: skip
        ax.plot(np.clip(curved, _R2_LEFT, 1), y, "k|", ms=12, mew=2, label="nonlinear probe")
        ax.set_xlim(_R2_LEFT, 1.02)
        ax.set_title(title, fontsize=9)
        ax.set_yticks(y, labels if ax is np.atleast_1d(axes)[0] else [], fontsize=7)
    handles, names = np.atleast_1d(axes)[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.suptitle("test R^2: affine against nonlinear probe", fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    _savefig(fig, path)
    plt.close(fig)
    return True


#: a study grid's panels: (column of the runs, title); the angle is theta's R^2, or on a task
#: scored on the circle the mean of cos theta's and sin theta's
STUDY_PANELS = (
    ("r2_angle", "R^2 angle (swing-up: mean of cos, sin)"),
    ("r2_theta_dot", "R^2 theta_dot"),
    ("coverage90", "coverage90 (nominal 0.9)"),
)


def study_cells(runs: pd.DataFrame, column: str = "task") -> dict[str, pd.DataFrame]:
    """A study grid's numbers: per `STUDY_PANELS` column, a (method label x dataset) frame of
    the mean over a dataset's ok runs (NaN where a method has none or no such number).

    Arguments:
        runs: the study's rows (`latentbench.studies.suite`): the runs.csv schema and `column`.
        column: the study's column ("task", "variant"), in the order of first appearance.
    """
    ok = runs[runs["status"] == "ok"].copy()
    angle = pd.to_numeric(ok["r2_theta"], errors="coerce")
    if {"r2_cos_theta", "r2_sin_theta"} <= set(ok.columns):
        circle = ok[["r2_cos_theta", "r2_sin_theta"]].apply(pd.to_numeric, errors="coerce")
        angle = angle.fillna(circle.mean(axis=1, skipna=False))
    ok["r2_angle"] = angle
    names = list(dict.fromkeys(runs[column]))
    labels = sorted(dict.fromkeys(runs["method_label"].astype(str)))
    out = {}
    for col, _ in STUDY_PANELS:
        values = pd.to_numeric(ok[col], errors="coerce")
        table = values.groupby([ok["method_label"].astype(str), ok[column]]).mean().unstack()
        out[col] = table.reindex(index=labels, columns=names)
    return out


def plot_study_grid(runs: pd.DataFrame, path: Path, column: str = "task") -> None:
    """A study's first figure: one panel per `STUDY_PANELS` entry, rows method labels, columns
    the study's datasets (`column`), each cell coloured by its value (R^2 on 0..1, coverage by
    its distance from 0.9) with the number printed; an empty cell is a method without that
    number."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = study_cells(runs, column)
    first = cells[STUDY_PANELS[0][0]]
    n_rows, n_cols = first.shape
    fig, axes = plt.subplots(
        1, len(STUDY_PANELS), figsize=(1.2 * n_cols * len(STUDY_PANELS) + 2.4, 0.42 * n_rows + 1.6)
    )
    for k, (ax, (col, title)) in enumerate(zip(axes, STUDY_PANELS, strict=True)):
        values = cells[col].to_numpy(float)
        shown = 1 - np.abs(values - 0.9) / 0.9 if col == "coverage90" else values
        ax.imshow(np.clip(shown, 0, 1), cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
        for i in range(n_rows):
            for j in range(n_cols):
                if np.isfinite(values[i, j]):
                    ax.text(j, i, f"{values[i, j]:.2f}", ha="center", va="center", fontsize=7)
        ax.set_xticks(range(n_cols), list(first.columns), rotation=30, ha="right", fontsize=7)
        ax.set_yticks(range(n_rows), list(first.index) if k == 0 else [], fontsize=7)
        ax.set_title(title, fontsize=9)
    fig.suptitle(f"every {column}, every method: test split, mean over seeds", fontsize=10)
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)


def plot_by_noise(summary: pd.DataFrame, path: Path) -> bool:
    """The noise task: each method's test R^2 of theta and theta_dot, and its coverage90,
    against the noise level (the four bins of `tasks.nuisance.step_groups`), one line per
    method label; False (nothing written) on a dataset without noise levels."""
    from latentbench.tasks.nuisance import NOISE_BINS

    bins = [f"noise{k}" for k in range(1, NOISE_BINS + 1)]
    panels = [("r2_theta_{}", "R^2 theta"), ("r2_theta_dot_{}", "R^2 theta_dot"),
              ("cov90_{}", "coverage90 (nominal 0.9)")]  # fmt: skip
    if f"r2_theta_{bins[0]}_mean" not in summary.columns:
        return False
    rows = summary.dropna(subset=[f"r2_theta_{b}_mean" for b in bins], how="all")
    if rows.empty:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = (np.arange(NOISE_BINS) + 0.5) / NOISE_BINS  # bin centres, fractions of sigma_max
    fig, axes = plt.subplots(1, len(panels), figsize=(4.0 * len(panels), 3.6))
    for ax, (pattern, title) in zip(axes, panels, strict=True):
        for i, (_, r) in enumerate(rows.iterrows()):  # one colour per method in every panel
            y = np.array([r.get(f"{pattern.format(b)}_mean", math.nan) for b in bins], float)
            if np.isfinite(y).any():
                ax.plot(x, y, marker="o", ms=3, color=f"C{i % 10}", label=str(r["method_label"]))
        if title.startswith("coverage"):
            ax.axhline(0.9, color="0.6", lw=1, ls="--")
            ax.set_ylim(0, 1.02)
        else:
            ax.set_ylim(max(_R2_LEFT, ax.get_ylim()[0]), 1.02)
        ax.set_xlim(0, 1)
        ax.set_xlabel("noise std, fraction of sigma_max (bin centre)")
        ax.set_title(title, fontsize=9)
    axes[0].legend(fontsize=7, loc="lower left")
    fig.suptitle("test scores by the frame's pixel-noise level", fontsize=10)
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)
    return True


def write_plots(
    df: pd.DataFrame, summary: pd.DataFrame, out_dir: Path, *, runs_dir: Path
) -> list[Path]:
    """Write out_dir/plots/trajectory_<label>.png, plots/metrics.png, where a bracketing row
    ran plots/r2_brackets.png, where a method has a posterior plots/reliability.png, the
    affine against the nonlinear probe's R^2 in plots/r2_nonlinear.png, and on the noise task
    the scores by noise level in plots/by_noise.png.

    Trajectories come from `runs_dir`/<run_id>.traj.npz of the first ok run of each label
    (labels without one get no trajectory plot).
    """
    written = []
    plots = out_dir / "plots"
    runs = runs_dir
    ok = df[df["status"] == "ok"].sort_values(["method_label", "seed"])
    for label, g in ok.groupby("method_label", sort=True):
        npz = runs / f"{g.iloc[0]['run_id']}.traj.npz"
        if not npz.exists():
            continue
        with np.load(npz) as f:
            traj = {k: f[k] for k in f.files}
        safe = "".join(ch if ch.isalnum() or ch in "-_=." else "_" for ch in str(label))
        path = plots / f"trajectory_{safe}.png"
        plot_trajectory(traj, f"{label} (seed {g.iloc[0]['seed']})", path)
        written.append(path)
    if len(summary):
        plot_bars(summary, plots / "metrics.png")
        written.append(plots / "metrics.png")
        if plot_brackets(summary, plots / "r2_brackets.png"):
            written.append(plots / "r2_brackets.png")
        if plot_reliability(summary, plots / "reliability.png"):
            written.append(plots / "reliability.png")
        if plot_nonlinear_probe(summary, plots / "r2_nonlinear.png"):
            written.append(plots / "r2_nonlinear.png")
        if plot_by_noise(summary, plots / "by_noise.png"):
            written.append(plots / "by_noise.png")
    return written
