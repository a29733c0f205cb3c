"""Entry point of the ``lc2`` CLI: builds the parser from the command registry."""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import importlib
import io
import logging
import sys
from collections.abc import Sequence

from lc2_core.errors import Lc2Error

__all__ = ["COMMANDS", "build_parser", "main"]

#: command name -> module providing ``add_parser`` and ``run``.
COMMANDS: dict[str, str] = {
    "config": "lc2_core.cli.config_cmd",
    "project": "lc2_core.cli.project_cmd",
    "sim": "lc2_core.cli.sim_cmd",
    "train": "lc2_core.cli.train_cmd",
    "eval": "lc2_core.cli.eval_cmd",
    "db": "lc2_core.cli.db_cmd",
    "launch": "lc2_ros.cli_launch",
    "replay": "lc2_ros.cli_replay",
    "record": "lc2_ros.cli_record",
    "bag": "lc2_core.cli.bag_cmd",
    "offline": "lc2_core.cli.offline_cmd",
}

log = logging.getLogger("lc2")


def build_parser() -> argparse.ArgumentParser:
    """The full ``lc2`` parser with every registered command."""
    parser = argparse.ArgumentParser(prog="lc2", description=(
        "lc2: cross-modal LiDAR-to-camera relocalization ((LC)^2) - offline tools"))
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module in COMMANDS.items():
        importlib.import_module(module).add_parser(sub, name)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one ``lc2`` command; an :class:`Lc2Error` becomes a one-line message, exit 2."""
    with contextlib.suppress(AttributeError, ValueError, io.UnsupportedOperation):
        faulthandler.enable()  # a crash in native code (rclpy, GTSAM, torch) prints stacks
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except Lc2Error as exc:
        print(f"lc2 {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
