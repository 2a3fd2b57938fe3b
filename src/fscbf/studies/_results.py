"""Result sets are written whole or not at all.

Every study command writes its files (figures, JSON, CSV, GIFs) through :func:`result_set`:
into a fresh hidden folder inside the output folder, and only when the command has written
all of them are they renamed into place, one `os.replace` each. A run that fails or is
interrupted before that point leaves the previous set as it was and no temporaries behind
(the staging folder is removed whatever exception passes, `KeyboardInterrupt` and
:class:`~fscbf._interrupt.Interrupted` included; a Ctrl-C under the CLI's
:func:`~fscbf._interrupt.defer_sigint` that arrives before the files are moved stops the
set there).
Files are created with plain `open`, so they get the user's umask permissions (not
`mkstemp`'s 0600).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from .._interrupt import checkpoint

__all__ = ["check_out", "result_set", "write_text"]


def check_out(out: str | os.PathLike, create: bool = True) -> Path:
    """`out` as a folder that can be written to, or a `ValueError` naming it and why.

    With `create` the folder (and its parents) is made and a file is written and removed
    in it; without, nothing is made: the nearest existing ancestor must be a folder this
    process may write (the check before any computing)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"output folder {str(out)!r} is an existing file, not a folder")
    if not create:
        base = out
        while not base.exists() and base != base.parent:
            base = base.parent
        if not base.is_dir():
            raise ValueError(f"output folder {str(out)!r}: {str(base)!r} is not a folder")
        if not os.access(base, os.W_OK | os.X_OK):
            raise ValueError(f"output folder {str(out)!r} cannot be written ({str(base)!r})")
        return out
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as e:
        raise ValueError(
            f"output folder {str(out)!r} cannot be written: {e.strerror or e}"
        ) from None
    return out


@contextlib.contextmanager
def result_set(out: str | os.PathLike) -> Iterator[Path]:
    """A staging folder for one result set in `out` (checked by :func:`check_out`).

    Write every file of the set into the yielded folder under its final name; when the
    block ends without an exception each is moved to `out` (replacing a file of the same
    name), and the staging folder is removed either way. A pending Ctrl-C (see
    :func:`fscbf._interrupt.checkpoint`) stops it on entry or before the files are moved."""
    out = check_out(out)
    checkpoint()
    stage = Path(tempfile.mkdtemp(dir=out, prefix=".partial-"))
    try:
        yield stage
        checkpoint()
        for f in sorted(stage.iterdir()):
            if f.is_file():
                os.replace(f, out / f.name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def write_text(path: Path, text: str) -> None:
    """Write `text` to `path` and flush it to disk."""
    with open(path, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
