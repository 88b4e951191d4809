"""Results: the per-run CSV schema (docs/design.md section 6), aggregation across seeds, tables.

`runs.csv` has one row per run with the schema's columns in order, then `p_*` parameter
columns of the methods present, then method-specific columns. `summary.csv` has mean and std
across seeds per (method, method_label); `summary.md` is the markdown table of the headline
columns; `latentbench report` rebuilds all of them from `runs.csv`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pandas as pd

from latentbench.errors import UsageError
from latentbench.io import atomic_path, atomic_write_text
from latentbench.tasks.nuisance import GROUPS

__all__ = [
    "ID_COLUMNS",
    "METRIC_COLUMNS",
    "HEADLINE",
    "runs_frame",
    "write_runs_csv",
    "read_runs_csv",
    "aggregate",
    "headline_rows",
    "terminal_columns",
    "markdown_table",
]

ID_COLUMNS = [
    "run_id",
    "run_date",
    "git_commit",
    "git_dirty",
    "latentbench_version",
    "torch_version",
    "device",
    "dataset_path",
    "dataset_checksum",
    "n_train_episodes",
    "n_test_episodes",
    "method",
    "method_label",
]
TAIL_ID = ["seed", "status", "reason"]
METRIC_COLUMNS = [
    "fit_s",
    "filter_ms_per_step",
    "peak_mem_mb",
    "r2_x",
    "r2_x_dot",
    "r2_theta",
    "r2_theta_dot",
    "rmse_x",
    "rmse_x_dot",
    "rmse_theta",
    "rmse_theta_dot",
    "nrmse",
    "state_nll",
    "coverage90",
    "bpd",
    "pred_rmse_k1",
    "pred_rmse_k10",
    "pred_rmse_k25",
    "spectral_radius",
    "ctrb_rank",
    "ctrl_steps_mean",
    "ctrl_steps_min",
    "ctrl_success",
    "ctrl_ms_per_step",
]
#: metric columns added after the first published results (the control experiment, issue 17);
#: `read_runs_csv` accepts an older CSV without them (its tables then have no such column)
LATER_COLUMNS = ["ctrl_steps_mean", "ctrl_steps_min", "ctrl_success", "ctrl_ms_per_step"]
#: method-specific but common columns placed right after the schema
EXTRA_COLUMNS = [
    "run_seed",
    "fit_reused_s",
    # a task whose pole rotates (the swing-up task) scores these instead of r2_theta, rmse_theta
    "r2_cos_theta",
    "r2_sin_theta",
    "rmse_cos_theta",
    "rmse_sin_theta",
    "angle_err_deg",
    "particles",
    "ess_mean",
    "phys_xacc_theta",
    "phys_thacc_theta",
    "phys_xacc_u",
    "phys_thacc_u",
    "phys_err",
    "phys_reason",
    "ctrl_reason",
    "vpt_reason",
]
#: every probe target of any task (the standard task's state, and cos/sin of the angle where the
#: pole rotates), for the per-target calibration columns
_TARGETS = ("x", "x_dot", "theta", "cos_theta", "sin_theta", "theta_dot")
RELIABILITY_COLUMNS = [f"rel{p}" for p in range(10, 100, 10)]
#: the stricter scoring's columns, after the extra ones: the nonlinear probe's R^2, the valid
#: prediction time and `latentbench.calibration`'s columns (runs with a posterior)
STRICT_COLUMNS = [
    *(f"r2nl_{t}" for t in _TARGETS),  # the nonlinear probe's R^2 (every method)
    "vpt_steps",  # the valid prediction time (`latentbench.vpt`), methods with dynamics
    "vpt_s",
    "anees",
    "anees_lo95",
    "anees_hi95",
    "nees_in95",
    "cov50",
    *(f"{kind}_{t}" for kind in ("nees", "cov50", "cov90", "crps") for t in _TARGETS),
    *RELIABILITY_COLUMNS,
]
#: the nuisance tasks' columns (`scoring`, `tasks.nuisance.step_groups`): per group of test
#: steps (the dropout task's missing frames, the noise task's four noise levels) R^2 per state
#: target, coverage90 and state NLL; and how much of the distractors a latent holds
TASK_COLUMNS = [
    *(
        col
        for g in GROUPS
        for col in (
            *(f"r2_{t}_{g}" for t in ("x", "x_dot", "theta", "theta_dot")),
            f"cov90_{g}",
            f"nll_{g}",
        )  # fmt: skip
    ),
    "r2_distractor",
]
#: the circular columns that `aggregate` averages where a dataset has them
CIRCULAR_COLUMNS = [c for c in EXTRA_COLUMNS if c.endswith(("_cos_theta", "_sin_theta"))] + [
    "angle_err_deg"
]
#: (column, header, format) of the headline table
HEADLINE = [
    ("r2_x", "R2 x", "{:.3f}"),
    ("r2_x_dot", "R2 xdot", "{:.3f}"),
    ("r2_theta", "R2 th", "{:.3f}"),
    ("r2_cos_theta", "R2 cos", "{:.3f}"),
    ("r2_sin_theta", "R2 sin", "{:.3f}"),
    ("angle_err_deg", "ang err", "{:.1f}"),
    ("r2_theta_dot", "R2 thdot", "{:.3f}"),
    ("nrmse", "nRMSE", "{:.3f}"),
    ("state_nll", "NLL", "{:.2f}"),
    ("coverage90", "cov90", "{:.2f}"),
    ("bpd", "bits/dim", "{:.3f}"),
    ("pred_rmse_k10", "pred k10", "{:.3f}"),
    ("phys_err", "phys err", "{:.2f}"),
    ("ess_mean", "ESS", "{:.1f}"),
    ("ctrl_steps_mean", "ctrl steps", "{:.0f}"),
    ("fit_s", "fit s", "{:.1f}"),
    ("filter_ms_per_step", "ms/step", "{:.2f}"),
]


def runs_frame(rows: list[dict[str, Any]]) -> pd.DataFrame:
    """Rows to a DataFrame with the schema's column order."""
    df = pd.DataFrame(rows)
    for c in ID_COLUMNS + TAIL_ID + METRIC_COLUMNS:
        if c not in df.columns:
            df[c] = math.nan
    params = sorted(c for c in df.columns if c.startswith("p_"))
    fixed = ID_COLUMNS + params + TAIL_ID + METRIC_COLUMNS + EXTRA_COLUMNS + STRICT_COLUMNS
    fixed += TASK_COLUMNS
    rest = sorted(c for c in df.columns if c not in fixed)
    cols = [c for c in fixed if c in df.columns] + rest
    df = df[cols]
    return df.sort_values(["method", "method_label", "seed"], kind="stable").reset_index(drop=True)


