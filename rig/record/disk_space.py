"""Free space for a run's files (run.min_free_mb): what the recorder and `rig up` look at."""

from __future__ import annotations

import os
from pathlib import Path

STOPPED_METADATA = "recorder.stopped"  # the MCAP metadata record of a recording stopped early (a full disk)


def free_bytes(path: Path) -> int:
    """Bytes an unprivileged writer may still use on the file system of `path` (or of its nearest
    existing parent: a run folder not made yet)."""
    while not path.exists() and path != path.parent:
        path = path.parent
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize
