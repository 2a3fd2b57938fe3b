"""Ctrl-C as a request to stop at the next safe point, not a `KeyboardInterrupt` inside XLA.

Why: JAX's waits on XLA (a compilation, a `block_until_ready`) check for signals, so a plain
`KeyboardInterrupt` leaves the main thread while the compilation or execution goes on in
XLA's thread pool. The interpreter then exits and its finalisation destroys the XLA client
under that work: the destructor waits for the orphaned compilation (seconds of delay) and the
compilation then touches the destroyed client (`Fatal Python error: Segmentation fault`).

So within :func:`defer_sigint` (the CLI runs each command in it) the first SIGINT only sets a
flag (and says so on stderr); the long loops call :func:`checkpoint` at points where no XLA
work is in flight (between the chunks of :func:`fscbf.sim.sweep`, after each chunk's results
are on the host; between rollouts; before a result set is moved into place), which raises
:class:`Interrupted`. A second SIGINT gets the default action: the process ends at once
(no clean-up: a result set being moved into place at that instant may leave its hidden
`.partial-*` folder).

Outside :func:`defer_sigint` nothing changes: no handler is installed on import and
:func:`checkpoint` does nothing, so the library behaves as any other in a script or notebook.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator
from typing import Any

__all__ = ["Interrupted", "checkpoint", "defer_sigint"]

_requested = threading.Event()
_depth = [0]  # nesting of `defer_sigint`; only the outermost installs the handler


class Interrupted(KeyboardInterrupt):
    """Raised by :func:`checkpoint` after a Ctrl-C under :func:`defer_sigint`: the work
    stopped between chunks, with nothing running in XLA. A `KeyboardInterrupt`, so that
    `except Exception` does not swallow it."""


def _on_sigint(signum: int, frame: object) -> None:
    _requested.set()
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a second Ctrl-C ends the process at once
    os.write(2, b"\nstopping after the current batch (Ctrl-C again to abort at once)\n")


@contextlib.contextmanager
def defer_sigint() -> Iterator[None]:
    """For the duration of the block, SIGINT asks the next :func:`checkpoint` to raise
    :class:`Interrupted` (the first one; a second one kills the process); the previous
    handler is restored after.

    Does nothing outside the main thread (where no handler can be set), inside another
    `defer_sigint`, or where SIGINT is ignored (a background job stays deaf to it)."""
    if _depth[0] or threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.getsignal(signal.SIGINT)
    if old in (signal.SIG_IGN, None):
        yield
        return
    _requested.clear()
    _depth[0] += 1
    signal.signal(signal.SIGINT, _on_sigint)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
        _depth[0] -= 1
        _requested.clear()


def checkpoint(*pending: Any) -> None:
    """Raise :class:`Interrupted` if a Ctrl-C arrived under :func:`defer_sigint`.

    Call it only where no XLA work is in flight, or name what may still be computing in
    `pending` (pytrees of arrays): they are waited for (`jax.block_until_ready`) before
    raising, so no execution is left running when the interpreter exits."""
    if _requested.is_set():
        if pending:
            import jax

            jax.block_until_ready(pending)
        raise Interrupted
