"""The persistent compilation cache the `fscbf` command keeps (`fscbf._cache`): its
directory, its size cap (applied to JAX's config, entries evicted beyond it), `fscbf cache
info|clear`, and a Ray worker's cache in its own node's directory.

JAX's cache is set once per process (the suite's is in the checkout, tests/conftest.py),
so what writes a cache runs in a fresh process with the environment a user would have."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from helpers import requires, run_in_child

from fscbf import _cache

#: a fresh process: fscbf's CLI setting (as `fscbf` runs it), then `n` distinct small
#: programs compiled; prints the JAX settings it ended with
_COMPILE = """
import json, sys
import jax, jax.numpy as jnp
from fscbf.cli._common import compilation_cache
compilation_cache(True)
for k in range(int(sys.argv[1])):
    jax.jit(lambda x, k=k: jnp.sin(x) * (k + 1) + x ** (k + 2))(jnp.ones(3)).block_until_ready()
c = jax.config
print(json.dumps({"dir": c.jax_compilation_cache_dir, "cap": c.jax_compilation_cache_max_size}))
"""


def _env(tmp_path: Path, **extra: str) -> dict[str, str]:
    """A user's environment: no cache directory chosen for JAX (the suite's is dropped),
    fscbf's cache in `tmp_path / "cache"`."""
    drop = ("JAX_COMPILATION_CACHE_DIR", "JAX_COMPILATION_CACHE_MAX_SIZE", "FSCBF_NO_CACHE")
    env = {k: v for k, v in os.environ.items() if k not in drop and not k.startswith("FSCBF_")}
    return {**env, "FSCBF_CACHE_DIR": str(tmp_path / "cache"), **extra}


