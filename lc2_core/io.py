"""Atomic file writing: a temporary file in the same directory, fsynced, then renamed.

A reader never sees a half-written file, and a crash leaves the previous version intact.

Staging entries (these temporary files, and the staging folders of a new database or
dataset) are named ``.<name>.<pid>-<random>.tmp``. A writer killed with ``-9`` leaves its
entry behind; the next lc2 write into the same folder removes it
(:func:`clean_stale_staging`) once its writer is gone (the pid is not alive, and the entry
is older than :data:`STALE_GRACE_S`), or in any case after :data:`STALE_MAX_AGE_S`.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = [
    "STALE_GRACE_S",
    "STALE_MAX_AGE_S",
    "atomic_open",
    "atomic_save_npy",
    "atomic_save_png",
    "atomic_write_json",
    "atomic_write_text",
    "clean_stale_staging",
    "staging_prefix",
]

#: a staging entry of a dead writer is removed once it is this old (seconds): a writer in
#: another PID namespace (a container sharing the folder) looks dead but keeps its entry
#: fresh while it writes.
STALE_GRACE_S = 60.0
#: any staging entry this old is removed, whatever its pid says (pid reuse).
STALE_MAX_AGE_S = 24 * 3600.0

_STAGING = re.compile(r"^\..+\.(\d+)-[A-Za-z0-9_]+\.tmp$")
_cleaned: set[Path] = set()


def staging_prefix(name: str) -> str:
    """``mkstemp`` / ``mkdtemp`` prefix of a staging entry for ``name`` (with ``.tmp`` as
    suffix): it carries this process' pid so a later run can tell a dead writer's."""
    return f".{name}.{os.getpid()}-"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def clean_stale_staging(directory: str | Path, *, grace_s: float = STALE_GRACE_S,
                        max_age_s: float = STALE_MAX_AGE_S) -> list[Path]:
    """Remove the staging entries that killed lc2 writers left in ``directory``.

    An entry (``.<name>.<pid>-<random>.tmp``, file or folder) goes when its pid is not
    alive and it is older than ``grace_s``, or when it is older than ``max_age_s``. This
    process' own entries are kept. Entries that cannot be removed are left (no error).

    Returns:
        The entries removed.
    """
    directory = Path(directory)
    removed: list[Path] = []
    now = time.time()
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return removed
    for entry in entries:
        m = _STAGING.match(entry.name)
        if m is None or int(m.group(1)) == os.getpid():
            continue
        try:
            age = now - entry.stat(follow_symlinks=False).st_mtime
        except OSError:
            continue
        if age <= max_age_s and (age <= grace_s or _pid_alive(int(m.group(1)))):
            continue
        path = Path(entry.path)
        if entry.is_dir(follow_symlinks=False):
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
        if not os.path.lexists(path):
            removed.append(path)
    return removed


@contextmanager
def atomic_open(path: str | Path, mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary sibling of ``path``; on success it replaces ``path``, else vanishes.

    The first write into a folder in a process also removes the staging files of killed
    writers there (:func:`clean_stale_staging`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.parent not in _cleaned:  # once per folder and process: a folder of 10k files
        _cleaned.add(path.parent)    # must not be listed 10k times
        clean_stale_staging(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=staging_prefix(path.name), suffix=".tmp",
                               dir=path.parent)
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write text atomically."""
    with atomic_open(path, "w") as fh:
        fh.write(text)


def atomic_write_json(path: str | Path, data: Any) -> None:
    """Write JSON (indented, sorted keys) atomically."""
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def atomic_save_png(path: str | Path, fig: Any, dpi: int = 110, **savefig: Any) -> Path:
    """Save a matplotlib figure as PNG atomically, then close it (``savefig`` keywords such
    as ``bbox_inches`` pass through). Returns the path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=dpi, **savefig)
    plt.close(fig)
    return path


def atomic_save_npy(path: str | Path, array: np.ndarray) -> None:
    """Save one array as ``.npy`` atomically (loadable with ``allow_pickle=False``)."""
    arr = np.asarray(array)
    if arr.dtype.hasobject:
        raise TypeError("object arrays cannot be stored without pickling")
    with atomic_open(path, "wb") as fh:
        np.save(fh, arr, allow_pickle=False)
