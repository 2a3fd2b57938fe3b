"""Test modules that run in a pytest of their own (tests/helpers.py: run_in_child)."""

from pathlib import Path

import pytest
from helpers import run_in_child

HERE = Path(__file__).resolve().parent


@pytest.mark.slow  # 100 s of compiling: the warm starts of the QP, the LP and the ellipsoid
def test_warm_start_in_a_process_of_its_own():
    run_in_child(str(HERE / "test_warm_start.py"), timeout=900)
