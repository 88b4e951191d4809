"""Bad input through the CLI: one line naming the problem, exit status 2, no traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import PYTHONPATH, run_cli

CLI = [sys.executable, "-m", "latentbench"]


def run(
    *args: str, timeout: int = 120, env_extra: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """The real `python -m latentbench ARGS` (a test of the process or of the terminal width;
    `run_cli` for the rest)."""
    env = {**os.environ, **(env_extra or {})}
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout, env=env)


def assert_usage_error(res: subprocess.CompletedProcess[str], needle: str) -> None:
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    assert "Traceback" not in res.stderr
    assert needle in res.stderr, res.stderr


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--preset", "huge"], "unknown preset"),
        (["--policy", "ppo"], "unknown policy"),
        (["--renderer", "opengl"], "unknown renderer"),
        (["--episodes", "0"], "--episodes must be positive"),
        (["--max-steps", "-3"], "--max-steps must be positive"),
        (["--image-size", "3"], "image"),
        (["--channels", "2"], "--channels must be 1 or 3"),
        (["--epsilon", "1.5"], "--epsilon"),
        (["--view", "fisheye"], "unknown view"),
        (["--train-frac", "0.9"], "split fractions"),
        (["--device", "tpu"], "--device must be cpu or cuda"),
    ],
)
def test_collect_bad_options(tmp_path: Path, args: list[str], needle: str) -> None:
    out = tmp_path / "d.h5"
    res = run_cli("collect", "--out", str(out), "--episodes", "3", "--max-steps", "5", *args)
    assert_usage_error(res, needle)
    assert list(tmp_path.iterdir()) == []


def test_collect_refuses_to_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "d.h5"
    out.write_text("precious")
    res = run_cli("collect", "--out", str(out), "--episodes", "3", "--max-steps", "5")
    assert_usage_error(res, "exists")
    assert out.read_text() == "precious"


def test_info_on_bad_files(tmp_path: Path) -> None:
    assert_usage_error(run_cli("info", str(tmp_path / "missing.h5")), "no such dataset file")
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"\x00" * 100)
    assert_usage_error(run_cli("info", str(junk)), "not a readable HDF5")


def test_info_reports(tiny_dataset: Path) -> None:
    res = run_cli("info", str(tiny_dataset))
    assert res.returncode == 0, res.stderr
    for word in ("checksum OK", "train", "theta_dot", "image px per std", "episode length"):
        assert word in res.stdout


def test_compare_bad_input(tmp_path: Path, tiny_dataset: Path) -> None:
    out = str(tmp_path / "r")
    assert_usage_error(
        run_cli("compare", "--data", str(tiny_dataset), "--methods", "nope", "--out", out),
        "unknown method",
    )
    assert_usage_error(
        run_cli("compare", "--data", str(tiny_dataset), "--methods", "pca[zz=1]", "--out", out),
        "known parameters",
    )
    assert_usage_error(
        run_cli("compare", "--data", str(tmp_path / "x.h5"), "--methods", "pca", "--out", out),
        "no such dataset file",
    )
    assert_usage_error(
        run_cli(
            "compare",
            "--data",
            str(tiny_dataset),
            "--methods",
            "pca",
            "--seeds",
            "a,b",
            "--out",
            out,
        ),
        "--seeds",
    )
    assert_usage_error(
        run_cli(
            "compare", "--data", str(tiny_dataset), "--methods", "pca", "--jobs", "0", "--out", out
        ),
        "--jobs",
    )
    assert_usage_error(run_cli("report", str(tmp_path / "none.csv")), "no such results file")
    assert_usage_error(
        run_cli(
            "compare",
            "--data",
            str(tiny_dataset),
            "--methods",
            "pca",
            "--checkpoint",
            f"nfpf={tiny_dataset}",
            "--out",
            out,
        ),
        "no such method in the grid",
    )
    assert_usage_error(
        run_cli(
            "compare",
            "--data",
            str(tiny_dataset),
            "--methods",
            "pca",
            "--threads",
            "0",
            "--out",
            out,
        ),
        "--threads",
    )
    # the tiny dataset's episodes are at most 60 frames: the quick preset's 50 fit, 80 do not
    short = ["compare", "--data", str(tiny_dataset), "--methods", "pca", "--out", out]
    assert_usage_error(run_cli(*short, "--eval-length", "6"), "--eval-length must exceed")
    assert_usage_error(run_cli(*short, "--eval-length", "80"), "no episode of at least 80 frames")
    assert not (tmp_path / "r").exists()


def test_list_shows_one_line_per_method_and_the_presets() -> None:
    res = run("list", env_extra={"COLUMNS": "80", "PYTHONPATH": PYTHONPATH})  # built-ins only
    assert res.returncode == 0, res.stderr
    for word in ("ekf", "pca", "quick", "standard"):
        assert word in res.stdout
    rows = [line for line in res.stdout.splitlines() if line.startswith("│ ")]
    methods = [r.split("│")[1].strip() for r in rows[:8]]  # one line each, at 80 columns
    assert methods == ["ekf", "pca", "nfpf", "sindy-ae", "cnfpf", "lgssm", "readout", "ae-kf"]


def test_list_method_shows_its_parameters_by_stage() -> None:
    res = run("list", "nfpf", env_extra={"COLUMNS": "120"})
    assert res.returncode == 0, res.stderr
    for word in ("staged pre-training", "particle-filter training", "flow_steps", "particles"):
        assert word in res.stdout
    cn = run("list", "cnfpf", env_extra={"COLUMNS": "120"})
    assert "nfpf.flow_steps" in cn.stdout and "preset quick sets" in cn.stdout
    bad = run_cli("list", "nosuch")
    assert bad.returncode == 2 and "unknown method" in bad.stderr


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["info", "--bogus"], "No such option: --bogus"),
        (["compare", "--jobs", "many"], "Invalid value for '--jobs'"),
        (["nosuchcmd"], "No such command 'nosuchcmd'"),
        (["collect", "--channels", "abc"], "Invalid value for '--channels'"),
    ],
)
def test_parser_errors_are_one_line_with_status_2(args: list[str], needle: str) -> None:
    res = run_cli(*args)
    assert_usage_error(res, needle)
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_the_command_line_is_built_without_torch() -> None:
    """Help and parser errors answer without importing torch (about 3 s of the CLI's start):
    the app with its train commands (built at import) and the heap setting are torch-free."""
    code = (
        "import sys; import latentbench.cli; from latentbench.heap import keep_freed_memory; "
        "keep_freed_memory(); print('torch' in sys.modules)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip() == "False"


def test_debug_flag_is_accepted_after_the_command(tmp_path: Path) -> None:
    res = run("info", str(tmp_path / "missing.h5"), "--debug")
    assert res.returncode == 1 and "DatasetError" in res.stderr and "Traceback" in res.stderr


def test_info_warns_where_a_position_barely_moves_the_picture(tiny_dataset: Path, tmp_path) -> None:
    """32 px of the crop view: one std of theta (and of x, on these short episodes) is under a
    pixel (warned); at 128 px neither is."""
    from dataclasses import replace

    from typer.testing import CliRunner

    from latentbench.cli import app
    from latentbench.collect import collect
    from latentbench.presets import PRESETS

    res = CliRunner().invoke(app, ["info", str(tiny_dataset)], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    assert "warning: one standard deviation of theta moves the picture by 0." in res.output
    big = tmp_path / "big.h5"
    collect(replace(PRESETS["quick"].collect, episodes=9, max_steps=60, epsilon=0.3,
                    image_size=128), big)  # fmt: skip
    res = CliRunner().invoke(app, ["info", str(big)], env={"COLUMNS": "200"})
    assert res.exit_code == 0 and "warning" not in res.output, res.output
