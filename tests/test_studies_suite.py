"""Studies (`latentbench suite`, `latentbench robustness`): each dataset's collect and compare,
in turn, and their combined outputs."""

from __future__ import annotations

import json
from dataclasses import replace

import pandas as pd
import pytest

from latentbench.collect import collect
from latentbench.compare import run_compare
from latentbench.errors import UsageError
from latentbench.presets import PRESETS, CompareConfig, Preset, with_eval_length
from latentbench.registry import parse_methods
from latentbench.studies.suite import (
    ROBUSTNESS_VARIANTS,
    parse_names,
    robustness_datasets,
    run_study,
    task_datasets,
)
from latentbench.tasks import TASKS, get_task

VOLATILE = ("run_date", "fit_s", "filter_ms_per_step", "peak_mem_mb", "ctrl_ms_per_step")
TASK_PAIR = ["standard", "dropout"]


@pytest.fixture
def tiny(monkeypatch):
    """A preset small enough for a test: 9 episodes of up to 60 frames, 30-frame segments."""
    preset = Preset(
        name="tiny",
        description="tests only",
        collect=replace(PRESETS["quick"].collect, episodes=9, max_steps=60, epsilon=0.3),
        compare=CompareConfig(eval_length=30, probe_segments=8, control_episodes=0),
    )
    monkeypatch.setitem(PRESETS, "tiny", preset)
    return preset


def _stable(df: pd.DataFrame) -> pd.DataFrame:
    keep = [c for c in df.columns if c not in VOLATILE and c != "dataset_path"]
    return df[keep].sort_values("run_id").reset_index(drop=True)


def _suite(tmp_path, preset, **kw):
    return run_study(
        task_datasets(kw.pop("tasks", TASK_PAIR), preset.name, tmp_path / "data"),
        column="task",
        title="suite",
        specs=parse_methods("pca[components=4]"),
        seeds=[0],
        out=tmp_path / "suite",
        preset=preset,
        say=lambda _: None,
        progress=False,
        **kw,
    )


def _robustness(datasets, tmp_path, preset):
    """A robustness study of pca on `datasets` into tmp_path/study."""
    return run_study(
        datasets,
        column="variant",
        title="robustness",
        specs=parse_methods("pca[components=4]"),
        seeds=[0],
        out=tmp_path / "study",
        preset=preset,
        say=lambda _: None,
        progress=False,
    )


def test_the_suite_is_each_tasks_collect_then_compare(tmp_path, tiny):
    res = _suite(tmp_path, tiny)
    assert list(res.folders) == TASK_PAIR
    combined = pd.read_csv(tmp_path / "suite" / "runs.csv")
    assert list(combined.columns[:1]) == ["task"]
    assert sorted(combined["task"]) == sorted(TASK_PAIR)
    info = json.loads((tmp_path / "suite" / "run_info.json").read_text())
    summary = (tmp_path / "suite" / "summary.md").read_text()
    for name in TASK_PAIR:
        # the dataset is the one `collect --task NAME` writes, byte for byte
        alone = collect(get_task(name).collect_config("tiny"), tmp_path / f"{name}-alone.h5")
        assert info["datasets"][name]["dataset_checksum"] == alone.checksum
        assert f"--task {name}" in info["datasets"][name]["collect"] or name == "standard"
        # and the rows are those of a compare run by hand on it
        run_compare(
            data=alone.path,
            specs=parse_methods("pca[components=4]"),
            seeds=[0],
            out=tmp_path / f"{name}-compare",
            preset=tiny,
            progress=False,
        )
        by_hand = pd.read_csv(tmp_path / f"{name}-compare" / "runs.csv")
        rows = combined[combined["task"] == name][by_hand.columns]  # the other task's are NaN
        others = combined[combined["task"] == name].drop(columns=[*by_hand.columns, "task"])
        assert others.isna().all().all()
        pd.testing.assert_frame_equal(_stable(rows), _stable(by_hand), check_dtype=False)
        assert f"## {name}: {get_task(name).description}" in summary
    assert (combined[combined["task"] == "dropout"]["r2_x_missing"].notna()).all()
    assert (tmp_path / "suite" / "plots" / "grid.png").stat().st_size > 0


def test_a_second_suite_needs_resume_and_then_reuses_every_run(tmp_path, tiny):
    _suite(tmp_path, tiny, tasks=["standard"])
    with pytest.raises(UsageError, match="pass --resume"):
        _suite(tmp_path, tiny, tasks=["standard"])
    again = _suite(tmp_path, tiny, tasks=["standard"], resume=True)
    info = json.loads((tmp_path / "suite" / "run_info.json").read_text())
    assert info["datasets"]["standard"]["runs_computed"] == 0
    assert len(again.runs) == 1


def test_name_lists():
    tasks = list(TASKS)
    assert parse_names("all", tasks, "task") == tasks == parse_names(None, tasks, "task")
    assert parse_names("noise, swingup", tasks, "task") == ["noise", "swingup"]
    with pytest.raises(UsageError, match="unknown task 'walk'"):
        parse_names("standard,walk", tasks, "task")
    with pytest.raises(UsageError, match="twice"):
        parse_names("noise,noise", tasks, "task")
    with pytest.raises(UsageError, match="unknown variant 'tiny'"):
        parse_names("tiny", list(ROBUSTNESS_VARIANTS), "variant")


