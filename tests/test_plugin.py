"""A third-party estimator registered through the entry-point group runs in `compare`.

The example package in examples/plugin is made importable with a real dist-info entry-point
record on PYTHONPATH (what `pip install` would write), then the CLI runs it in a subprocess.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]


def _install_plugin(site: Path) -> None:
    shutil.copytree(ROOT / "examples/plugin/src/lb_example_plugin", site / "lb_example_plugin")
    info = site / "lb_example_plugin-0.1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: lb-example-plugin\nVersion: 0.1.0\n"
    )
    (info / "entry_points.txt").write_text(
        "[latentbench.estimators]\ncentroid = lb_example_plugin:CentroidEstimator\n"
        "background = lb_example_plugin.background:BackgroundEstimator\n"
    )


def test_entry_point_estimator_runs_in_compare(tmp_path: Path, tiny_dataset: Path) -> None:
    site = tmp_path / "site"
    site.mkdir()
    _install_plugin(site)
    env = dict(os.environ, PYTHONPATH=str(site))
    cli = [sys.executable, "-m", "latentbench"]
    listed = subprocess.run([*cli, "list"], env=env, capture_output=True, text=True, timeout=120)
    assert listed.returncode == 0, listed.stderr
    assert "centroid" in listed.stdout
    out = tmp_path / "res"
    res = subprocess.run(
        [
            *cli,
            "compare",
            "--data",
            str(tiny_dataset),
            "--methods",
            "centroid[power=2.0]",
            "--out",
            str(out),
            "--quiet",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    df = pd.read_csv(out / "runs.csv")
    assert df["method_label"].tolist() == ["centroid[power=2.0]"]
    assert df["status"].tolist() == ["ok"]
    # the centroid column tracks the cart: x is recovered well through the probe
    assert df["r2_x"].iloc[0] > 0.9
    assert df["p_power"].iloc[0] == 2.0


def test_a_plugin_with_a_trainer_is_trained_by_latentbench_train(
    tmp_path: Path, tiny_dataset: Path
) -> None:
    """`latentbench train NAME` reads the plug-in's settings and trainer from its estimator (the
    same record `compare` reads); its checkpoint then filters in `compare`."""
    site = tmp_path / "site"
    site.mkdir()
    _install_plugin(site)
    env = dict(os.environ, PYTHONPATH=str(site))
    cli = [sys.executable, "-m", "latentbench"]
    ckpt = tmp_path / "bg.pt"
    args = ["train", "background", "--data", str(tiny_dataset), "--out", str(ckpt)]
    res = subprocess.run([*cli, *args, "--lr", "0.02"], env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert ckpt.is_file() and "wrote checkpoint" in res.stdout
    bad = subprocess.run([*cli, *args, "--epochs", "0"], env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    out = tmp_path / "res"
    res = subprocess.run(
        [*cli, "compare", "--data", str(tiny_dataset), "--methods", "background", "--out",
         str(out), "--checkpoint", f"background={ckpt}", "--quiet"],
        env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    df = pd.read_csv(out / "runs.csv")
    assert df["status"].tolist() == ["ok"] and df["r2_x"].iloc[0] > 0.9
