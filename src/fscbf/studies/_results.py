"""Result files are written whole or not at all."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def write_all(files: dict[Path, str]) -> None:
    """Write a set of text files: every text is complete before any file is touched, each
    goes to a unique temporary beside its target (flushed to disk), and only when all of
    them are written are they renamed into place. A failure before the renames leaves the
    old files as they were; each file is always whole."""
    tmps: dict[Path, Path] = {}
    try:
        for path, text in files.items():
            fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
            with os.fdopen(fd, "w") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            tmps[path] = Path(name)
    except BaseException:
        for tmp in tmps.values():
            tmp.unlink(missing_ok=True)
        raise
    for path, tmp in tmps.items():
        os.replace(tmp, path)
