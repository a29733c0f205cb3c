"""The long-drive bench, tiny: 3000 keyframes, 2000 of them merged, saved and loaded."""

from __future__ import annotations

import pytest

from bench.bench_longdrive import run

pytestmark = pytest.mark.slow


def test_a_short_drive_rejects_its_false_loops_and_reloads() -> None:
    out = run(n=3000, block=1000, checkpoints=(3000,), budget_s=600.0)
    assert out["keyframes_done"] == 3000 and out["loops_done"] == out["loops_planned"]
    assert [b["end"] for b in out["blocks"]] == [1000, 2000, 3000]
    # pose_graph.full_resolution_keyframes (1000) keeps the newest at full resolution
    assert [b["merged_keyframes"] for b in out["blocks"]] == [0, 1000, 2000]
    assert all(b["keyframe"]["count"] == 1000 for b in out["blocks"])
    assert out["false_fraction"] > 0.2  # the drive injects false loops ...
    assert out["online_precision"] >= 0.99 and out["online_recall"] >= 0.9  # ... rejected
    assert out["ate_rmse_m"] < 1.0
    (saved,) = out["save_load"]
    assert saved["reloaded_keyframes"] == 3000 and saved["reload_max_shift_m"] == 0.0
    assert saved["bytes"] > 0