def test_each_robustness_variant_changes_one_setting_of_the_standard_task(tmp_path):
    base = get_task("standard").collect_config("standard")
    for ds in robustness_datasets(list(ROBUSTNESS_VARIANTS), "standard", tmp_path):
        variant = ROBUSTNESS_VARIANTS[ds.name]
        changed = {k: v for k, v in vars(ds.config).items() if getattr(base, k) != v}
        # the DQN's epsilon goes with its policy, the random policy's episodes with its own
        assert len(set(variant.changes) - {"epsilon"}) <= 1
        want = dict(variant.changes)
        if variant.episodes_factor != 1:
            want["episodes"] = base.episodes * variant.episodes_factor
        assert changed == want, ds.name
        assert ds.eval_length == variant.eval_length
        ds.config.validate()
        for key, value in want.items():
            assert f"--{key.replace('_', '-')} {value}" in ds.collect_command


def test_the_random_variant_is_scored_on_its_own_segments(tmp_path, tiny):
    """Random actions end episodes after about 24 frames: the variant collects 7x the preset's
    episodes and scores 20-frame segments, as `compare --eval-length 20` does by hand."""
    (ds,) = robustness_datasets(["random"], "tiny", tmp_path / "data")
    assert ds.config.episodes == 7 * tiny.collect.episodes and ds.eval_length == 20
    res = _robustness([ds], tmp_path, tiny)
    assert not res.unscored and (res.runs["status"] == "ok").all()
    info = json.loads((tmp_path / "study" / "run_info.json").read_text())
    assert "--eval-length 20" in info["datasets"]["random"]["compare"]
    manifest = json.loads((tmp_path / "study" / "random" / "experiment.json").read_text())
    assert manifest["eval_length"] == 20
    run_compare(
        data=ds.path,
        specs=parse_methods("pca[components=4]"),
        seeds=[0],
        out=tmp_path / "by-hand",
        preset=with_eval_length(tiny, 20),
        progress=False,
    )
    by_hand = pd.read_csv(tmp_path / "by-hand" / "runs.csv")
    pd.testing.assert_frame_equal(
        _stable(res.runs[by_hand.columns]), _stable(by_hand), check_dtype=False
    )


def test_a_variant_too_short_to_score_is_reported_and_the_study_goes_on(tmp_path, tiny):
    # 9 episodes of random actions scored on the preset's segments: about 24 frames each,
    # none as long as the 30-frame segments
    short, other = robustness_datasets(["random", "epsilon0.2"], "tiny", tmp_path / "data")
    short = replace(short, config=replace(short.config, episodes=9), eval_length=0)
    res = _robustness([short, other], tmp_path, tiny)
    assert "no episode of at least 30 frames" in res.unscored["random"]
    assert list(res.folders) == ["epsilon0.2"]
    assert set(res.runs["variant"]) == {"epsilon0.2"}
    summary = (tmp_path / "study" / "summary.md").read_text()
    assert "not scored: " in summary and "| pca[components=4] |" in summary
    info = json.loads((tmp_path / "study" / "run_info.json").read_text())
    assert "unscored" in info["datasets"]["random"]
    assert not (tmp_path / "study" / "random").exists()


def test_the_suite_on_a_local_dask_cluster_matches_the_local_run(tmp_path, tiny):
    distributed = pytest.importorskip("distributed")
    local = _suite(tmp_path / "local", tiny, tasks=["standard"], threads=1)
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        remote = _suite(
            tmp_path / "dask",
            tiny,
            tasks=["standard"],
            backend="dask",
            address=cluster.scheduler_address,
            threads=1,
        )
    pd.testing.assert_frame_equal(
        _stable(local.runs), _stable(remote.runs), check_dtype=False, check_like=True
    )


def test_the_grid_takes_the_angle_off_the_circle_where_a_task_scores_there(tmp_path):
    from latentbench.plots import plot_study_grid, study_cells

    nan = float("nan")
    runs = pd.DataFrame(
        {
            "task": ["standard", "standard", "swingup", "standard"],
            "method_label": ["a", "a", "a", "b"],
            "status": ["ok", "ok", "ok", "error"],
            "r2_theta": [0.5, 0.7, nan, 0.9],
            "r2_cos_theta": [nan, nan, 0.2, nan],
            "r2_sin_theta": [nan, nan, 0.4, nan],
            "r2_theta_dot": [0.1, 0.3, 0.5, 0.9],
            "coverage90": [0.8, 0.9, nan, 0.9],
        }
    )
    cells = study_cells(runs)
    assert list(cells["r2_angle"].columns) == ["standard", "swingup"]
    assert cells["r2_angle"].loc["a"].tolist() == pytest.approx([0.6, 0.3])
    assert cells["r2_theta_dot"].loc["a"].tolist() == pytest.approx([0.2, 0.5])
    assert cells["r2_angle"].loc["b"].isna().all()  # its only run failed
    assert cells["coverage90"].loc["a", "swingup"] != cells["coverage90"].loc["a", "swingup"]
    plot_study_grid(runs, tmp_path / "grid.png")
    assert (tmp_path / "grid.png").stat().st_size > 0
