"""Ctrl-C: a stop between batches, "interrupted; nothing written", exit code 130, no crash.

A `KeyboardInterrupt` raised while JAX waited on XLA used to leave a compilation running
in XLA's thread pool; the interpreter's exit then destroyed the client under it (a
segmentation fault, seconds late). Now SIGINT only sets a flag that the loops check
between chunks (`fscbf._interrupt`)."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time

import pytest

from fscbf._interrupt import Interrupted, checkpoint, defer_sigint
from fscbf.studies._results import result_set, write_text

main_thread_only = pytest.mark.skipif(
    threading.current_thread() is not threading.main_thread(),
    reason="signal handlers can only be set in the main thread",
)


@pytest.fixture(autouse=True)
def _sigint_is_python_s():
    """A suite started in the background (`make test &`, nohup) inherits SIGINT ignored,
    which `defer_sigint` leaves alone on purpose; these tests need Python's own handler."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, before)


def _sigint_self() -> None:
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.05)  # the Python-level handler runs at the next bytecode boundary


def test_outside_defer_sigint_nothing_changes() -> None:
    before = signal.getsignal(signal.SIGINT)
    checkpoint()  # a no-op
    import fscbf.cli  # noqa: F401  (importing installs no handler)

    assert signal.getsignal(signal.SIGINT) is before


@main_thread_only
def test_an_ignored_sigint_stays_ignored() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a background job's (the fixture restores)
    with defer_sigint():
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        checkpoint()  # nothing requested: a no-op
    assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN


@main_thread_only
def test_a_sigint_is_raised_at_the_next_checkpoint_and_the_handler_restored() -> None:
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(Interrupted), defer_sigint():
        assert signal.getsignal(signal.SIGINT) is not before
        checkpoint()
        _sigint_self()  # no exception here: only the flag is set
        # a second Ctrl-C would end the process at once
        assert signal.getsignal(signal.SIGINT) is signal.SIG_DFL
        checkpoint()
    assert signal.getsignal(signal.SIGINT) is before
    checkpoint()  # the request ended with the block
    with defer_sigint():
        checkpoint()


@main_thread_only
def test_an_interrupted_result_set_leaves_the_previous_one(tmp_path) -> None:
    (tmp_path / "a.json").write_text("old a")
    with pytest.raises(Interrupted), defer_sigint(), result_set(tmp_path) as stage:
        write_text(stage / "a.json", "new a")
        write_text(stage / "b.md", "new b")
        _sigint_self()  # arrives before the files are moved into place
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]
    assert (tmp_path / "a.json").read_text() == "old a"


# the CLI in a child process; every finished batch of a sweep says so on stderr, so the test
# knows when compilation is over and batches are running
CHILD = """
import signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)  # even if pytest ignores SIGINT
from fscbf.studies import table1
real, count = table1.sweep, [0]
def traced(*args, **kwargs):
    count[0] += 1
    k = count[0]
    kwargs["progress"] = lambda i, n: print(f"sweep {k} batch {i}/{n}", file=sys.stderr, flush=True)
    return real(*args, **kwargs)
table1.sweep = traced
from fscbf.cli import app
sys.argv[0] = "fscbf"
app()
"""


@pytest.mark.slow  # a fresh process compiles table1's sweeps, ~30 s
def test_ctrl_c_stops_table1_between_batches(tmp_path) -> None:
    out = tmp_path / "table1"
    out.mkdir()
    (out / "table1.json").write_text("previous result")
    args = ["crowd", "table1", "--out", str(out), "--samples", "64", "--chunk", "8"]
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, *args, "--method", "chebyshev"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONFAULTHANDLER": "1"},
    )
    lines: queue.Queue[str | None] = queue.Queue()

    def read() -> None:
        for line in proc.stderr:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=read, daemon=True).start()
    seen: list[str] = []
    try:
        # sweep 2 is the first FS-CBF-QP one: once a batch of it is done, everything is
        # compiled (the other alpha_V and scenes reuse it) and only batches are left
        deadline = time.monotonic() + 120
        while not any(s.startswith("sweep 2 batch") for s in seen):
            line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
            assert line is not None, "".join(seen)
            seen.append(line)
        start = time.monotonic()
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=15)
        took = time.monotonic() - start
    finally:
        proc.kill()
        proc.wait()
    while (line := lines.get(timeout=5)) is not None:
        seen.append(line)
    proc.stderr.close()
    err = "".join(seen)
    assert rc == 130, err
    assert took < 5, (took, err)
    assert "interrupted; nothing written" in err
    for bad in ("Fatal Python error", "Segmentation fault", "Traceback", "sweep 12 batch 64"):
        assert bad not in err, err
    # no .partial-* left; the finished batches wait in .chunks for `--resume`
    assert sorted(p.name for p in out.iterdir()) == [".chunks", "table1.json"]
    assert (out / "table1.json").read_text() == "previous result"
    kept = sorted(p.relative_to(out / ".chunks") for p in (out / ".chunks").rglob("*.npz"))
    assert len(kept) >= 9 and str(kept[0]) == "scene-1/cbf-qp/chunk-00000.npz", kept
    assert not list(out.rglob(".tmp-*"))
