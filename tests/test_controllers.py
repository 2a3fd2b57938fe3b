"""The filter registry and the result record of a filter without an FS row."""

import jax.numpy as jnp
import numpy as np
import pytest

from fscbf import CBFMPC, CBFQP, CONTROLLERS, FSCBFMPC, FSCBFQP, HOCBF, StepStatus
from fscbf.barriers import Circle
from fscbf.controllers import NOT_COMPUTED, controller_class
from fscbf.dynamics import SingleIntegrator2D


def test_registry_has_one_spelling_per_filter():
    assert CONTROLLERS == {
        "cbf-qp": CBFQP,
        "fs-cbf-qp": FSCBFQP,
        "cbf-mpc": CBFMPC,
        "fs-cbf-mpc": FSCBFMPC,
    }
    labels = ["CBF-QP", "FS-CBF-QP", "CBF-MPC", "FS-CBF-MPC"]
    assert [c.label for c in CONTROLLERS.values()] == labels
    with pytest.raises(ValueError, match=r"'cbf'.*'cbf-mpc', 'cbf-qp', 'fs-cbf-mpc'"):
        controller_class("cbf")


def test_cbf_qp_result_has_the_fs_record_with_nothing_computed():
    ctrl = CBFQP(SingleIntegrator2D(), HOCBF(Circle(jnp.array([1.0, 0.0]), 0.5), 1.0))
    res = ctrl(0.0, jnp.zeros(2), None, jnp.array([1.0, 0.0]))
    assert int(res.status) == StepStatus.SOLVED
    assert np.isnan(float(res.fs.volume)) and not bool(res.fs.fs_row)
    assert int(res.fs.volume_status) == NOT_COMPUTED
    assert res.h.shape == (1,) and float(res.h[0]) == pytest.approx(1.0 - 0.25)
    assert int(res.num_rows) == 5 and float(res.min_slack) >= 0
