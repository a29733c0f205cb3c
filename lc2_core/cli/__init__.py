"""The ``lc2`` command line: one thin module per command over a library function.

Each command module defines ``add_parser(subparsers)`` and ``run(args) -> int`` and imports
its heavy dependencies inside ``run``, so ``lc2 --help`` stays fast. Commands that need
ROS live in :mod:`lc2_ros` and are imported only when used.
"""

from lc2_core.cli.main import COMMANDS, main

__all__ = ["COMMANDS", "main"]