def _python(code: str, *args: str, env: dict[str, str]) -> str:
    done = subprocess.run(
        [sys.executable, "-c", code, *args], env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout


def _fscbf(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    code = "import sys; from fscbf.cli import app; sys.argv[0] = 'fscbf'; app()"
    return subprocess.run(
        [sys.executable, "-c", code, *args], env=env, capture_output=True, text=True, timeout=300
    )


def test_sizes_parse_and_the_cap_defaults_to_one_gib(monkeypatch):
    assert _cache.parse_size("1073741824") == _cache.DEFAULT_MAX_SIZE == 1 << 30
    assert _cache.parse_size("512M") == 512 << 20 and _cache.parse_size("2G") == 2 << 30
    assert _cache.parse_size("1.5GiB") == 3 << 29 and _cache.parse_size(" 64 kb ") == 64 << 10
    assert _cache.parse_size("-1") == -1
    for bad in ("2X", "", "-5", "G", "1e9"):
        with pytest.raises(ValueError, match="FSCBF_CACHE_MAX_SIZE"):
            _cache.parse_size(bad)
    monkeypatch.delenv("FSCBF_CACHE_MAX_SIZE", raising=False)
    assert _cache.max_size() == 1 << 30
    monkeypatch.setenv("FSCBF_CACHE_MAX_SIZE", "3M")
    assert _cache.max_size() == 3 << 20


@pytest.mark.slow  # a CLI process that compiles and writes the cache, ~10 s
def test_info_counts_what_jax_wrote_and_clear_removes_only_entries(tmp_path):
    """A process of the CLI's setting compiles 4 programs: the cap is on JAX's config, each
    entry has its read time (LRU), `fscbf cache info` counts them and their bytes, and
    `fscbf cache clear` removes them and nothing else."""
    env = _env(tmp_path)
    cache = tmp_path / "cache"
    got = json.loads(_python(_COMPILE, "4", env=env))
    assert got == {"dir": str(cache), "cap": 1 << 30}
    entries = sorted(cache.glob("*-cache"))
    assert len(entries) >= 4
    assert all(e.with_name(e.name[: -len("-cache")] + "-atime").exists() for e in entries)
    size = sum(e.stat().st_size for e in entries)
    assert _cache.info(cache) == _cache.CacheInfo(cache, len(entries), size, 1 << 30)
    res = _fscbf("cache", "info", env={**env, "COLUMNS": "200"})
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"directory: {cache}\n" in res.stdout and "state: on\n" in res.stdout
    assert f"entries: {len(entries)}\n" in res.stdout and f"({size} bytes)" in res.stdout
    assert "cap: 1.0 GiB (1073741824 bytes)" in res.stdout
    (cache / "notes.txt").write_text("not the cache's")
    res = _fscbf("cache", "clear", env={**env, "COLUMNS": "200"})
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"removed {len(entries)} entries" in res.stdout
    assert not list(cache.glob("*-cache")) and not list(cache.glob("*-atime"))
    assert (cache / "notes.txt").read_text() == "not the cache's"
    assert _cache.info(cache).entries == 0 and _cache.clear(tmp_path / "none") == 0


@pytest.mark.slow  # two more child processes; info/clear shows the cap is set
def test_the_cap_evicts_the_least_recently_read_entries(tmp_path):
    """With a 6 kB cap (a small program's entry is some 2.5 kB) 8 programs leave at most
    the cap's worth on disk, the last one compiled among them."""
    env = _env(tmp_path, FSCBF_CACHE_MAX_SIZE="6k")
    got = json.loads(_python(_COMPILE, "8", env=env))
    assert got["cap"] == 6 << 10
    info = _cache.info(tmp_path / "cache")
    assert 1 <= info.entries < 8 and info.size <= 6 << 10
    res = _fscbf("--no-cache", "cache", "info", env={**env, "COLUMNS": "200"})
    assert res.returncode == 0 and "state: off" in res.stdout
    assert "cap: 6.0 KiB (6144 bytes), the least recently read" in res.stdout
    res = _fscbf("cache", "info", env={**env, "FSCBF_CACHE_MAX_SIZE": "lots"})
    assert res.returncode == 2 and "FSCBF_CACHE_MAX_SIZE" in res.stdout


@pytest.mark.slow  # three child processes: the default tier keeps info/clear and the cap
def test_a_directory_chosen_for_jax_keeps_jax_s_own_settings(tmp_path):
    """`JAX_COMPILATION_CACHE_DIR` wins, without fscbf's cap; FSCBF_NO_CACHE leaves JAX
    alone."""
    mine = tmp_path / "mine"
    got = json.loads(
        _python(_COMPILE, "1", env=_env(tmp_path, JAX_COMPILATION_CACHE_DIR=str(mine)))
    )
    assert got == {"dir": str(mine), "cap": -1} and not (tmp_path / "cache").exists()
    got = json.loads(_python(_COMPILE, "1", env=_env(tmp_path, FSCBF_NO_CACHE="1")))
    assert got == {"dir": None, "cap": -1} and not (tmp_path / "cache").exists()


def test_entries_written_without_a_cap_get_their_read_times(tmp_path):
    """An entry of a cache kept without a cap (an earlier fscbf) has no read time, without
    which JAX's eviction fails on every write: turning the cap on gives it its file's
    modification time."""
    old = tmp_path / "old"
    old.mkdir()
    (old / "jit_f-abc-cache").write_bytes(b"x" * 10)
    os.utime(old / "jit_f-abc-cache", ns=(10**18, 10**18))
    (old / "jit_g-def-cache").write_bytes(b"y" * 10)
    (old / "jit_g-def-atime").write_bytes((5).to_bytes(8, "little"))
    _cache._backfill_read_times(old)
    assert int.from_bytes((old / "jit_f-abc-atime").read_bytes(), "little") == 10**18
    assert int.from_bytes((old / "jit_g-def-atime").read_bytes(), "little") == 5


_WORKER = """
import json
import jax
from fscbf.sim import _sweep
config = _sweep._driver_config()
_sweep._worker_cache(True)
c = jax.config
print(json.dumps({"shipped": sorted(config), "dir": c.jax_compilation_cache_dir,
                  "cap": c.jax_compilation_cache_max_size}))
"""


@pytest.mark.slow  # three child processes: the default tier keeps info/clear and the cap
def test_a_ray_worker_resolves_its_own_node_s_cache(tmp_path):
    """The driver ships whether it keeps a cache, not its path; the worker's own
    environment decides where (its FSCBF_CACHE_DIR and cap, or its JAX_COMPILATION_CACHE_DIR
    as it is) and FSCBF_NO_CACHE there turns it off."""
    node = _env(tmp_path, FSCBF_CACHE_DIR=str(tmp_path / "node"), FSCBF_CACHE_MAX_SIZE="64M")
    got = json.loads(_python(_WORKER, env=node))
    assert "jax_compilation_cache_dir" not in got["shipped"] and "cache" in got["shipped"]
    assert got["dir"] == str(tmp_path / "node") and got["cap"] == 64 << 20
    own = json.loads(_python(_WORKER, env={**node, "JAX_COMPILATION_CACHE_DIR": "/n/jax"}))
    assert own["dir"] == "/n/jax" and own["cap"] == -1
    off = json.loads(_python(_WORKER, env={**node, "FSCBF_NO_CACHE": "1"}))
    assert off["dir"] is None


# ------------------------------------------------------------------ on a local Ray


@pytest.mark.slow  # its one child test is
def test_ray_workers_cache_in_their_node_s_directory():
    """On a local Ray whose workers see another environment than the driver's (as a remote
    node would), the programs a sweep compiles go to the worker's directory."""
    requires("ray", "ray")
    run_in_child(f"{__file__}::test_a_sweep_on_ray_fills_the_worker_s_cache")


@pytest.mark.child_only
@pytest.mark.slow  # a Ray instance of its own and a rollout compiled in its worker, ~30 s
def test_a_sweep_on_ray_fills_the_worker_s_cache(tmp_path):
    import jax
    import jax.numpy as jnp

    from fscbf import CBFQP, HOCBF
    from fscbf.barriers import Circle
    from fscbf.dynamics import SingleIntegrator2D
    from fscbf.sim import ParameterTable, sweep

    ray = requires("ray", "ray")
    from ray import cloudpickle

    node = tmp_path / "node"
    assert jax.config.jax_compilation_cache_dir  # the driver keeps one (the suite's)
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with warnings.catch_warnings():  # fork + exec of Ray's processes: JAX's fork warning
        warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
        ray.init(
            num_cpus=1,
            include_dashboard=False,
            log_to_driver=False,
            runtime_env={
                "env_vars": {"JAX_COMPILATION_CACHE_DIR": "", "FSCBF_CACHE_DIR": str(node)}
            },
        )
    try:
        ctrl = CBFQP(SingleIntegrator2D(), [HOCBF(Circle(jnp.array([1.5, 0.0]), 0.5), 1.0)])
        table = ParameterTable.uniform({"y0": (-0.3, 0.3), "gain": (0.5, 3.0)}, 4, seed=0)
        res = sweep(_run, ctrl, table, chunk=2, backend="ray")
    finally:
        ray.shutdown()
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    assert not res.failed.any()
    assert _cache.info(node).entries >= 1  # the worker's own node's directory


def _run(ctrl, p):
    """A 20-step rollout from `(0, y0)` to `(3, 0)` with the nominal gain `gain`."""
    import jax.numpy as jnp

    from fscbf import rollout
    from fscbf.nominal import GoToGoal

    nominal = GoToGoal(jnp.array([3.0, 0.0]), p["gain"], 2.0)
    return rollout(ctrl, nominal, jnp.stack([0.0 * p["y0"], p["y0"]]), dt=0.05, steps=20)
