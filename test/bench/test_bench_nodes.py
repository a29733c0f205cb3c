"""The nodes bench, tiny: one 3 s drive at 10 Hz through the four nodes of one process."""

from __future__ import annotations

import pytest

from bench.bench_nodes import run

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_every_query_is_timed_to_its_candidates_and_its_integration() -> None:
    out = run(rates=(10.0,), seconds=3.0, compare=(), repeats=1)
    (sustained,) = out["sustained"].values()
    assert sustained["ok"] and sustained["drops"] == {}, sustained
    assert sustained["received"] == sustained["scans"] == 30
    e2e = out["e2e_10hz"]
    queries = sustained["queries"]
    cand, done = e2e["scan_to_candidates_ms"], e2e["scan_to_integrated_ms"]
    assert cand["n"] == done["n"] == e2e["integrate_ms"]["n"] == queries > 0
    # a query's loops are integrated after its candidates arrive, so every percentile is later
    assert 0 < cand["p50"] <= done["p50"] and cand["max"] <= done["max"]
    assert e2e["odom_to_corrected_ms"]["n"] == 30
    assert out["max_sustained_hz"] == 10.0
