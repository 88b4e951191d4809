"""The published reference results (results/published/): schema, and `report` reproduces them.

Only `make results` and `make publish-quick` write there; `make demo` and a bare `compare` write
the untracked results/quick/, which these tests never read.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pytest

from latentbench.compare import report
from latentbench.results import (
    ID_COLUMNS,
    LATER_COLUMNS,
    METRIC_COLUMNS,
    TAIL_ID,
    aggregate,
    markdown_table,
)

ROOT = Path(__file__).resolve().parents[1]
PUBLISHED = ROOT / "results" / "published"
# every committed compare folder: results/published/<name>/ and a study's per-dataset folders
# (results/published/robustness/<variant>/); a study's own folder combines them (tested below)
COMMITTED = sorted(
    p.parent for p in PUBLISHED.glob("**/experiment.json") if (p.parent / "runs.csv").exists()
)
IDS = [str(p.relative_to(PUBLISHED)) for p in COMMITTED]
STUDIES = sorted(p.parent for p in PUBLISHED.glob("*/runs.csv") if p.parent not in COMMITTED)


def test_there_are_committed_results() -> None:
    assert (PUBLISHED / "quick" / "runs.csv").exists()
    std = pd.read_csv(PUBLISHED / "standard" / "runs.csv")
    per_method = std[std["status"] == "ok"].groupby("method")["seed"].apply(set)
    every = {"ekf", "pca", "lgssm", "readout", "ae-kf", "nfpf", "sindy-ae", "cnfpf"}
    assert set(per_method.index) >= every
    assert all(seeds == {0, 1, 2} for seeds in per_method), per_method
    assert {"ctrl_steps_mean", "phys_err"} <= set(std.columns)  # control and physics columns
    for name in ("standard", "quick"):  # the figure the README shows first
        assert (PUBLISHED / name / "plots" / "r2_brackets.png").is_file()


@pytest.mark.parametrize("name", ["standard", "quick"])
def test_readme_shows_the_committed_tables(name: str) -> None:
    """The README's results tables are the committed summary.md tables, verbatim."""
    readme = (ROOT / "README.md").read_text()
    table = (PUBLISHED / name / "summary.md").read_text().strip()
    assert table in readme, (
        f"README's {name} table differs from results/published/{name}/summary.md"
    )


@pytest.mark.parametrize("folder", COMMITTED, ids=IDS)
def test_committed_csv_matches_schema(folder: Path) -> None:
    df = pd.read_csv(folder / "runs.csv")
    cols = list(df.columns)
    assert cols[: len(ID_COLUMNS)] == ID_COLUMNS
    i = cols.index("seed")
    # results published before the control experiment have no LATER_COLUMNS (read as NaN)
    metrics = [c for c in METRIC_COLUMNS if c in cols or c not in LATER_COLUMNS]
    assert cols[i : i + len(TAIL_ID) + len(metrics)] == TAIL_ID + metrics
    assert all(c.startswith("p_") for c in cols[len(ID_COLUMNS) : i])
    assert set(df["status"]) <= {"ok", "error", "skipped"}
    assert df["run_id"].is_unique
    ok = df[df["status"] == "ok"]
    assert ok["r2_x"].notna().all()
    # methods without a density never report bits/dim
    for method in ("ekf", "pca", "sindy-ae"):
        assert ok[ok["method"] == method]["bpd"].isna().all()


@pytest.mark.parametrize("folder", COMMITTED, ids=IDS)
def test_report_reproduces_committed_table(folder: Path, tmp_path: Path) -> None:
    shutil.copy(folder / "runs.csv", tmp_path / "runs.csv")
    report(tmp_path / "runs.csv")
    assert (tmp_path / "summary.md").read_text() == (folder / "summary.md").read_text()
    df = pd.read_csv(folder / "runs.csv")
    assert markdown_table(aggregate(df)) == (folder / "summary.md").read_text()


