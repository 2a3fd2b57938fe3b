"""docs/tutorial.ipynb: committed without outputs (checked on its JSON, no Jupyter needed),
and, in `make test-all`, executed top to bottom in a fresh kernel: no error, no Python
warning printed, an image from every cell that shows a figure."""

import ast
import json
import re
import time
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "docs" / "tutorial.ipynb"


def load() -> dict:
    return json.loads(NOTEBOOK.read_text(encoding="utf-8"))


def source(cell: dict) -> str:
    src = cell["source"]
    return src if isinstance(src, str) else "".join(src)


def code_cells(nb: dict) -> list[dict]:
    return [c for c in nb["cells"] if c["cell_type"] == "code"]


def test_tutorial_is_committed_without_outputs():
    nb = load()
    assert nb["nbformat"] == 4
    assert nb["metadata"]["kernelspec"]["name"] == "python3"
    assert set(nb["metadata"]) <= {"kernelspec", "language_info"}, "strip the metadata"
    cells = code_cells(nb)
    assert cells, "the tutorial has no code"
    for i, cell in enumerate(cells):
        first = source(cell).splitlines()[0] if source(cell) else ""
        assert cell["outputs"] == [], f"code cell {i} ({first!r}) has outputs: strip them"
        assert cell["execution_count"] is None, f"code cell {i} ({first!r}) has a count"
        assert "execution" not in cell.get("metadata", {}), f"code cell {i}: timing metadata"
    for cell in nb["cells"]:
        assert "attachments" not in cell, "no attachments in the committed notebook"


def test_tutorial_code_parses():
    """Every code cell is valid Python once IPython's magics (`%...`) are left out."""
    for i, cell in enumerate(code_cells(load())):
        text = "\n".join(
            "" if line.lstrip().startswith("%") else line for line in source(cell).splitlines()
        )
        ast.parse(text, filename=f"tutorial.ipynb, code cell {i}")


@pytest.mark.slow  # compiles two rollouts and two sweeps in a fresh kernel, ~1-2 min
def test_tutorial_executes_with_a_figure_per_plot(tmp_path):
    # fscbf[test-all] installs them: a missing one fails here rather than skipping
    import ipykernel  # noqa: F401  (the python3 kernel)
    import nbclient
    import nbformat

    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=600,  # per cell
        kernel_name="python3",  # ipykernel's own spec: this interpreter
        resources={"metadata": {"path": str(tmp_path)}},  # the kernel's working directory
    )
    start = time.monotonic()
    client.execute()  # raises CellExecutionError, naming the cell, on any error
    elapsed = time.monotonic() - start
    plots = 0
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        outputs = cell.outputs
        assert not [o for o in outputs if o.output_type == "error"], f"code cell {i} errored"
        for o in outputs:
            if o.output_type == "stream" and o.name == "stderr":
                assert not re.search(r"\w+Warning: ", o.text), f"code cell {i} warned: {o.text}"
        if "plt.show()" in cell.source:
            plots += 1
            images = [o for o in outputs if "image/png" in o.get("data", {})]
            assert images, f"code cell {i} shows a figure but has no image output"
    assert plots >= 6, f"only {plots} figure cells"
    print(f"the tutorial ran in {elapsed:.0f} s")
