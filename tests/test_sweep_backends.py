"""Sweeps at scale: checkpointed chunks, resume after an interruption, fingerprints, chunk
failures and the Ray backend, each against the plain local sweep of the same table (which
`test_sweep.py` checks against single rollouts)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import requires, run_in_child

from fscbf import CBFQP, HOCBF, StepStatus, rollout
from fscbf._interrupt import Interrupted
from fscbf.barriers import Circle
from fscbf.dynamics import SingleIntegrator2D
from fscbf.nominal import GoToGoal
from fscbf.sim import CHUNK_FAILED, ParameterTable, fingerprint, sweep
from fscbf.sim import _sweep as sweep_module

CTRL = CBFQP(SingleIntegrator2D(), [HOCBF(Circle(jnp.array([1.5, 0.0]), 0.5), 1.0)])
GOAL = jnp.array([3.0, 0.0])
TABLE = ParameterTable.uniform({"y0": (-0.3, 0.3), "gain": (0.5, 3.0)}, 7, seed=0)
#: the pid of the test process; a Ray task that sees another one runs in a worker
DRIVER_PID = os.getpid()


def one_run(ctrl, p):
    """Start at (0, y0) with the nominal gain `gain` (as in test_sweep.py): 40 steps."""
    nom = GoToGoal(GOAL, p["gain"], 2.0)
    return rollout(ctrl, nom, jnp.stack([0.0 * p["y0"], p["y0"]]), dt=0.05, steps=40)


def final_x(tr):
    return tr.x[-1]


def _sweep(**kw):
    return sweep(one_run, CTRL, TABLE, horizon=1.5, metrics={"x_T": final_x}, chunk=3, **kw)


def _same(a, b) -> None:
    """Bit-for-bit the same results."""
    for name in ("T", "end", "steps_run"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.metrics.keys() == b.metrics.keys()
    for k in a.metrics:
        np.testing.assert_array_equal(a.metrics[k], b.metrics[k], err_msg=k)


@pytest.fixture(scope="module")
def plain():
    return _sweep()


class _Counting:
    """Wraps `_run_block`: counts the chunks run (by their first row) and fails the chunks
    of `fail` (first row -> how many times)."""

    def __init__(self, fail=None, error=jax.errors.JaxRuntimeError):
        self.real = sweep_module._run_block
        self.fail = dict(fail or {})
        self.error = error
        self.ran: list[int] = []

    def __call__(self, one_run, model, names, block, *args):
        lo = int(np.flatnonzero((TABLE.values == block[0]).all(axis=1))[0])
        self.ran.append(lo)
        if self.fail.get(lo, 0) > 0:
            self.fail[lo] -= 1
            raise self.error(f"chunk at row {lo} broke (try {self.ran.count(lo)})")
        return self.real(one_run, model, names, block, *args)


def test_chunk_files_and_the_result_equal_the_plain_sweep(tmp_path, plain):
    res = _sweep(checkpoint_dir=tmp_path)
    _same(res, plain)
    assert res.loaded == 0 and not res.errors
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["chunk-00000.npz", "chunk-00001.npz", "chunk-00002.npz", "sweep.json"]
    manifest = json.loads((tmp_path / "sweep.json").read_text())
    fp = fingerprint(one_run, CTRL, TABLE, chunk=3, horizon=1.5, metrics={"x_T": final_x})
    assert manifest["parts"] == fp and manifest["chunks"] == 3
    for i, lo in enumerate((0, 3, 6)):
        with np.load(tmp_path / f"chunk-{i:05d}.npz") as z:
            assert str(z["fingerprint"]) == fp["fingerprint"] and int(z["lo"]) == lo
            hi = min(lo + 3, 7)
            np.testing.assert_array_equal(z["T"], plain.T[lo:hi])
            np.testing.assert_array_equal(z["m.x_T"], plain.metrics["x_T"][lo:hi])


def test_resume_after_an_interruption_runs_only_the_missing_chunks(tmp_path, plain, monkeypatch):
    def stop_after_first(done, total):
        if done == 3:
            raise Interrupted

    counting = _Counting()
    monkeypatch.setattr(sweep_module, "_run_block", counting)
    with pytest.raises(Interrupted):
        _sweep(checkpoint_dir=tmp_path, progress=stop_after_first)
    assert counting.ran == [0]
    assert sorted(p.name for p in tmp_path.glob("chunk-*")) == ["chunk-00000.npz"]
    seen = []
    res = _sweep(checkpoint_dir=tmp_path, resume=True, progress=lambda d, n: seen.append(d))
    assert counting.ran == [0, 3, 6] and res.loaded == 1
    assert seen == [3, 6, 7]  # the loaded chunk first
    _same(res, plain)
    # everything on disk now: a second resume runs nothing
    again = _sweep(checkpoint_dir=tmp_path, resume=True)
    assert counting.ran == [0, 3, 6] and again.loaded == 3
    _same(again, plain)


def test_another_sweep_in_the_folder_is_refused_or_cleared(tmp_path, plain):
    _sweep(checkpoint_dir=tmp_path)
    other = ParameterTable.uniform({"y0": (-0.3, 0.3), "gain": (0.5, 3.0)}, 7, seed=1)
    with pytest.raises(ValueError, match=r"another sweep .*differs in: table\)"):
        sweep(one_run, CTRL, other, horizon=1.5, metrics={"x_T": final_x}, chunk=3,
              checkpoint_dir=tmp_path, resume=True)  # fmt: skip
    with pytest.raises(ValueError, match=r"differs in: chunk\)"):
        sweep(one_run, CTRL, TABLE, horizon=1.5, metrics={"x_T": final_x}, chunk=2,
              checkpoint_dir=tmp_path, resume=True)  # fmt: skip
    steeper = CBFQP(SingleIntegrator2D(), [HOCBF(Circle(jnp.array([1.5, 0.0]), 0.5), 2.0)])
    with pytest.raises(ValueError, match=r"differs in: model\)"):
        sweep(one_run, steeper, TABLE, horizon=1.5, metrics={"x_T": final_x}, chunk=3,
              checkpoint_dir=tmp_path, resume=True)  # fmt: skip
    with pytest.raises(ValueError, match=r"differs in: functions, horizon\)"):
        sweep(one_run, CTRL, TABLE, horizon=1.0, chunk=3, checkpoint_dir=tmp_path, resume=True)
    # without `resume` the folder is taken over: the other sweep's chunks are gone
    res = sweep(one_run, CTRL, other, horizon=1.5, metrics={"x_T": final_x}, chunk=3,
                checkpoint_dir=tmp_path)  # fmt: skip
    assert res.loaded == 0
    resumed = sweep(one_run, CTRL, other, horizon=1.5, metrics={"x_T": final_x}, chunk=3,
                    checkpoint_dir=tmp_path, resume=True)  # fmt: skip
    assert resumed.loaded == 3
    _same(resumed, res)
    assert not np.array_equal(res.metrics["x_T"], plain.metrics["x_T"])


@pytest.mark.child_only  # imports Ray (its cloudpickle): see the test below
def test_the_crowd_fingerprint_is_the_same_in_another_process_and_after_pickling():
    """The crowd model holds a bound method (an address in its tree structure): the
    fingerprint must not see it, or no other process could resume."""
    code = (
        "import jax; jax.config.update('jax_enable_x64', True)\n"
        "from fscbf.studies import crowd\n"
        "from fscbf.sim import fingerprint\n"
        "s = crowd.build(crowd.CrowdScenario.load().replace(dt=0.1))\n"
        "m = crowd.batch(s, crowd.controller(s, 'fs-cbf-qp', alpha_v=0.8))\n"
        "t = crowd.table1_draws(s.sc.table1.scenes[0], 3, 0)\n"
        "print(fingerprint(crowd.one_run, m, t, chunk=2, measure=crowd.measure)"
        "['fingerprint'])\n"
    )
    other = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()[-1]
    from fscbf.studies import crowd

    s = crowd.build(crowd.CrowdScenario.load().replace(dt=0.1))
    m = crowd.batch(s, crowd.controller(s, "fs-cbf-qp", alpha_v=0.8))
    t = crowd.table1_draws(s.sc.table1.scenes[0], 3, 0)
    fp = fingerprint(crowd.one_run, m, t, chunk=2, measure=crowd.measure)
    assert fp["fingerprint"] == other
    cloudpickle = requires("ray", "ray").cloudpickle  # as the Ray backend ships it
    shipped = cloudpickle.loads(cloudpickle.dumps(m))  # what a Ray task receives
    assert fingerprint(crowd.one_run, shipped, t, chunk=2, measure=crowd.measure) == fp
    m2 = crowd.batch(s, crowd.controller(s, "fs-cbf-qp", alpha_v=1.0))
    assert fingerprint(crowd.one_run, m2, t, chunk=2, measure=crowd.measure) != fp


@pytest.mark.slow
def test_another_chunk_size_agrees_to_round_off(plain):
    """No run of this table is knife-edge, so chunks of 2 (another compiled batch shape,
    which XLA may round differently) give the same statuses and numbers to 1e-12."""
    res = sweep(one_run, CTRL, TABLE, horizon=1.5, metrics={"x_T": final_x}, chunk=2)
    np.testing.assert_array_equal(res.end, plain.end)
    np.testing.assert_array_equal(res.steps_run, plain.steps_run)
    np.testing.assert_allclose(res.T, plain.T, rtol=0, atol=1e-12)
    for k in plain.metrics:
        np.testing.assert_allclose(res.metrics[k], plain.metrics[k], rtol=0, atol=1e-12)


def test_a_nan_parameter_ends_its_run_with_bad_input(plain):
    values = TABLE.values.copy()
    values[4, 1] = np.nan  # the nominal gain: u_ref is NaN from the first step
    res = sweep(one_run, CTRL, ParameterTable(TABLE.names, values), horizon=1.5,
                metrics={"x_T": final_x}, chunk=3)  # fmt: skip
    assert res.end_names()[4] == "BAD_INPUT" and int(res.end[4]) == StepStatus.BAD_INPUT
    assert res.T[4] == 0.0 and res.steps_run[4] == 0
    keep = np.arange(7) != 4
    np.testing.assert_array_equal(res.T[keep], plain.T[keep])
    assert not res.errors and not res.failed.any()


def test_a_failing_chunk_is_retried_then_recorded(tmp_path, plain, monkeypatch):
    once = _Counting(fail={3: 1})
    monkeypatch.setattr(sweep_module, "_run_block", once)
    _same(_sweep(), plain)
    assert once.ran == [0, 3, 3, 6]

    twice = _Counting(fail={3: 2})
    monkeypatch.setattr(sweep_module, "_run_block", twice)
    with pytest.warns(RuntimeWarning, match=r"rows 3\.\.5 failed twice"):
        res = _sweep(checkpoint_dir=tmp_path)
    assert twice.ran == [0, 3, 3, 6]
    assert res.end_names()[3:6] == ["CHUNK_FAILED"] * 3
    np.testing.assert_array_equal(res.failed, [False] * 3 + [True] * 3 + [False])
    assert (res.end[3:6] == CHUNK_FAILED).all() and np.isnan(res.T[3:6]).all()
    assert (res.steps_run[3:6] == -1).all() and np.isnan(res.metrics["x_T"][3:6]).all()
    err = res.errors[3]
    assert list(res.errors) == [3] and err.type == "jax.errors.JaxRuntimeError"
    assert err.message == "chunk at row 3 broke (try 1)" and err.attempts == 2  # the first
    assert "Traceback" in err.traceback and "in __call__" in err.traceback
    keep = ~res.failed
    np.testing.assert_array_equal(res.T[keep], plain.T[keep])
    s = res.stats()
    assert s["n"] == 4 and s["failed"] == 3 and s["mean"] == pytest.approx(plain.T[keep].mean())
    # the failed chunk was not kept: a resume runs it (and only it)
    assert not (tmp_path / "chunk-00001.npz").exists()
    again = _Counting()
    monkeypatch.setattr(sweep_module, "_run_block", again)
    _same(_sweep(checkpoint_dir=tmp_path, resume=True), plain)
    assert again.ran == [3]


@pytest.mark.slow
def test_an_error_inside_xla_fails_only_its_chunk(plain):
    """A host callback that raises for one row (gain > 2.8: row 4, in chunk 1) is an XLA
    runtime error of the whole chunk; the other chunks' results are unchanged."""
    assert (TABLE.column("gain") > 2.8).sum() == 1
    with pytest.warns(RuntimeWarning, match="failed twice"):
        res = sweep(refusing_run, CTRL, TABLE, horizon=1.5, metrics={"x_T": final_x}, chunk=3)
    bad = int(np.flatnonzero(TABLE.column("gain") > 2.8)[0]) // 3 * 3
    assert list(res.errors) == [bad]
    # the first failure, as the callback raised it, with its traceback
    err = res.errors[bad]
    assert err.type.endswith(("JaxRuntimeError", "ValueError")) and "gain above 2.8" in str(err)
    assert "Traceback" in err.traceback
    rows = np.arange(bad, min(bad + 3, 7))
    assert (res.end[rows] == CHUNK_FAILED).all()
    keep = ~res.failed
    np.testing.assert_array_equal(res.T[keep], plain.T[keep])


