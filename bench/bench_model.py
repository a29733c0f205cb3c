"""Encoder latency per keyframe (one camera-FoV crop) on 2 CPU threads.

Both backbones (light, vgg16) with NetVLAD + PCA-whitening, through each inference path
(eager fp32, bf16 autocast, onnxruntime), on a 64 x 256 crop (a 90 deg camera FoV of a
64 x 1024 panorama); plus the machine's measured matmul peak (fp32 and bf16) and the
GFLOP/s the convolutions achieve against it. The shipped model is timed too, with the path
``auto`` picks for it. Weights do not change the speed, so untrained models stand in for
the VGG16 variant.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import torch

from bench.run import timeit
from lc2_core.config import ModelConfig
from lc2_core.model import build_model, default_model_path, load_model
from lc2_core.model.backbone import conv_flops
from lc2_core.model.inference import descriptor_error, run_path, select_path

__all__ = ["matmul_peak", "run"]


def matmul_peak(dtype: torch.dtype, n: int = 2048, repeat: int = 10) -> float:
    """Median GFLOP/s of an n x n matmul in ``dtype``."""
    a = torch.randn(n, n).to(dtype)
    b = torch.randn(n, n).to(dtype)
    for _ in range(2):
        a @ b
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / float(np.median(times)) / 1e9


def run(threads: int = 2) -> dict[str, Any]:
    """Latency (ms) and GFLOP/s per variant and path; matmul peaks."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        out: dict[str, Any] = {"threads": threads, "crop": [64, 256],
                               "matmul_peak_gflops": {"fp32": matmul_peak(torch.float32),
                                                      "bf16": matmul_peak(torch.bfloat16)}}
        x = np.random.default_rng(0).random((1, 64, 256), dtype=np.float32)
        for variant, repeat in (("light", 30), ("vgg16", 8)):
            cfg = ModelConfig(variant=variant, input_height=64, input_width=256)
            enc = build_model(cfg).range_encoder
            gflop = conv_flops(variant, 64, 256) / 1e9
            ref = run_path(enc, x, "eager")
            res: dict[str, Any] = {"conv_gflop": gflop}
            for path in ("eager", "bf16", "onnx"):
                t = timeit(lambda e=enc, p=path: run_path(e, x, p), repeat=repeat)
                t["gflops"] = gflop / (t["median_ms"] / 1e3)
                t["error_vs_eager"] = descriptor_error(run_path(enc, x, path), ref)
                res[path] = t
            out[variant] = res
        if (default_model_path() / "config.json").is_file():
            shipped = load_model(None, dataclasses.replace(ModelConfig(), threads=threads))
            enc = shipped.range_encoder
            xs = np.random.default_rng(1).random((1, *shipped.input_shape), dtype=np.float32)
            path = select_path(enc, xs)
            out["shipped"] = {"name": shipped.name, "input": list(shipped.input_shape),
                              "auto_path": path,
                              "latency": timeit(lambda: run_path(enc, xs, path), repeat=30),
                              **{f"error_{p}": descriptor_error(run_path(enc, xs, p),
                                                                run_path(enc, xs, "eager"))
                                 for p in ("bf16", "onnx")}}
        return out
    finally:
        torch.set_num_threads(before)
