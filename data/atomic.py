"""Atomic file writes shared by the capture writers, reports and training logs: a temporary file, then a rename.

A reader never sees a half-written file: it sees the old content or the complete new one (`os.replace`
is atomic on one file system, so the temporary file lives in the target's folder).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = False) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename.

    The parent folder is created. fsync: flush the file to disk before the rename (for files that must
    survive a crash, such as a run's config; off for the many small files of a capture). On any failure
    the temporary file is removed and ``path`` keeps its previous content.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
