import json

from typer.testing import CliRunner

import fscbf
from fscbf.cli import app

runner = CliRunner()


def test_help_and_version():
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0 and "demo" in res.output
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and fscbf.__version__ in res.output


def test_demo_writes_figure_and_summary(tmp_path):
    res = runner.invoke(app, ["demo", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    png = tmp_path / "trajectory.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["steps_solved"] == summary["steps"]
    assert summary["min_barrier_value"] >= 0