def write_runs_csv(df: pd.DataFrame, path: Path) -> None:
    """Write the per-run CSV atomically."""
    with atomic_path(path) as tmp:
        df.to_csv(tmp, index=False, float_format="%.6g")


def read_runs_csv(path: Path) -> pd.DataFrame:
    """Read a per-run CSV and check it has the schema's columns."""
    if not path.exists():
        raise UsageError(f"{path}: no such results file")
    if not path.is_file():
        raise UsageError(f"{path}: not a file")
    try:
        df = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: not a readable CSV ({str(exc).splitlines()[0]})") from None
    required = [c for c in ID_COLUMNS + TAIL_ID + METRIC_COLUMNS if c not in LATER_COLUMNS]
    missing = [c for c in required if c not in df.columns]
    if missing:
        raise UsageError(f"{path}: not a latentbench runs CSV (missing {', '.join(missing[:5])})")
    return df


def aggregate(df: pd.DataFrame) -> pd.DataFrame:
    """Mean and std across seeds of each metric, per (method, method_label), ok runs only.

    Returns:
        one row per method label: method, method_label, p_* values, n_ok, n_failed, then
        `<metric>_mean` and `<metric>_std` columns.
    """
    extra = ["ess_mean", "particles"] + [
        c for c in EXTRA_COLUMNS if c.startswith("phys_") and c != "phys_reason"
    ]
    extra += CIRCULAR_COLUMNS + STRICT_COLUMNS + TASK_COLUMNS
    metric_cols = [c for c in METRIC_COLUMNS + extra if c in df.columns]
    params = [c for c in df.columns if c.startswith("p_")]
    out = []
    for (method, label), g in df.groupby(["method", "method_label"], sort=True):
        ok = g[g["status"] == "ok"]
        row: dict[str, Any] = {"method": method, "method_label": label}
        for p in params:
            vals = g[p].dropna().unique()
            row[p] = vals[0] if len(vals) == 1 else (math.nan if len(vals) == 0 else "mixed")
        row["n_ok"] = len(ok)
        row["n_failed"] = int((g["status"] == "error").sum())
        for c in metric_cols:
            v = pd.to_numeric(ok[c], errors="coerce")
            row[f"{c}_mean"] = float(v.mean()) if v.notna().any() else math.nan
            row[f"{c}_std"] = float(v.std(ddof=1)) if v.notna().sum() > 1 else math.nan
        out.append(row)
    return pd.DataFrame(out)


