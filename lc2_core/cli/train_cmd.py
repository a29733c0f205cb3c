"""``lc2 train``: two-phase training of the encoders on a dataset folder."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser], name: str) -> None:
    """Register ``lc2 train``."""
    p = sub.add_parser(name, help="train the range and disparity encoders (phase 1 GeM + "
                       "contrastive, phase 2 NetVLAD + triplet, PCA-whitening)")
    p.add_argument("--config", help="YAML config (model and train sections)")
    p.add_argument("--data", type=Path, required=True, help="dataset folder")
    p.add_argument("--out", type=Path, required=True,
                   help="model directory (model.safetensors, config.json, metrics.jsonl, "
                   "checkpoint/)")
    p.add_argument("--finetune", action="store_true",
                   help="start from --model (default: model.weights, by default the shipped "
                   "model that fits the data's LiDAR and camera) instead of random weights; its "
                   "architecture, input size and band are kept")
    p.add_argument("--model", type=Path, help="with --finetune: the model to start from")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/checkpoint after its last finished epoch")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. train.phase1_epochs=1 (YAML value)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def parse_overrides(items: list[str]) -> dict[str, object]:
    """``["a.b=1", ...]`` -> ``{"a.b": 1}`` with YAML-typed values.

    Raises:
        ConfigError: an item without ``=``.
    """
    import yaml

    from lc2_core.errors import ConfigError

    out: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE")
        out[key.strip()] = yaml.safe_load(value)
    return out


def run(args: argparse.Namespace) -> int:
    """Train, write the model, print the summary."""
    from lc2_core.config import load_config
    from lc2_core.errors import ConfigError
    from lc2_core.train.trainer import train

    cfg = load_config(args.config, overrides=parse_overrides(args.set))
    command = "lc2 " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    start, data = None, args.data
    if args.model is not None and not args.finetune:
        raise ConfigError("--model is only used with --finetune")
    if args.finetune:
        from lc2_core.dataset import open_dataset
        from lc2_core.model import load_model
        from lc2_core.train.trainer import finetune_config

        data = open_dataset(args.data)  # its rig picks the auto start; train reads it too
        start = load_model(args.model or cfg.model.weights, None, data.lidar, data.camera)
        cfg = finetune_config(cfg, start)
    res = train(data, cfg, args.out, resume=args.resume, progress=not args.quiet,
                command=command, start=start)
    print(f"lc2 train: model written to {res.out_dir} in {res.seconds:.0f} s; "
          + ", ".join(f"{k} {v:.4f}" for k, v in res.final.items()))
    return 0
