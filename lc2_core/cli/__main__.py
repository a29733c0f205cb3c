"""``python -m lc2_core.cli ARGS`` = ``lc2 ARGS`` (no console script on PATH needed)."""

import sys

from lc2_core.cli.main import main

sys.exit(main())
