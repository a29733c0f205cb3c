"""The million-entry database bench, tiny: two streamed parts, an IVF index, searched."""

from __future__ import annotations

from bench.bench_db_million import run


def test_streamed_parts_build_load_and_agree_with_exact_search() -> None:
    out = run(parts=2, per_part=3000, n_queries=50, nlist=16, nprobes=(1, 16))
    assert out["entries"] == 6000 and out["exact_top1_is_source"] >= 0.95
    assert out["bytes_per_entry"]["descriptor"] == 4 * out["dim"]
    # nprobe = nlist visits every list: the IVF search is exact
    exhaustive = out["ivf"]["nlist16_nprobe16"]
    assert exhaustive["top1_agreement_vs_exact"] == 1.0
    assert exhaustive["hard_top1_agreement_vs_exact"] == 1.0
    assert out["ivf"]["nlist16_nprobe1"]["top25"]["median_ms"] > 0