@pytest.mark.parametrize("study", STUDIES, ids=[p.name for p in STUDIES])
def test_a_published_study_is_its_datasets_runs(study: Path) -> None:
    """A study's runs.csv is its dataset folders' runs.csv, each under its name in the study's
    first column, and every dataset it names has its folder."""
    df = pd.read_csv(study / "runs.csv")
    column = df.columns[0]
    assert column in ("variant", "task")
    for name, rows in df.groupby(column, sort=False):
        own = pd.read_csv(study / str(name) / "runs.csv")
        pd.testing.assert_frame_equal(
            rows.drop(columns=column).reset_index(drop=True), own, check_dtype=False
        )


PARTICLES = ROOT / "results" / "particles"


def test_the_particle_sweep_is_published_whole() -> None:
    """results/particles/ (`make particles`): every proposal at 10-1000 particles with 5 filter
    seeds; its summary is what `summarize` gives from the two CSVs; the README shows its table."""
    from latentbench.studies.particles import summarize, write_summary_md

    runs = pd.read_csv(PARTICLES / "runs.csv")
    evidence = pd.read_csv(PARTICLES / "log_evidence.csv")
    assert set(runs["proposal"]) == {"flow", "bootstrap", "codes"}
    for _, g in runs.groupby("proposal"):
        assert sorted(set(g["particles"])) == [10, 30, 100, 300, 1000]
        assert all(sorted(s) == [0, 1, 2, 3, 4] for s in g.groupby("particles")["seed"].apply(list))
    summary = summarize(runs, evidence)
    stored = pd.read_csv(PARTICLES / "summary.csv")
    pd.testing.assert_frame_equal(summary, stored, check_dtype=False)
    import json

    info = json.loads((PARTICLES / "sweep.json").read_text())
    table = write_summary_md(summary, info)
    assert table == (PARTICLES / "summary.md").read_text()
    readme = (ROOT / "README.md").read_text()
    body = table.split("\n\n", 2)[2].strip()  # the tables, without the title and the provenance
    assert body in readme, "README's particle-sweep tables differ from results/particles/"
    assert (PARTICLES / "particles.png").stat().st_size > 10_000


def test_the_swingup_baseline_is_the_committed_runs() -> None:
    """results/swingup/: every method ran (status ok) on the standard swing-up dataset, and
    the README's and docs/tasks.md's swing-up R^2 cells are its runs.csv, rounded."""
    runs = pd.read_csv(ROOT / "results" / "swingup" / "runs.csv").set_index("method")
    every = {"ekf", "pca", "lgssm", "readout", "ae-kf", "nfpf", "sindy-ae", "cnfpf"}
    assert set(runs.index) == every and (runs["status"] == "ok").all()
    cols = ["r2_x", "r2_x_dot", "r2_cos_theta", "r2_sin_theta", "r2_theta_dot"]
    for doc in (ROOT / "README.md", ROOT / "docs" / "tasks.md"):
        text = doc.read_text()
        for method, r in runs.iterrows():
            cells = " | ".join(f"{r[c]:.3f}" for c in cols)
            label = {"readout": "readout (supervised)", "ekf": "ekf (oracle)"}.get(method, method)
            assert f"| {label} | {cells} |" in text, (doc.name, method, cells)


@pytest.mark.parametrize("task", ["noise", "dropout", "distractors"])
def test_a_nuisance_baseline_is_the_committed_runs(task: str) -> None:
    """results/<task>/: every method ran (status ok) on the task's standard dataset, and the
    baseline table of docs/tasks.md is its runs.csv, rounded."""
    runs = pd.read_csv(ROOT / "results" / task / "runs.csv").set_index("method")
    every = {"ekf", "pca", "lgssm", "readout", "ae-kf", "nfpf", "sindy-ae", "cnfpf"}
    assert set(runs.index) == every and (runs["status"] == "ok").all()
    assert runs["dataset_path"].str.endswith(f"{task}-standard.h5").all()
    text = (ROOT / "docs" / "tasks.md").read_text()
    cols = ["r2_x", "r2_x_dot", "r2_theta", "r2_theta_dot", "nrmse"]
    for method, r in runs.iterrows():
        cells = " | ".join(f"{r[c]:.3f}" for c in cols)
        label = {"readout": "readout (supervised)", "ekf": "ekf (oracle)"}.get(method, method)
        assert f"| {label} | {cells} |" in text, (method, cells)