def _refuse(gain):
    if np.any(np.asarray(gain) > 2.8):
        raise ValueError("gain above 2.8")
    return np.zeros((), np.float64)


def refusing_run(ctrl, p):
    zero = jax.pure_callback(
        _refuse, jax.ShapeDtypeStruct((), jnp.float64), p["gain"], vmap_method="sequential"
    )
    return one_run(ctrl, {**p, "y0": p["y0"] + zero})


def test_a_bug_of_the_program_is_raised_at_once(monkeypatch, tmp_path):
    """A Python error (not the machine's) is raised as it is, not retried, not recorded:
    a `KeyError` while tracing `one_run`, and any non-runtime error of a chunk."""
    with pytest.raises(KeyError, match="no_such_parameter"):
        sweep(misnamed_run, CTRL, TABLE, horizon=1.5, chunk=3, checkpoint_dir=tmp_path)
    bug = _Counting(fail={3: 2}, error=ValueError)
    monkeypatch.setattr(sweep_module, "_run_block", bug)
    with pytest.raises(ValueError, match=r"chunk at row 3 broke \(try 1\)"):
        _sweep(checkpoint_dir=tmp_path)
    assert bug.ran == [0, 3]  # not retried, and the sweep stopped there
    assert (tmp_path / "chunk-00000.npz").exists()  # the chunk finished before it is kept


