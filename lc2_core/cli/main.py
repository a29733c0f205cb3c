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

__all__ = ["COMMANDS", "USER_ERRORS", "build_parser", "error_line", "main"]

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


#: errors the user can fix, reported in one line; anything else is a bug (traceback).
USER_ERRORS = (Lc2Error, OSError)


def error_line(exc: Lc2Error | OSError) -> str:
    """The one-line message of a user-fixable error.

    lc2's own errors (:class:`Lc2Error`) carry their message; an :class:`OSError` from the
    file system (a missing input, an unwritable output folder, a full disk) is named by its
    file and reason.
    """
    if isinstance(exc, OSError):
        where = " -> ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
        reason = exc.strerror or str(exc)
        return f"{where}: {reason}" if where else reason
    return str(exc)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one ``lc2`` command; a user-fixable error (:func:`error_line`) becomes one line on
    stderr and exit status 2."""
    with contextlib.suppress(AttributeError, ValueError, io.UnsupportedOperation):
        faulthandler.enable()  # a crash in native code (rclpy, GTSAM, torch) prints stacks
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as exc:
        log.debug("%s failed", args.command, exc_info=True)
        print(f"lc2 {args.command}: error: {error_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
