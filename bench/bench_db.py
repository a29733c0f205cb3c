"""Database benchmark: a 100k-entry database at the default descriptor dimension.

Measures top-25 single-query latency (exact torch search, faiss IVF, faiss HNSW), top-1
agreement of each index with exact search, load time (all checksums verified, warm page
cache), memory per entry, index build time, and build throughput (images/s) of the light
encoder on camera-sized disparity images.

The 100k descriptors are synthetic but place-like: a smooth random walk in a 32-D latent
space (consecutive images of a drive are similar), lifted to D dimensions by a random
linear map, plus isotropic noise, L2-normalised. Queries are database entries plus noise
(a revisit of the same place), so exact search has a well-defined best match; uniformly
random vectors, which no real descriptor resembles, would be the hardest case for IVF.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from bench.run import timeit
from lc2_core.config import Config
from lc2_core.database import (
    EncoderInfo,
    PartData,
    create_database,
    index_spec,
    load_database,
    search,
    write_index,
)
from lc2_core.database.build import build_database
from lc2_core.database.sources import Sample
from lc2_core.frame import camera_from_config

__all__ = ["place_like_descriptors", "run"]


def place_like_descriptors(n: int, dim: int, seed: int = 0, latent: int = 32,
                           noise: float = 0.3) -> np.ndarray:
    """(n, dim) float32 unit descriptors of a synthetic drive (see the module docstring)."""
    rng = np.random.default_rng(seed)
    walk = np.cumsum(rng.standard_normal((n, latent)).astype(np.float32) * 0.3, axis=0)
    walk += rng.standard_normal((n, latent)).astype(np.float32) * 2.0  # place identity
    lift = rng.standard_normal((latent, dim)).astype(np.float32) / float(np.sqrt(latent))
    x = walk @ lift
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    x += rng.standard_normal((n, dim)).astype(np.float32) * float(noise / np.sqrt(dim))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


class _SyntheticDisparity:
    """Camera-sized (640 x 512) disparity images for the throughput measurement."""

    kind = "disparity"
    origin = None

    def __init__(self, n: int, height: int, width: int) -> None:
        self.n, self.h, self.w = n, height, width
        self.name, self.description = "synthetic", "bench:synthetic"
        rng = np.random.default_rng(1)
        yy = np.mgrid[0:height, 0:width][0].astype(np.float32)
        self._base = [(0.2 + yy / height + 0.1 * rng.random((height, width))).astype(np.float32)
                      for _ in range(8)]

    def __len__(self) -> int:
        return self.n

    def __iter__(self) -> Iterator[Sample]:
        for i in range(self.n):
            g = np.full(8, np.nan)
            g[4:7] = (float(i), 0.0, 0.0)
            yield Sample(self._base[i % 8], g, f"{i:06d}")


def _agreement(db: Any, queries: np.ndarray, exact_top1: np.ndarray) -> float:
    return float((search(db, queries, 25).indices[:, 0] == exact_top1).mean())


def run(n: int = 100_000, n_queries: int = 1000, build_images: int = 256) -> dict[str, Any]:
    """The numbers above, as a dict (times in ms unless named ``_s``)."""
    from lc2_core.model import build_model

    cfg = Config()
    model = build_model(cfg.model)
    dim = model.disparity_encoder.dim
    enc = EncoderInfo.of(model, "disparity")
    x = place_like_descriptors(n, dim)
    rng = np.random.default_rng(2)
    truth = rng.choice(n, n_queries, replace=False)
    revisit = rng.standard_normal((n_queries, dim)).astype(np.float32)
    q = x[truth] + revisit * float(0.3 / np.sqrt(dim))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    geo = np.full((n, 8), np.nan)
    geo[:, 4] = np.arange(n, dtype=np.float64)
    geo[:, 5:7] = 0.0
    part = PartData("bench", "bench:synthetic", x, geo, [f"{i:06d}" for i in range(n)])
    out: dict[str, Any] = {"entries": n, "dim": dim, "queries": n_queries}
    with tempfile.TemporaryDirectory(prefix="lc2-bench-db-") as tmp:
        path = Path(tmp) / "db"
        t0 = time.perf_counter()
        create_database(path, part, enc, None)
        out["write_s"] = time.perf_counter() - t0
        out["load_flat"] = timeit(lambda: load_database(path), repeat=5, warmup=1)
        db = load_database(path)
        arrays = db.descriptors.nbytes + db.geotags.nbytes + db.names_raw.nbytes
        out["bytes_per_entry"] = {"descriptor": db.descriptors.nbytes / n,
                                  "all_arrays": arrays / n}
        exact = search(db, q, 25, exact=True)
        out["exact_top1_is_source"] = float((exact.indices[:, 0] == truth).mean())
        one = iter(np.tile(q, (4, 1)))
        out["exact_top25"] = timeit(lambda: search(db, next(one), 25, exact=True), repeat=100)
        out["exact_top25_batch64_per_query_ms"] = timeit(
            lambda: search(db, q[:64], 25, exact=True), repeat=10)["median_ms"] / 64
        for kind in ("ivf", "hnsw"):
            t0 = time.perf_counter()
            write_index(path, index_spec(cfg.database, kind))
            res: dict[str, Any] = {"build_s": time.perf_counter() - t0}
            res["load"] = timeit(lambda: load_database(path), repeat=5, warmup=1)
            dbk = load_database(path)
            res["params"] = dbk.manifest["index"]["params"]
            # faiss keeps its own copy of the vectors: this adds to the arrays in memory
            res["index_bytes_per_entry"] = dbk.manifest["files"][
                dbk.manifest["index"]["file"]]["bytes"] / n
            one = iter(np.tile(q, (4, 1)))
            res["top25"] = timeit(lambda dbk=dbk, it=one: search(dbk, next(it), 25), repeat=200)
            res["top1_agreement_vs_exact"] = _agreement(dbk, q, exact.indices[:, 0])
            out[kind] = res
            del dbk
        write_index(path, None)
    # build throughput: light encoder, camera-sized images, default (auto) inference path
    bs = cfg.database.batch_size
    src = _SyntheticDisparity(build_images, cfg.camera.height, cfg.camera.width)
    warm = np.stack([model.prepare_disparity(src._base[0], camera_from_config(cfg.camera))] * bs)
    model.disparity_encoder.encode(warm)  # one-time inference-path selection
    with tempfile.TemporaryDirectory(prefix="lc2-bench-db-") as tmp:
        _, stats = build_database(Path(tmp) / "db", src, model, cfg, progress=False)
    out["build"] = {"images": stats.count, "image_size": [cfg.camera.height, cfg.camera.width],
                    "batch_size": bs, "images_per_s": stats.images_per_s,
                    "encoder": model.disparity_encoder.name, "threads": os.cpu_count()}
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=1))
