"""``make demo``: the main end-to-end job on the embedded default data.

Until the synthetic town, encoders and nodes land, the demo runs the end-to-end path that
exists: the real Ouster OS1-128 scans and the real KITTI frame in ``../shared/data/real``
(when present) through the projection, writing range-image PNGs and printing real numbers.
"""

from __future__ import annotations

import sys
from pathlib import Path

from lc2_core.cli.main import main as cli_main

__all__ = ["main"]

REAL = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "real"
OUT = Path("out") / "demo"


def main() -> int:
    """Project the real scans that are available; return the CLI's exit status."""
    ouster = sorted((REAL / "ouster_os1_128").glob("*.npz"))
    if not ouster:
        print(f"demo: no real scans under {REAL}; nothing to run yet", file=sys.stderr)
        return 1
    rc = cli_main(["project", *map(str, ouster), "--sensor-json",
                   str(REAL / "ouster_os1_128" / "os1_128_sensor.json"), "--out", str(OUT)])
    print(f"demo: range images written under {OUT.resolve()}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