def _cell(mean: float, std: float, fmt: str) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "n/a"
    text = fmt.format(mean)
    if std is not None and isinstance(std, float) and not math.isnan(std):
        text += " ± " + fmt.format(std)
    return text


def headline_rows(
    summary: pd.DataFrame, *, with_std: bool = True
) -> tuple[list[str], list[list[str]]]:
    """Header and cell texts of the headline table (markdown with std, terminal without)."""
    cols = [(c, h, f) for c, h, f in HEADLINE if f"{c}_mean" in summary.columns]
    if "r2_cos_theta_mean" in summary.columns:  # the pole rotates: no raw-angle column
        cols = [x for x in cols if x[0] != "r2_theta"]
    if not with_std:
        cols = [x for x in cols if x[0] not in ("state_nll", "coverage90", "nrmse")]
    header = ["method", "runs"] + [h for _, h, _ in cols]
    rows = []
    for _, r in summary.iterrows():
        runs = f"{int(r['n_ok'])}" + (f" ({int(r['n_failed'])} failed)" if r["n_failed"] else "")
        cells = [
            _cell(r[f"{c}_mean"], r[f"{c}_std"] if with_std else math.nan, f) for c, _, f in cols
        ]
        rows.append([str(r["method_label"]), runs, *cells])
    return header, rows


#: headers the terminal table always shows (method, R^2 per dimension, one cost column), then
#: the others in the order they are added as the width allows
TERMINAL_REQUIRED = [
    "method",
    "R2 x",
    "R2 xdot",
    "R2 th",
    "R2 cos",
    "R2 sin",
    "R2 thdot",
    "ang err",
    "fit s",
]
TERMINAL_PRIORITY = ["ms/step", "runs", "bits/dim", "pred k10", "ESS", "nRMSE", "NLL", "cov90"]


def table_width(widths: list[int]) -> int:
    """Characters a rich table with these column widths takes (borders and padding of 1)."""
    return sum(widths) + 3 * len(widths) + 1


