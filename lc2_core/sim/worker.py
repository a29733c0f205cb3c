"""Child process of :func:`lc2_core.sim.simulate`: renders one session.

``python -m lc2_core.sim.worker INDEX FOLDER`` reads the config as JSON on stdin, renders
session ``INDEX`` into the preallocated arrays in ``FOLDER`` (and its bag) and exits 0; any
error goes to stderr with a non-zero exit.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Render one session; the exit status says whether it worked."""
    from lc2_core.config import config_from_dict
    from lc2_core.sim.generate import _render_session

    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 2:
        print("usage: python -m lc2_core.sim.worker INDEX FOLDER < config.json",
              file=sys.stderr)
        return 2
    cfg = config_from_dict(json.loads(sys.stdin.read()))
    _render_session(cfg, int(args[0]), Path(args[1]), False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
