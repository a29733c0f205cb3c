"""Run every benchmark and write ``bench/results.json``.

Each benchmark is a function returning a dict of numbers; timings are medians (and p95)
over repeated runs because these machines are noisy. Register new ones in ``BENCHMARKS``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from lc2_core.io import atomic_write_json

__all__ = ["BENCHMARKS", "OPT_IN", "main", "timeit"]

#: name -> "module:function"
BENCHMARKS: dict[str, str] = {
    "projection": "bench.bench_projection:run",
    "posegraph": "bench.bench_posegraph:run",
    "sim": "bench.bench_sim:run",
    "nodes": "bench.bench_nodes:run",
    "registration": "bench.bench_registration:run",
    "model": "bench.bench_model:run",
    "bags": "bench.bench_bags:run",
    "db": "bench.bench_db:run",
    "soak": "bench.bench_soak:run",
    "longdrive": "bench.bench_longdrive:run",
    "db_million": "bench.bench_db_million:run",
    "import": "bench.bench_import:run",
    "matrix": "bench.bench_matrix:run",
}

#: entries that take tens of minutes: run only when named in ``--only``.
OPT_IN: frozenset[str] = frozenset({"longdrive", "db_million", "matrix"})


def timeit(fn: Callable[[], Any], repeat: int = 20, warmup: int = 2) -> dict[str, float]:
    """Median, p95 and min wall time of ``fn`` in milliseconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    arr = np.asarray(times)
    return {"median_ms": float(np.median(arr)), "p95_ms": float(np.percentile(arr, 95)),
            "min_ms": float(arr.min()), "runs": len(times)}


def main(argv: list[str] | None = None) -> int:
    """Run the selected benchmarks (default all) and write the JSON results."""
    parser = argparse.ArgumentParser(prog="bench")
    parser.add_argument("--out", type=Path, default=Path("bench/results.json"))
    parser.add_argument("--only", nargs="*", help="benchmark names to run (default: all but "
                        f"the opt-in {', '.join(sorted(OPT_IN))})")
    args = parser.parse_args(argv)
    results: dict[str, Any] = {"machine": {"python": platform.python_version(),
                                           "processor": platform.processor(),
                                           "cpus": __import__("os").cpu_count()}}
    for name, target in BENCHMARKS.items():
        if (name not in args.only) if args.only else (name in OPT_IN):
            continue
        module, func = target.split(":")
        print(f"bench: {name} ...", flush=True)
        results[name] = getattr(importlib.import_module(module), func)()
        print(json.dumps(results[name], indent=1), flush=True)
    atomic_write_json(args.out, results)
    print(f"bench: results in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