def misnamed_run(ctrl, p):
    return one_run(ctrl, {**p, "y0": p["no_such_parameter"]})


def test_every_chunk_failing_raises(monkeypatch):
    monkeypatch.setattr(sweep_module, "_run_block", _Counting(fail={0: 2, 3: 2, 6: 2}))
    with pytest.warns(RuntimeWarning), pytest.raises(RuntimeError, match="every chunk failed"):
        _sweep()


def test_bad_backend_options_are_named(tmp_path):
    with pytest.raises(ValueError, match="`backend`"):
        _sweep(backend="dask")
    with pytest.raises(ValueError, match="`address`"):
        _sweep(address="ray://head:10001")
    with pytest.raises(ValueError, match="`resume`"):
        _sweep(resume=True)
    assert not any(tmp_path.iterdir())


# ------------------------------------------------------------------ the Ray backend


@pytest.fixture(scope="module")
def ray_local():
    """A local Ray instance with one worker; this module's functions travel by value (the
    workers cannot import a test module)."""
    ray = requires("ray", "ray")
    from ray import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with warnings.catch_warnings():  # fork + exec of Ray's processes: JAX's fork warning
        warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
        ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()
    cloudpickle.unregister_pickle_by_value(sys.modules[__name__])


def test_the_ray_tests_in_a_process_of_their_own():
    """Importing Ray loads its C++ runtime (gRPC, absl, protobuf) beside XLA's; a later
    XLA compilation on that xdist worker segfaulted (three times, never alone): the tests
    that import Ray run in a pytest of their own (tests/helpers.py: run_in_child)."""
    requires("ray", "ray")
    run_in_child(
        f"{__file__}::test_ray_gives_the_local_numbers",
        f"{__file__}::test_the_crowd_fingerprint_is_the_same_in_another_process_and_after_pickling",
    )


