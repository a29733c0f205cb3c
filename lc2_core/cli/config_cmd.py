"""``lc2 config``: show the full commented config, or validate a file."""

from __future__ import annotations

import argparse

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction, name: str) -> None:
    """Register ``lc2 config {show,check}``."""
    p = sub.add_parser(name, help="show or check a configuration file")
    p.add_argument("action", choices=("show", "check"),
                   help="show: print the config as commented YAML; check: validate it")
    p.add_argument("--config", help="YAML file (default: the shipped config/lc2.yaml)")
    p.add_argument("--plain", action="store_true",
                   help="show without the ROS '/**: ros__parameters:' wrapper")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print or validate; a bad file raises ConfigError (exit 2 with the key named)."""
    from lc2_core.config import load_config, render_yaml

    cfg = load_config(args.config)
    if args.action == "show":
        print(render_yaml(cfg, ros=not args.plain), end="")
    else:
        print(f"{args.config or 'config/lc2.yaml'}: ok")
    return 0