def terminal_columns(
    header: list[str], rows: list[list[str]], width: int | None
) -> tuple[list[int], int]:
    """Which headline columns a terminal `width` characters wide shows whole, and how wide.

    The method, R^2 per dimension and one cost column are always kept (the first of `fit s`,
    `ms/step` present); the others are added in TERMINAL_PRIORITY order while the table fits.
    An optional column is added only if the method labels keep up to 30 characters on a line.
    Numbers are never shortened: only the method column may be narrower than its longest label
    (its labels then wrap), never below its header or below 12 characters.

    Arguments:
        header, rows: from `headline_rows`.
        width: the terminal's width in characters; None shows every column.

    Returns:
        the kept column indices in table order, and the method column's width (which is the
        longest label unless the labels wrap).
    """
    cells = [header, *rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    if width is None:
        return list(range(len(header))), widths[0]
    cost = next((h for h in ("fit s", "ms/step") if h in header), None)
    required = [h for h in TERMINAL_REQUIRED[:-1] if h in header] + ([cost] if cost else [])
    keep = [header.index(h) for h in required]
    method_min = min(widths[0], max(len(header[0]), 12))
    method_pref = min(widths[0], max(method_min, 30))  # labels this long stay on one line

    def fits(idx: list[int]) -> bool:
        return table_width([method_pref if i == 0 else widths[i] for i in idx]) <= width

    for h in TERMINAL_PRIORITY + [h for h in header if h not in TERMINAL_PRIORITY]:
        if h in header and header.index(h) not in keep and fits(keep + [header.index(h)]):
            keep.append(header.index(h))
    keep.sort()
    spare = width - table_width([0 if i == 0 else widths[i] for i in keep])
    return keep, max(method_min, min(widths[0], spare))


def _markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def calibration_rows(summary: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    """Header and cells of the calibration table: the labels with a posterior, ANEES and its
    band for independent steps, NEES inside the 95% band, coverage at 50% and 90%, and CRPS
    per target (mean ± std across seeds); no rows when no label has the columns."""
    if "anees_mean" not in summary.columns:
        return [], []
    rows_df = summary[summary["anees_mean"].notna()]
    targets = [t for t in _TARGETS if f"crps_{t}_mean" in summary.columns]
    targets = [t for t in targets if rows_df[f"crps_{t}_mean"].notna().any()]
    cols = [("anees", "ANEES (1)", "{:.2f}"), ("nees_in95", "NEES in 95% (0.95)", "{:.2f}")]
    cols += [("cov50", "cov50", "{:.2f}"), ("coverage90", "cov90", "{:.2f}")]
    cols += [(f"crps_{t}", f"CRPS {t}", "{:.3g}") for t in targets]
    header = ["method", "ANEES band", *(h for _, h, _ in cols)]
    rows = []
    for _, r in rows_df.iterrows():
        band = f"{r['anees_lo95_mean']:.2f}-{r['anees_hi95_mean']:.2f}"
        cells = [_cell(r[f"{c}_mean"], r[f"{c}_std"], f) for c, _, f in cols]
        rows.append([str(r["method_label"]), band, *cells])
    return header, rows


def probe_rows(summary: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    """Header and cells of the probes-and-dynamics table: per target the affine R^2 beside the
    nonlinear probe's (`r2nl_*`), then the valid prediction time in steps and seconds (mean ±
    std across seeds); no rows when the summary has no `r2nl_*` column."""
    targets = [t for t in _TARGETS if summary.get(f"r2nl_{t}_mean", pd.Series()).notna().any()]
    if not targets:
        return [], []
    short = {"x": "x", "x_dot": "xdot", "theta": "th", "cos_theta": "cos", "sin_theta": "sin",
             "theta_dot": "thdot"}  # fmt: skip
    cols = []
    for t in targets:
        cols += [(f"r2_{t}", f"R2 {short[t]}", "{:.3f}"), (f"r2nl_{t}", f"nl {short[t]}", "{:.3f}")]
    cols += [("vpt_steps", "VPT steps", "{:.0f}"), ("vpt_s", "VPT s", "{:.2f}")]
    header = ["method", *(h for _, h, _ in cols)]
    rows = []
    for _, r in summary.iterrows():
        cells = []
        for c, _, f in cols:
            mean = r.get(f"{c}_mean", math.nan)
            std = r.get(f"{c}_std", math.nan)
            cells.append(_cell(float(mean), float(std), f))
        rows.append([str(r["method_label"]), *cells])
    return header, rows


def task_rows(summary: pd.DataFrame) -> tuple[str, list[str], list[list[str]]]:
    """The nuisance task's table, if the summary has its columns: (a one-line caption, header,
    cells). Dropout: R^2 and coverage90 on the missing steps beside all steps; noise: R^2 of
    theta and coverage90 per noise level; distractors: r2_distractor (low is good)."""
    cols: list[tuple[str, str, str]] = []
    caption = ""
    if "r2_x_missing_mean" in summary.columns:
        caption = "Missing frames: the test steps no estimator saw beside all test steps."
        for t, h in (("x", "x"), ("theta", "th"), ("theta_dot", "thdot")):
            cols += [
                (f"r2_{t}", f"R2 {h}", "{:.3f}"),
                (f"r2_{t}_missing", f"R2 {h} miss", "{:.3f}"),
            ]
        cols += [("coverage90", "cov90", "{:.2f}"), ("cov90_missing", "cov90 miss", "{:.2f}")]
    elif "r2_theta_noise1_mean" in summary.columns:
        caption = "By the frame's pixel-noise level (quarters of sigma_max, 1 the lowest)."
        bins = [c[len("cov90_") :] for c in TASK_COLUMNS if c.startswith("cov90_noise")]
        cols += [(f"r2_theta_{b}", f"R2 th {b[5:]}", "{:.3f}") for b in bins]
        cols += [(f"cov90_{b}", f"cov90 {b[5:]}", "{:.2f}") for b in bins]
    elif "r2_distractor_mean" in summary.columns:
        caption = (
            "How much of the distractors the latent holds (R^2 of their positions; low is good)."
        )
        cols = [("r2_theta", "R2 th", "{:.3f}"), ("r2_theta_dot", "R2 thdot", "{:.3f}"),
                ("r2_distractor", "R2 distractor", "{:.3f}")]  # fmt: skip
    if not cols:
        return "", [], []
    header = ["method", *(h for _, h, _ in cols)]
    rows = [
        [str(r["method_label"]), *(_cell(r[f"{c}_mean"], r[f"{c}_std"], f) for c, _, f in cols)]
        for _, r in summary.iterrows()
    ]
    return caption, header, rows


def markdown_table(summary: pd.DataFrame) -> str:
    """The headline table as GitHub markdown (mean ± std across seeds; n/a where undefined),
    then on a nuisance task its own table (`task_rows`), the probes-and-dynamics table
    (`probe_rows`) and, where a method has a posterior, the calibration table
    (`calibration_rows`)."""
    text = _markdown(*headline_rows(summary))
    caption, header, rows = task_rows(summary)
    if rows:
        text += f"\n{caption}\n\n" + _markdown(header, rows)
    header, rows = probe_rows(summary)
    if rows:
        text += (
            "\nThe affine probe's R^2 beside the nonlinear probe's (`nl`: cubic ridge on the "
            "affine probe's residual, `latentbench.nonlinear_probe`), and the valid prediction "
            "time of the learned dynamics (open loop, `latentbench.vpt`):\n\n"
            + _markdown(header, rows)
        )
    header, rows = calibration_rows(summary)
    if rows:
        text += (
            "\nCalibration of the probed posterior on the test split (a calibrated one has "
            "ANEES 1, inside its band for independent steps; 95% of steps' NEES in the band; "
            "coverage 0.5 and 0.9; CRPS lower is better, in the target's units; "
            "`latentbench.calibration`):\n\n" + _markdown(header, rows)
        )
    return text


def write_summary(df: pd.DataFrame, out_dir: Path) -> pd.DataFrame:
    """Write summary.csv and summary.md beside runs.csv; return the summary frame."""
    summary = aggregate(df)
    with atomic_path(out_dir / "summary.csv") as tmp:
        summary.to_csv(tmp, index=False, float_format="%.6g")
    atomic_write_text(out_dir / "summary.md", markdown_table(summary))
    return summary
