"""The particle sweep's tables (`latentbench.studies.particles`): the summary's means and the
log-evidence variance across filter seeds, and the targets read from them."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from latentbench.errors import UsageError
from latentbench.studies.particles import R2_COLUMNS, SweepSettings, summarize, targets


def _tables(var_flow: float, var_prior: float, r2_flow30: float, ms_ratio: float) -> tuple:
    """runs and log-evidence rows for counts 30, 100, 300, three seeds, four segments."""
    rng = np.random.default_rng(0)
    runs, ev = [], []
    for proposal in ("flow", "bootstrap"):
        for m in (30, 100, 300):
            for seed in range(3):
                r2 = r2_flow30 if (proposal, m) == ("flow", 30) else 0.9
                row = {"proposal": proposal, "particles": m, "seed": seed, "status": "ok"}
                row.update({c: r2 for c in R2_COLUMNS})
                row.update(coverage90=0.9, bpd=1.0, ess_over_m=0.5)
                row["ms_per_step"] = (ms_ratio if proposal == "flow" else 1.0) * m / 100
                runs.append(row)
                for seg in range(4):
                    ev.append({"proposal": proposal, "particles": m, "seed": seed,
                               "segment": seg, "log_evidence": -100.0 * seg})  # fmt: skip
    ev = pd.DataFrame(ev)
    for key, idx in ev.groupby(["proposal", "particles", "segment"]).groups.items():
        var = var_flow if key[0] == "flow" else var_prior
        noise = rng.standard_normal(len(idx))
        noise = (noise - noise.mean()) / noise.std(ddof=1) * math.sqrt(var)  # exactly var
        ev.loc[idx, "log_evidence"] += noise
    runs.append({"proposal": "flow", "particles": 30, "seed": 9, "status": "error"})
    return pd.DataFrame(runs), ev


def test_summary_averages_the_seeds_and_the_per_segment_variances() -> None:
    runs, ev = _tables(2.0, 10.0, 0.9, 1.5)
    summary = summarize(runs, ev)
    assert len(summary) == 6 and set(summary["n_seeds"]) == {3}  # the error row left out
    row = summary[(summary["proposal"] == "bootstrap") & (summary["particles"] == 100)].iloc[0]
    assert row["log_evidence_var"] == pytest.approx(10.0)
    assert row["ms_per_step_mean"] == pytest.approx(1.0)
    # the variance is across seeds within a segment, not across segments (which differ by 100s)
    assert summary["log_evidence_var"].max() < 11.0


@pytest.mark.parametrize(
    ("var_prior", "r2_flow30", "ms_ratio", "want"),
    [
        (10.0, 0.9, 1.5, [True, True, True]),
        (6.0, 0.85, 2.5, [False, False, False]),
        (6.0, 0.885, 1.5, [True, False, True]),
    ],
)
def test_targets(var_prior: float, r2_flow30: float, ms_ratio: float, want: list) -> None:
    runs, ev = _tables(2.0, var_prior, r2_flow30, ms_ratio)
    got = [met for _, _, met in targets(summarize(runs, ev))]
    assert got == want


def test_settings_refuse_a_sweep_without_a_variance() -> None:
    with pytest.raises(UsageError, match="filter-seeds"):
        SweepSettings(filter_seeds=1).validate()
    with pytest.raises(UsageError, match="counts"):
        SweepSettings(counts=(0, 10)).validate()
