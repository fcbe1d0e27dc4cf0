"""End to end on a short simulated run: the spine's accuracy figures at a looser bound than the acceptance."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from pipeline.tables import rule_violations
from server.run import run_headless


@pytest.mark.slow
def test_short_sim_run_accuracy(cfg, tmp_path):
    # The task's left instrument enters the risk zone (< 30 mm) around frame 55 and passes the vessel at ~8 mm
    # by frame 150; 80 frames give ~25 risk-zone samples.
    summary = run_headless(cfg, source="sim", frames=80, out_dir=tmp_path, scale=0.5, progress=False)
    for name in ("overlay_left.mp4", "overlay_right.mp4", "frames.parquet", "summary.json"):
        assert (tmp_path / name).stat().st_size > 0, name
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    for key in ("frames", "per_frame_fps", "throughput_fps", "stage_ms", "distance_error_mm", "registration_error_mm", "reconstruction", "segmentation"):
        assert key in on_disk
    assert on_disk["frames"] == 80
    d = summary["distance_error_mm"]
    assert d["samples"] > 10, "the short run must pass through the risk zone"
    assert d["median"] <= 2.0 and d["p95"] <= 5.0
    assert summary["registration_error_mm"] <= 3.0
    assert summary["reconstruction"]["mae_mm"] <= 3.0
    assert summary["segmentation"]["dice"] >= 0.8
    df = pd.read_parquet(tmp_path / "frames.parquet")
    assert not rule_violations(df.columns), "docs/dataset.md column rules"  # with the truth columns too
    assert len(df) == 80
    for col in ("stamp_ns", "psm1_distance_m", "psm2_distance_m", "status", "true_psm1_distance_m"):
        assert col in df.columns
    assert df["stamp_ns"].is_monotonic_increasing
