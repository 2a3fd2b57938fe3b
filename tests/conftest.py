"""Test configuration: float64 for comparisons against references (the library itself
leaves JAX's global configuration alone), strict rank promotion."""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


def pytest_sessionfinish(session, exitstatus):
    """pysocialforce (a test reference) logs to a stream pytest closes at the end; drop its
    handlers so that JAX's exit-time debug message does not print a logging error."""
    import logging

    for logger in [logging.getLogger(), *logging.Logger.manager.loggerDict.values()]:
        if isinstance(logger, logging.Logger):
            for h in list(logger.handlers):
                logger.removeHandler(h)