@pytest.mark.child_only
def test_ray_gives_the_local_numbers(ray_local, tmp_path, plain):
    res = _sweep(backend="ray", checkpoint_dir=tmp_path)
    _same(res, plain)
    assert len(list(tmp_path.glob("chunk-*.npz"))) == 3
    # a resume on the local backend takes the Ray chunks: one fingerprint for both
    _same(_sweep(checkpoint_dir=tmp_path, resume=True), plain)
    # the program's bug in a worker is raised in the driver as itself, not retried
    with pytest.raises(KeyError, match="no_such_parameter"):
        sweep(misnamed_run, CTRL, TABLE, horizon=1.5, chunk=3, backend="ray")


def crashing_run(ctrl, p):
    """Kills the Ray worker (not the test process) on the row with gain > 2.8."""

    def die(gain):
        if os.getpid() != DRIVER_PID and np.any(np.asarray(gain) > 2.8):
            os._exit(1)
        return np.zeros((), np.float64)

    zero = jax.pure_callback(
        die, jax.ShapeDtypeStruct((), jnp.float64), p["gain"], vmap_method="sequential"
    )
    return one_run(ctrl, {**p, "y0": p["y0"] + zero})


@pytest.mark.slow
def test_a_dying_ray_worker_fails_only_its_chunk(ray_local, plain):
    with pytest.warns(RuntimeWarning, match="failed twice"):
        res = sweep(crashing_run, CTRL, TABLE, horizon=1.5, metrics={"x_T": final_x}, chunk=3,
                    backend="ray")  # fmt: skip
    bad = int(np.flatnonzero(TABLE.column("gain") > 2.8)[0]) // 3 * 3
    assert list(res.errors) == [bad] and res.errors[bad].type.startswith("ray.exceptions.")
    keep = ~res.failed
    assert keep.sum() >= 4
    np.testing.assert_array_equal(res.T[keep], plain.T[keep])
