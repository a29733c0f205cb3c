"""Atomic writes: a writer killed with -9 leaves a staging file, which the next write into
the same folder removes once its writer is gone."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from lc2_core import io as io_mod
from lc2_core.io import STALE_GRACE_S, atomic_write_text, clean_stale_staging

ROOT = Path(__file__).resolve().parents[2]


def _killed_writer(target: Path) -> Path:
    """Run a process that dies by SIGKILL inside ``atomic_open(target)``; its staging file."""
    code = textwrap.dedent(f"""
        import os, signal
        from lc2_core.io import atomic_open
        with atomic_open({str(target)!r}) as fh:
            fh.write("half of it")
            fh.flush()
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=False,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == -9
    (left,) = [p for p in target.parent.iterdir() if p.name.endswith(".tmp")]
    assert left.name.startswith(f".{target.name}.") and left.read_text() == "half of it"
    return left


def _age(path: Path, seconds: float) -> None:
    t = time.time() - seconds
    os.utime(path, (t, t))


def test_kill_9_staging_file_is_removed_by_the_next_write(tmp_path: Path) -> None:
    target = tmp_path / "out" / "state.json"
    left = _killed_writer(target)
    assert not target.exists()  # the old (no) version is intact
    io_mod._cleaned.discard(target.parent)  # as in a new process
    atomic_write_text(target.parent / "other.json", "x")
    assert left.exists()  # younger than the grace period: a writer elsewhere may own it
    _age(left, STALE_GRACE_S + 5)
    io_mod._cleaned.discard(target.parent)
    atomic_write_text(target, "whole")
    assert not left.exists() and target.read_text() == "whole"
    assert sorted(p.name for p in target.parent.iterdir()) == ["other.json", "state.json"]


def test_only_dead_or_very_old_lc2_staging_entries_go(tmp_path: Path) -> None:
    alive = tmp_path / ".a.json.1-abc123.tmp"  # pid 1 is alive
    mine = tmp_path / f".b.json.{os.getpid()}-abc123.tmp"
    other = tmp_path / ".c.json.tmp"  # not lc2's naming
    ancient = tmp_path / ".d.json.1-zzz999.tmp"
    folder = tmp_path / ".db.999999999-q1w2e3.tmp"  # a dead pid's staging folder
    for p in (alive, mine, other, ancient):
        p.write_text("x")
    folder.mkdir()
    (folder / "descriptors.npy").write_text("x")
    for p in (alive, mine, other, folder):
        _age(p, 3600)
    _age(ancient, 3 * 24 * 3600)
    assert sorted(clean_stale_staging(tmp_path)) == sorted([ancient, folder])
    assert alive.exists() and mine.exists() and other.exists()
