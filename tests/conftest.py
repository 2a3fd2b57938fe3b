"""Test configuration: float64 for comparisons against references (the library itself
leaves JAX's global configuration alone), strict rank promotion, JAX's persistent
compilation cache in the checkout, and the two tiers (`make test`, `make test-all`)."""

import os
from pathlib import Path

import jax
import pytest
from helpers import FULL

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

#: JAX's persistent compilation cache for the suite: in the checkout (git-ignored), so a
#: second `make test` loads every program the first one compiled; a fresh clone (CI)
#: starts empty. `make clean-cache` removes it; `FSCBF_TEST_CACHE=0` turns it off.
CACHE = Path(__file__).resolve().parents[1] / ".pytest_cache" / "fscbf-jax"


def _persistent_cache() -> None:
    if os.environ.get("FSCBF_TEST_CACHE", "1") == "0":
        os.environ["FSCBF_NO_CACHE"] = "1"  # nor the CLI's own cache, run in this process
        return
    settings = {
        "jax_compilation_cache_dir": str(CACHE),
        # every program, however quick to compile: most of the suite's are small
        "jax_persistent_cache_min_compile_time_secs": 0.0,
        "jax_persistent_cache_min_entry_size_bytes": 0,
    }
    for name, value in settings.items():
        jax.config.update(name, value)
        # the processes the tests start (CLI runs, examples, run_in_child) share the cache
        os.environ[name.upper()] = str(value)


_persistent_cache()


def _quick_compiles() -> None:
    """The default tier compiles with XLA's CPU backend at optimisation level 0: the same
    programs (HLO), ~20 % less compile time for a rollout, slower runs of what are short
    runs. `make test-all` (FSCBF_TEST_ALL) compiles as users do, at the default level."""
    if os.environ.get(FULL) or "xla_backend_optimization_level" in os.environ.get("XLA_FLAGS", ""):
        return
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = f"{flags} --xla_backend_optimization_level=0".strip()


_quick_compiles()


def _map_limit() -> int | None:
    """A quarter of the kernel's limit on a process's memory mappings (Linux only)."""
    try:
        return int(Path("/proc/sys/vm/max_map_count").read_text()) // 4
    except (OSError, ValueError):
        return None


MAP_LIMIT = _map_limit()


def _mappings() -> int:
    with open("/proc/self/maps", "rb") as f:
        return sum(1 for _ in f)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after a test module once the worker holds many.

    Late in long runs XLA's CPU compiler segfaulted (`backend_compile_and_load`) in
    whatever test came then (test_warm_start, test_sim), never alone; every executable
    holds memory mappings, which the kernel caps per process (`vm.max_map_count`, 65530
    here). Clearing after every module kept a worker under 13,000 mappings in the whole
    suite but made every module compile its programs again, eager ones included; so the
    compiled programs are shared across modules until a quarter of the cap (where
    /proc is missing, they are dropped after every module, as before).

    Why it stays now that the library is bounded (issue 27: a new gain, Python float or
    array, is no new program; tests/test_long_process.py): the suite compiles thousands of
    distinct programs on purpose (every volume method x dimension x dtype x static option,
    scene sizes, a fresh `Barrier(fn)` or nominal function per test), and JAX keeps each
    jitted function's executables while the function lives (module-level ones for ever,
    up to 8192 per cache). A process that compiles that many different programs needs
    this whatever the library does; one that builds many filters of one structure does
    not."""
    yield
    if MAP_LIMIT is None or _mappings() > MAP_LIMIT:
        jax.clear_caches()


def pytest_sessionfinish(session, exitstatus):
    """pysocialforce (a test reference) logs to a stream pytest closes at the end; drop its
    handlers so that JAX's exit-time debug message does not print a logging error."""
    import logging

    for logger in [logging.getLogger(), *logging.Logger.manager.loggerDict.values()]:
        if isinstance(logger, logging.Logger):
            for h in list(logger.handlers):
                logger.removeHandler(h)
