"""`fscbf bench`: the report's schema, its ratios, and refusals. (The suite itself runs in
CI as `fscbf bench --quick`; here one small entry.)"""

import json

import jax
import pytest

from fscbf import bench


@pytest.mark.slow
def test_report_schema_and_ratios(tmp_path) -> None:
    before = dict(jax.config.values)
    report = bench.run(quick=True, only=("cbf_qp_step",))
    # the suite's JAX settings are undone afterwards
    assert jax.config.values["jax_enable_x64"] == before["jax_enable_x64"]
    assert (
        jax.config.values["jax_cpu_enable_async_dispatch"]
        == before["jax_cpu_enable_async_dispatch"]
    )
    m = report["machine"]
    assert {"cpu", "cores", "jax", "backend", "precision"} <= set(m)
    assert m["precision"] == "float64"
    names = [(r["name"], r["reference"]) for r in report["results"]]
    assert names == [("cbf_qp_step", "cvxpy+osqp"), ("cbf_qp_step", "daqp")]
    for r in report["results"]:
        assert {"name", "ours_us", "reference", "reference_us", "ratio"} <= set(r)
        assert r["ours_us"] > 0 and r["reference_us"] > 0
        assert r["ratio"] == pytest.approx(r["reference_us"] / r["ours_us"])
        assert r["agreement"]["max_abs_du_daqp"] < 1e-6
    path = tmp_path / "out" / "bench.json"
    bench.write_json(report, path)
    assert json.loads(path.read_text()) == json.loads(json.dumps(report))
    assert [p.name for p in path.parent.iterdir()] == ["bench.json"]  # no partial file left


def test_unknown_entry_and_precision_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown benchmark"):
        bench.run(only=("nope",))
    with pytest.raises(ValueError, match="`precision`"):
        bench.run(precision="float16")


def test_cli_refuses_an_unknown_entry_before_running() -> None:
    from typer.testing import CliRunner

    from fscbf.cli import app

    res = CliRunner().invoke(app, ["--no-cache", "bench", "--only", "nope"])
    assert res.exit_code == 2 and "unknown benchmark" in res.output
    res = CliRunner().invoke(app, ["bench", "--precision", "float16"])
    assert res.exit_code == 2 and "float16" in res.output
