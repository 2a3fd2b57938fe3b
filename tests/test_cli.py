import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

import fscbf
from fscbf.cli import app

runner = CliRunner()


def test_help_and_version():
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0 and "demo" in res.output and "crowd" in res.output
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and fscbf.__version__ in res.output


@pytest.mark.slow
def test_three_circles_writes_figure_and_summary(tmp_path):
    res = runner.invoke(app, ["three-circles", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    png = tmp_path / "trajectory.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["steps_solved"] == summary["steps"]
    assert summary["min_barrier_value"] >= 0


def _crowd_run(out, *extra):
    return runner.invoke(
        app,
        ["crowd", "run", "--out", str(out), "--dt", "0.03", "--method", "chebyshev",
         "--time", "0.3", "--time", "1.2", *extra],
    )  # fmt: skip


@pytest.mark.parametrize(
    "controller", [pytest.param("both", marks=pytest.mark.slow), "cbf-qp"]
)  # one rollout to compile in the default tier (the CBF-QP's: the quickest), two in test-all
def test_crowd_run_writes_figures_and_summary(tmp_path, controller):
    res = _crowd_run(tmp_path, "--no-animate", "--controller", controller)
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "summary.json").read_text())
    want = {"cbf-qp", "fs-cbf-qp"} if controller == "both" else {controller}
    assert set(summary["controllers"]) == want
    for name in ("paths.png", "polygons.png", "volume.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob("*.gif"))
    for d in summary["controllers"].values():
        assert 0 < d["run_time_s"] <= 7.0
        # safe while it ran: every barrier >= 0 up to the first infeasible step
        assert d["min_barrier_value"] >= -1e-6


@pytest.mark.slow
def test_crowd_run_writes_animations(tmp_path):
    res = _crowd_run(tmp_path)
    assert res.exit_code == 0, res.output
    for name in ("crowd_cbf-qp.gif", "crowd_fs-cbf-qp.gif"):
        assert (tmp_path / name).read_bytes()[:6] == b"GIF89a"


@pytest.mark.slow
def test_crowd_table1_end_to_end_and_reproducible(tmp_path):
    # dt 0.1, 2 samples: the sweeps test_crowd's table1 compiles (the persistent cache)
    args = ["crowd", "table1", "--samples", "2", "--seed", "5", "--dt", "0.1"]
    res = runner.invoke(app, [*args, "--out", str(tmp_path / "a"), "--method", "chebyshev"])
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "a" / "table1.json").read_text())
    assert data["seed"] == 5 and data["samples"] == 2 and data["dt"] == 0.1
    assert data["volume_method"] == "chebyshev"
    assert [s["scene"] for s in data["scenes"]] == [1, 2, 3]
    for s in data["scenes"]:
        assert s["cbf-qp"]["n"] == 2 and s["stream"] == [5, s["scene"]]
        assert [f["alpha_v"] for f in s["fs-cbf-qp"]] == [0.8, 1.0, 2.0]
        for f in [s["cbf-qp"], *s["fs-cbf-qp"]]:
            assert 0 < f["mean"] <= 7.0
    with (tmp_path / "a" / "samples.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * 2 * 4
    # the same draws for every controller of a scene
    cols = ("px", "py", "v", "k_x", "k_v")
    first = {
        (r["scene"], r["sample"]): [r[c] for c in cols] for r in rows if r["controller"] == "cbf-qp"
    }
    assert all(first[(r["scene"], r["sample"])] == [r[c] for c in cols] for r in rows)
    assert all(r["end"] in {"horizon", "INFEASIBLE", "NOT_CONVERGED", "BAD_INPUT"} for r in rows)
    md = (tmp_path / "a" / "table1.md").read_text()
    assert "| scene | T1 (CBF-QP)" in md and "[1.67]" in md  # next to the paper's numbers
    res = runner.invoke(app, [*args, "--out", str(tmp_path / "b"), "--method", "chebyshev"])
    assert res.exit_code == 0, res.output
    again = json.loads((tmp_path / "b" / "table1.json").read_text())
    assert again["scenes"] == data["scenes"]
    assert (tmp_path / "a" / "samples.csv").read_text() == (
        tmp_path / "b" / "samples.csv"
    ).read_text()


def test_crowd_run_rejects_a_bad_controller(tmp_path):
    res = runner.invoke(app, ["crowd", "run", "--out", str(tmp_path), "--controller", "mpc"])
    assert res.exit_code != 0
    assert "--controller" in res.output


def test_a_broken_scenario_is_refused_before_computing(tmp_path):
    bad = tmp_path / "crowd.toml"
    from fscbf.studies import CrowdScenario

    text = CrowdScenario.DEFAULT.read_text().replace("alpha_v = 1.0", "alpha_vv = 1.0")
    bad.write_text(text)
    for cmd in (["crowd", "run"], ["crowd", "table1"], ["crowd", "kv-sweep"]):
        res = runner.invoke(app, [*cmd, "--out", str(tmp_path / "o"), "--scenario", str(bad)])
        assert res.exit_code != 0
        assert "fs.alpha_vv" in res.output and "alpha_v" in res.output
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["crowd", "run", "--dt", "10"], "--dt"),
        (["crowd", "run", "--dt", "0"], "--dt"),
        (["crowd", "run", "--dt", "nan"], "--dt"),
        (["crowd", "run", "--seed", "-1", "--table-scene", "1"], "--seed"),
        (["crowd", "run", "--table-scene", "7"], "--table-scene"),
        (["crowd", "run", "--time", "-1"], "--time"),
        (["crowd", "run", "--time", "8"], "--time"),
        (["crowd", "run", "--method", "nonsense"], "--method"),
        (["crowd", "run", "--alpha-v", "-1"], "--alpha-v"),
        (["crowd", "run", "--k-v", "inf"], "--k-v"),
        (["crowd", "run", "--scenario", "/nonexistent.toml"], "--scenario"),
        (["crowd", "table1", "--method", "nonsense"], "--method"),
        (["crowd", "table1", "--dt", "10"], "--dt"),
        (["crowd", "table1", "--seed", "-1"], "--seed"),
        (["crowd", "kv-sweep", "--k-v", "-1"], "--k-v"),
        (["crowd", "table1", "--rows", "nonsense"], "--rows"),
        (["crowd", "run", "--rows", "prototype-nonsense"], "--rows"),
        (["crowd", "ablation", "--variant", "exact", "--variant", "bogus"], "--variant"),
        (["crowd", "ablation", "--samples", "0"], "--samples"),
        (["hospital", "run", "--dt", "1", "--horizon", "0.5"], "--dt"),
        (["hospital", "run", "--humans", "0"], "--humans"),
        (["hospital", "compare", "--runs", "0"], "--runs"),
        (["crowd", "table1", "--backend", "dask"], "--backend"),
        (["crowd", "table1", "--address", "ray://head:10001"], "--address"),
        (["hospital", "compare", "--backend", "dask"], "--backend"),
        (["hospital", "compare", "--address", "ray://head:10001"], "--address"),
    ],
)
def test_bad_options_are_named_before_computing(tmp_path, args, names):
    out = tmp_path / "out"
    res = runner.invoke(app, [*args, "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert names in res.output and "Traceback" not in res.output
    assert not out.exists()  # refused before anything was made


def test_a_bad_output_folder_is_named(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    for cmd in (["three-circles"], ["crowd", "run"], ["hospital", "run"]):
        res = runner.invoke(app, [*cmd, "--out", str(f)])
        assert res.exit_code == 2 and "existing file" in res.output, res.output


@pytest.mark.slow  # another set of sweeps (the prototype's rows), ~25 s
def test_crowd_ablation_writes_both_files(tmp_path):
    """One variant on 2 samples (the exact rows run in every table1 test): every scene
    with T1, T2 and both intrusion rates; the variant records its switches."""
    out = tmp_path / "abl"
    res = runner.invoke(
        app,
        [
            "crowd", "ablation", "--samples", "2", "--dt", "0.1", "--method", "chebyshev",
            "--variant", "prototype-humans_first", "--out", str(out),
        ],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    data = json.loads((out / "ablation.json").read_text())
    assert list(data["variants"]) == ["prototype-humans_first"]
    proto = data["variants"]["prototype-humans_first"]["choices"]
    assert proto == {
        "human_motion": True,
        "half_term": True,
        "frozen_zones": True,
        "humans_first": False,
    }
    for v in data["variants"].values():
        assert [s["scene"] for s in v["scenes"]] == [1, 2, 3]
        for s in v["scenes"]:
            for c in (s["cbf-qp"], s["fs-cbf-qp"]):
                assert c["n"] == 2 and 0.0 <= c["intrusion_rate"] <= 1.0
                assert c["min_distance_humans"]["min"] <= c["min_distance_humans"]["mean"]
    md = (out / "ablation.md").read_text()
    assert "| prototype-humans_first | 1 |" in md and "not safe" in md


def _table1(out, *extra):
    return ["crowd", "table1", "--samples", "3", "--chunk", "2", "--dt", "0.1",
            "--method", "chebyshev", "--out", str(out), *extra]  # fmt: skip


@pytest.mark.slow  # two and a half table1 runs, ~25 s
def test_crowd_table1_resumes_an_interrupted_run(tmp_path, monkeypatch):
    """Interrupted in its third sweep, `table1` leaves the finished batches in
    `OUT/.chunks` and no table; `--resume` runs only the others and writes what an
    uninterrupted run writes, then removes the folder."""
    from fscbf._interrupt import Interrupted
    from fscbf.sim import _sweep as sweep_module
    from fscbf.studies import table1

    ref = runner.invoke(app, _table1(tmp_path / "ref"))
    assert ref.exit_code == 0, ref.output
    assert not (tmp_path / "ref" / ".chunks").exists()
    real, count = table1.sweep, [0]

    def stop_in_the_third(*args, **kwargs):
        count[0] += 1
        if count[0] == 3:
            kwargs["progress"] = lambda done, total: (_ for _ in ()).throw(Interrupted)
        return real(*args, **kwargs)

    out = tmp_path / "run"
    monkeypatch.setattr(table1, "sweep", stop_in_the_third)
    res = runner.invoke(app, _table1(out))
    assert res.exit_code == 130 and "interrupted; nothing written" in res.output, res.output
    kept = sorted(str(p.relative_to(out / ".chunks")) for p in (out / ".chunks").rglob("*.npz"))
    assert kept == [
        "scene-1/cbf-qp/chunk-00000.npz",
        "scene-1/cbf-qp/chunk-00001.npz",
        "scene-1/fs-cbf-qp-0.8/chunk-00000.npz",
        "scene-1/fs-cbf-qp-0.8/chunk-00001.npz",
        "scene-1/fs-cbf-qp-1.0/chunk-00000.npz",
    ]
    assert sorted(p.name for p in out.iterdir()) == [".chunks"]

    monkeypatch.setattr(table1, "sweep", real)
    ran, block = [], sweep_module._run_block
    monkeypatch.setattr(sweep_module, "_run_block", lambda *a: ran.append(1) or block(*a))
    res = runner.invoke(app, [*_table1(out), "--resume"])
    assert res.exit_code == 0, res.output
    assert len(ran) == 3 * 4 * 2 - len(kept)
    assert (out / "samples.csv").read_text() == (tmp_path / "ref" / "samples.csv").read_text()
    got, want = (json.loads((d / "table1.json").read_text()) for d in (out, tmp_path / "ref"))
    assert got["scenes"] == want["scenes"]
    assert sorted(p.name for p in out.iterdir()) == ["samples.csv", "table1.json", "table1.md"]


def _fscbf(*args, env):
    cmd = [
        sys.executable,
        "-c",
        "import sys; from fscbf.cli import app; sys.argv[0] = 'fscbf'; app()",
    ]
    done = subprocess.run([*cmd, *map(str, args)], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


@pytest.mark.slow  # three fresh processes, ~20 s
def test_the_compilation_cache_is_filled_once_then_read(tmp_path):
    """A second process compiles nothing new (every program comes from the cache, so no
    entry is added) and gets the same numbers; `--no-cache` and FSCBF_NO_CACHE=1 write
    nothing."""
    cache = tmp_path / "cache"
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("FSCBF_NO_CACHE", "JAX_COMPILATION_CACHE_DIR")
    }
    env["FSCBF_CACHE_DIR"] = str(cache)
    _fscbf("three-circles", "--out", tmp_path / "a", env=env)  # the quickest to compile
    entries = sorted(p.name for p in cache.iterdir())
    assert len(entries) >= 2  # the rollout and its figure's numbers at least
    _fscbf("three-circles", "--out", tmp_path / "b", env=env)
    assert sorted(p.name for p in cache.iterdir()) == entries
    a, b = (json.loads((tmp_path / d / "summary.json").read_text()) for d in "ab")
    for k in ("rollout_wall_s_incl_compile", "figure"):  # times and paths differ
        del a[k], b[k]
    assert a == b and a["steps_solved"] == 500
    _fscbf("--no-cache", "three-circles", "--out", tmp_path / "c",
           env={**env, "FSCBF_CACHE_DIR": str(tmp_path / "off")})  # fmt: skip
    assert (tmp_path / "c" / "summary.json").exists() and not (tmp_path / "off").exists()


def test_where_the_cache_goes_and_how_it_is_turned_off(tmp_path, monkeypatch):
    import jax

    from fscbf import cli

    monkeypatch.delenv("FSCBF_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cli.cache_dir() == tmp_path / "xdg" / "fscbf" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cli.cache_dir() == tmp_path / "home" / ".cache" / "fscbf" / "jax"
    monkeypatch.setenv("FSCBF_CACHE_DIR", str(tmp_path / "mine"))
    assert cli.cache_dir() == tmp_path / "mine"
    before = jax.config.jax_compilation_cache_dir
    monkeypatch.setenv("FSCBF_NO_CACHE", "1")
    cli._compilation_cache(True)  # the environment turns it off: JAX left alone
    monkeypatch.setenv("FSCBF_NO_CACHE", "0")
    cli._compilation_cache(False)  # so does --no-cache
    assert jax.config.jax_compilation_cache_dir == before


def _commands(group, path=()):
    # (typer vendors its own click: duck-typed)
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):
            yield from _commands(cmd, (*path, name))
        else:
            yield (*path, name), cmd


def test_every_option_explains_itself():
    """Every option of every command has help text and shows a default (a value, or
    what it falls back to, e.g. the scenario's), closed sets are choices, and no help
    shows a Python type as a placeholder."""
    import typer

    from fscbf.cli import app

    runner = CliRunner()
    root = typer.main.get_command(app)
    seen = 0
    for path, cmd in _commands(root):
        for p in cmd.params:
            if p.param_type_name != "option" or p.name == "help":
                continue
            where = f"fscbf {' '.join(path)} {p.opts[0]}"
            assert p.help, f"{where} has no help"
            if not p.is_flag and p.default is None and not p.required:
                says = isinstance(p.show_default, str) or "default" in p.help.lower()
                assert says, f"{where} shows no default"
            seen += 1
        res = runner.invoke(app, [*path, "--help"], env={"COLUMNS": "160"})
        assert res.exit_code == 0, (path, res.output)
        # rich markup eats an unescaped `[word]` (`fscbf[ray]` printed as `fscbf`)
        texts = [cmd.help or "", *(p.help or "" for p in cmd.params)]
        for word in re.findall(r"\[(\w+)\]", " ".join(texts)):
            assert f"[{word}]" in res.output, f"fscbf {' '.join(path)} --help lost [{word}]"
        for odd in ("<list[", "<tuple", "<float,float>", "'fscbf')"):
            assert odd not in res.output, f"fscbf {' '.join(path)} --help shows {odd}"
    assert seen > 50
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    for path, _ in _commands(root):
        assert f"`fscbf {' '.join(path)}`" in readme, f"the README does not list fscbf {path}"
    for path, name in ((("crowd", "run"), "controller"), (("crowd", "table1"), "method"),
                       (("hospital", "compare"), "backend")):  # fmt: skip
        cmd = dict(_commands(root))[path]
        opt = next(p for p in cmd.params if p.name == name)
        # a closed set: its choices are the option's type (`<a|b|c>` in the help)
        assert "Literal" in str(opt.type_descriptor.annotation), (path, name)


def test_scenarios_lists_and_prints_the_built_in_ones(tmp_path):
    """`fscbf scenarios` names every built-in scenario; `fscbf scenarios NAME` prints one
    that loads as the built-in does (the defaults every option overrides)."""
    from fscbf.studies import CrowdScenario, HospitalScenario

    res = runner.invoke(app, ["scenarios"])
    assert res.exit_code == 0
    for name in ("crowd", "crowd_walking", "hospital", "dubins", "three_circles"):
        assert f"{name}:" in res.output
    for name, schema in (("crowd_walking", CrowdScenario), ("hospital", HospitalScenario)):
        res = runner.invoke(app, ["scenarios", name])
        assert res.exit_code == 0
        (tmp_path / f"{name}.toml").write_text(res.output)
        assert schema.load(tmp_path / f"{name}.toml") == schema.load(name)
    res = runner.invoke(app, ["scenarios", "nope"])
    assert res.exit_code == 2 and "crowd_walking" in res.output


def test_maps_lists_and_locates_the_built_in_ones():
    """`fscbf maps` names every built-in map with its default route; `fscbf maps NAME`
    prints the installed YAML that `load_map` reads (the floor plan has none)."""
    from fscbf.navigation import MAPS, load_map

    res = runner.invoke(app, ["maps"])
    assert res.exit_code == 0
    for m in MAPS.values():
        assert f"{m.name}: " in res.output and f"{m.start} -> {m.goal}" in res.output
    res = runner.invoke(app, ["maps", "aws-hospital"])
    assert res.exit_code == 0
    path = Path(res.output.strip())
    assert path.name == "hospital.yaml" and (path.parent / "LICENSE").is_file()
    assert load_map(path).shape == (1164, 531)
    res = runner.invoke(app, ["maps", "floor-plan"])
    assert res.exit_code == 2 and "drawn by code" in res.output
    res = runner.invoke(app, ["maps", "nope"])
    assert res.exit_code == 2 and "aws-hospital" in res.output
