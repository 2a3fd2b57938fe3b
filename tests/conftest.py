"""Test configuration: float64 for comparisons against references (the library itself
leaves JAX's global configuration alone), strict rank promotion, and JAX's persistent
compilation cache only on request (:func:`pytest_configure`)."""

import os

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


def pytest_configure(config):
    """`FSCBF_TEST_CACHE=1` keeps compiled programs in `.pytest_cache/fscbf-jax` for the
    next run (tests/test_crowd.py + test_sweep.py on 2 workers: 51 s, then 15 s). Off by
    default: a first run gains nothing (the two xdist workers compile the same programs at
    the same time; 57-61 s against 51 s, within this machine's noise) and CI starts cold.
    Either way the CLI tests run in this process must not fill the user's cache."""
    if os.environ.get("FSCBF_TEST_CACHE", "") in ("", "0"):
        os.environ["FSCBF_NO_CACHE"] = "1"
        return
    path = config.rootpath / ".pytest_cache" / "fscbf-jax"
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def pytest_sessionfinish(session, exitstatus):
    """pysocialforce (a test reference) logs to a stream pytest closes at the end; drop its
    handlers so that JAX's exit-time debug message does not print a logging error."""
    import logging

    for logger in [logging.getLogger(), *logging.Logger.manager.loggerDict.values()]:
        if isinstance(logger, logging.Logger):
            for h in list(logger.handlers):
                logger.removeHandler(h)


import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module. A long-lived xdist worker
    compiles thousands of programs; late in full runs XLA's CPU compiler segfaulted in
    `backend_compile_and_load` in whatever test came then (test_warm_start, test_sim),
    never alone. Each executable holds memory mappings (vm.max_map_count is 65530 here);
    releasing them between modules keeps a worker's footprint that of one module."""
    yield
    jax.clear_caches()
