"""Every Python snippet of the README runs as written, in order, in one namespace (as a
reader pastes them into one session), and the shapes its comments state are the real ones."""

import re
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def snippets() -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", README.read_text(), re.M | re.S)


@pytest.mark.slow  # ~85 s: every snippet compiles its own programs (crowd, sweeps, rollouts)
def test_readme_snippets_run_as_written(tmp_path, monkeypatch):
    import jax

    blocks = snippets()
    assert len(blocks) >= 5
    monkeypatch.chdir(tmp_path)  # anything a snippet writes stays out of the tree
    ns: dict = {}
    async_dispatch = jax.config.read("jax_cpu_enable_async_dispatch")
    try:
        for k, code in enumerate(blocks):
            exec(compile(code, f"README.md python block {k + 1}", "exec"), ns)
    finally:
        jax.config.update("jax_cpu_enable_async_dispatch", async_dispatch)
    # the shapes the first block's comments state
    stated = re.search(r"A \((\d+), 2\), b \((\d+),\), mask \((\d+),\)", blocks[0])
    assert stated, "the polytope's shapes are stated in the first block"
    n = int(stated.group(1))
    P = ns["P"]
    assert P.A.shape == (n, 2) and P.b.shape == (n,) and P.mask.shape == (n,)
    assert ns["res"].u.shape == (2,)
    assert np.isfinite(float(ns["traj"].run_time))
