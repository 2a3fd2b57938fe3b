"""The scripts in examples/ run (at small sizes) and say what they claim, so they never
rot; each check is against an independent reference or the example's own promise."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull, HalfspaceIntersection

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_example_is_tested():
    names = {p.stem for p in EXAMPLES.glob("*.py")}
    tested = {
        "custom_dynamics",
        "feasible_space",
        "cbf_vs_fs",
        "parameter_sweep",
        "gradients_through_a_rollout",
        "fs_mpc_in_a_crowd",
    }
    assert names == tested


@pytest.mark.slow
def test_custom_dynamics_keeps_its_barriers():
    out = load("custom_dynamics").main(steps=300)
    assert out["all_solved"]
    assert out["closest_to_disc_m"] >= 0.5 - 1e-3  # the disc's safe distance
    # the nominal law asks for 2 m/s towards a goal beyond the wall: both barriers bind
    assert 0.95 <= out["max_speed"] <= 1.0 + 1e-3  # the user-written speed barrier
    assert 3.3 <= out["max_y"] <= 3.5 + 1e-3  # the wall y <= 3.5


@pytest.mark.slow  # every volume method and its gradient, ~25 s
def test_feasible_space_matches_scipy_and_finite_differences():
    ex = load("feasible_space")
    out = ex.main()
    A = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [1.0, 1.0], [-0.5, 1.0]])
    b = np.array([2.0, 2.0, 2.0, 2.0, 1.0, 1.5])
    hull = ConvexHull(HalfspaceIntersection(np.c_[A, -b], np.array([-1.0, -1.0])).intersections)
    assert out["exact"] == (pytest.approx(hull.volume, rel=1e-10), "OK")
    # chebyshev <= ellipsoid <= exact, Monte Carlo within 3 % at 20000 samples
    assert out["chebyshev"][0] <= out["ellipsoid"][0] <= out["exact"][0]
    assert out["monte_carlo"][0] == pytest.approx(hull.volume, rel=0.03)
    assert out["d_exact/db vs finite differences"] < 1e-6
    assert out["d_ellipsoid/db vs finite differences"] < 1e-6
    assert out["empty"] == "EMPTY" and out["empty_margin"] < 0


@pytest.mark.slow  # two 250-step rollouts with the polygons recorded, ~20 s
def test_cbf_vs_fs_the_fs_filter_outlasts_the_cbf_qp():
    out = load("cbf_vs_fs").main(steps=250)
    assert out["CBF-QP"]["T"] < 2.0 and out["CBF-QP"]["min_area"] == 0.0
    assert out["FS-CBF-QP"]["T"] == pytest.approx(2.5)  # the whole horizon
    assert out["FS-CBF-QP"]["min_area"] > 0


@pytest.mark.slow  # three crowd rollouts, each compiled, ~40 s
def test_the_mpc_filters_outlast_the_cbf_qp_in_the_crowd():
    out = load("fs_mpc_in_a_crowd").main(steps=150)
    assert out["CBF-QP"]["T"] == pytest.approx(0.88)  # the crowd run's (README)
    for name in ("CBF-MPC", "FS-CBF-MPC"):
        assert out[name]["T"] == pytest.approx(1.5)  # the whole horizon
        assert out[name]["min_slack"] >= -1e-9  # every command in U_c
        assert out[name]["min_distance_humans"] >= 0.5 - 1e-3  # outside every safe disc


@pytest.mark.slow
def test_parameter_sweep_is_seeded_and_whole():
    ex = load("parameter_sweep")
    a = ex.main(samples=8, seed=3, steps=100)
    b = ex.main(samples=8, seed=3, steps=100)
    assert len(a) == 8 and a.table.seed == 3
    np.testing.assert_array_equal(a.T, b.T)  # the same seed, the same numbers
    assert np.all((a.T > 0) & (a.T <= 1.0 + 1e-9))


@pytest.mark.slow  # a reverse pass through a 150-step FS crowd rollout, ~40 s
def test_gradients_through_a_rollout_match_finite_differences():
    """d min_h / d (alpha_1, alpha_2, alpha_V) of a crowd rollout against central
    differences; h = 1e-4, since the rollout's own round-off (~1e-11 in min_h after 150
    closed-loop steps) is the differences' floor."""
    out = load("gradients_through_a_rollout").main(steps=150, h=1e-4)
    g, fd = np.asarray(out["grad"]), np.asarray(out["finite_differences"])
    assert np.all(np.abs(g) > 1e-3)  # every gain moves the closest approach
    np.testing.assert_allclose(g, fd, rtol=1e-4)
