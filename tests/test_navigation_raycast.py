"""Ray casting on an occupancy grid (`fscbf.navigation._raycast`) against a brute-force
numpy reference: the slab intersection of each ray with every occupied cell's square."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fscbf.navigation._raycast import RayHits, cast_rays

H, W = 30, 40  # rows (y), columns (x): not square, so a row/column swap shows
RES = 0.1
ORIGIN = np.array([-1.3, 0.7])
RING = np.deg2rad(30.0 * np.arange(12))  # includes 0, 90, 180, 270 deg exactly


def _map(seed: int, fill: float = 0.15) -> np.ndarray:
    return np.random.default_rng(seed).random((H, W)) < fill


def _interval(p: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """`t` range over which `p + t d` lies in `[lo, hi)` along one axis (broadcast over
    cells `lo, hi: (N,)` and rays `d: (R, 1)`)."""
    zero = d == 0
    safe = np.where(zero, 1.0, d)
    t1, t2 = (lo - p) / safe, (hi - p) / safe
    inside = (p >= lo) & (p < hi)
    t_lo = np.where(zero, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    t_hi = np.where(zero, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    return t_lo, t_hi


def _reference(occ: np.ndarray, p: np.ndarray, angles: np.ndarray, max_range: float):
    """Brute force: over all occupied cells whose square the segment `[0, max_range]`
    meets, the smallest entry parameter. Returns `(distance, cell, hit)` per ray."""
    rows, cols = np.nonzero(occ)
    xl, yl = ORIGIN[0] + cols * RES, ORIGIN[1] + rows * RES
    dx, dy = np.cos(angles)[:, None], np.sin(angles)[:, None]
    lox, hix = _interval(p[0], dx, xl, xl + RES)
    loy, hiy = _interval(p[1], dy, yl, yl + RES)
    entry = np.maximum(np.maximum(lox, loy), 0.0)
    exit_ = np.minimum(np.minimum(hix, hiy), max_range)
    t = np.where(entry <= exit_, entry, np.inf)  # (R, N)
    k = np.argmin(t, axis=1)
    dist = t[np.arange(len(angles)), k]
    return dist, np.stack([rows[k], cols[k]], axis=1), np.isfinite(dist)


def _poses(rng: np.random.Generator) -> np.ndarray:
    lo, hi = ORIGIN, ORIGIN + RES * np.array([W, H])
    inside = rng.uniform(lo, hi, (24, 2))
    # within 2 cm of each edge, inside the map
    edge = rng.uniform(lo, hi, (8, 2))
    edge[0:2, 0] = lo[0] + rng.uniform(0, 0.02, 2)
    edge[2:4, 0] = hi[0] - rng.uniform(0, 0.02, 2)
    edge[4:6, 1] = lo[1] + rng.uniform(0, 0.02, 2)
    edge[6:8, 1] = hi[1] - rng.uniform(0, 0.02, 2)
    # outside the map, up to 40 cm off it: rays may enter it
    out = rng.uniform(lo - 0.4, hi + 0.4, (8, 2))
    out[0:4, 0] = np.where(np.arange(4) % 2, lo[0] - 0.2, hi[0] + 0.2)
    out[4:8, 1] = np.where(np.arange(4) % 2, lo[1] - 0.3, hi[1] + 0.1)
    return np.concatenate([inside, edge, out])


_batched = jax.jit(jax.vmap(cast_rays, in_axes=(None, None, None, 0, None, None)))


def _check(occ: np.ndarray, P: np.ndarray, angles: np.ndarray, max_range: float) -> None:
    got = _batched(occ, RES, ORIGIN, P, angles, max_range)
    hit, dist, cell, pts = (np.asarray(a) for a in (got.hit, got.distance, got.cell, got.points))
    for i, p in enumerate(P):
        d_ref, c_ref, h_ref = _reference(occ, p, angles, max_range)
        np.testing.assert_array_equal(hit[i], h_ref, err_msg=f"pose {i} {p}")
        np.testing.assert_array_equal(cell[i][h_ref], c_ref[h_ref], err_msg=f"pose {i} {p}")
        np.testing.assert_allclose(dist[i][h_ref], d_ref[h_ref], rtol=0, atol=1e-9)
        u = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        np.testing.assert_allclose(pts[i], p + dist[i][:, None] * u, rtol=0, atol=1e-12)
        # misses: finite dummies, within range, cell inside the map
        miss = ~h_ref
        assert np.all(np.isfinite(pts[i][miss])) and np.all(np.isfinite(dist[i][miss]))
        assert np.all((dist[i][miss] >= 0) & (dist[i][miss] <= max_range))
        assert np.all((cell[i][:, 0] >= 0) & (cell[i][:, 0] < H))
        assert np.all((cell[i][:, 1] >= 0) & (cell[i][:, 1] < W))
    assert cell.dtype == np.int32 and hit.dtype == bool


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    occ = _map(seed)
    P = _poses(rng)
    angles = np.concatenate([RING, rng.uniform(-np.pi, np.pi, 8)])
    hits = 0
    for max_range in (0.35, 2.0, math.inf):
        _check(occ, P, angles, max_range)
        hits += int(np.sum(_batched(occ, RES, ORIGIN, P, angles, max_range).hit))
    assert 0 < hits < 3 * len(P) * len(angles)  # both hits and misses were exercised


def test_axis_rays_exact() -> None:
    """A box of walls around a free room; the four axis rays from a cell centre."""
    occ = np.zeros((H, W), bool)
    occ[5, :] = occ[20, :] = True  # rows 5 and 20
    occ[:, 3] = occ[:, 33] = True  # columns 3 and 33
    r, c = 12, 17
    p = ORIGIN + RES * (np.array([c, r]) + 0.5)
    angles = np.deg2rad([0.0, 90.0, 180.0, 270.0])
    got = cast_rays(occ, RES, ORIGIN, p, angles, 5.0)
    assert np.all(np.asarray(got.hit))
    want_cell = [[r, 33], [20, c], [r, 4 - 1], [6 - 1, c]]
    np.testing.assert_array_equal(np.asarray(got.cell), want_cell)
    # entry faces: x of col 33's left side, y of row 20's bottom, col 3's right, row 5's top
    want = [(33 - c - 0.5) * RES, (20 - r - 0.5) * RES, (c - 4 + 0.5) * RES, (r - 6 + 0.5) * RES]
    np.testing.assert_allclose(np.asarray(got.distance), want, rtol=0, atol=1e-12)
    assert float(jnp.sin(angles[0])) == 0.0  # theta = 0 exercises the dy == 0 branch


def test_max_range_is_inclusive() -> None:
    """Dyadic numbers, so the entry distance 0.625 is exact."""
    occ = np.zeros((4, 8), bool)
    occ[:, 3] = True
    p, res, origin = np.array([0.125, 0.625]), 0.25, np.zeros(2)
    got = cast_rays(occ, res, origin, p, np.array([0.0]), 0.625)
    assert bool(got.hit[0]) and float(got.distance[0]) == 0.625
    np.testing.assert_array_equal(np.asarray(got.points[0]), [0.75, 0.625])
    np.testing.assert_array_equal(np.asarray(got.cell[0]), [2, 3])
    got = cast_rays(occ, res, origin, p, np.array([0.0]), 0.5)
    assert not bool(got.hit[0]) and float(got.distance[0]) == 0.5


def test_inside_occupied_cell_and_leaving_the_map() -> None:
    occ = np.zeros((H, W), bool)
    occ[7, 9] = True
    p = ORIGIN + RES * np.array([9.3, 7.6])  # inside cell (7, 9)
    got = cast_rays(occ, RES, ORIGIN, p, RING, 3.0)
    assert np.all(np.asarray(got.hit))
    np.testing.assert_array_equal(np.asarray(got.distance), 0.0)
    np.testing.assert_array_equal(np.asarray(got.cell), np.tile([7, 9], (12, 1)))
    np.testing.assert_allclose(np.asarray(got.points), np.tile(p, (12, 1)))

    # an empty map: every ray leaves the map (or runs out of range) without a hit
    empty = np.zeros((H, W), bool)
    p = ORIGIN + np.array([0.25, 0.55])
    for max_range, want in ((math.inf, [3.75, 0.25]), (1.0, [1.0, 0.25])):
        got = cast_rays(empty, RES, ORIGIN, p, np.array([0.0, np.pi]), max_range)
        assert not np.any(np.asarray(got.hit))
        np.testing.assert_allclose(np.asarray(got.distance), want, atol=1e-12)
        assert np.all(np.isfinite(np.asarray(got.points)))

    # a pose outside the map whose rays miss it entirely: finite dummies, no hit
    got = cast_rays(occ, RES, ORIGIN, ORIGIN - 1.0, np.array([np.pi, -np.pi / 2]), math.inf)
    assert not np.any(np.asarray(got.hit))
    assert np.all(np.isfinite(np.asarray(got.points)))


def test_jit_vmap_over_poses_compiles_once() -> None:
    traces = []

    def f(occ, p):
        traces.append(None)
        return cast_rays(occ, RES, ORIGIN, p, RING, 2.0)

    batched = jax.jit(jax.vmap(f, in_axes=(None, 0)))
    occ = _map(3)
    rng = np.random.default_rng(7)
    for _ in range(3):
        P = _poses(rng)[:16]
        got = batched(occ, P)
        assert isinstance(got, RayHits) and got.distance.shape == (16, 12)
        for i in (0, 5, 15):  # batched == one pose at a time (to rounding) == the reference
            one = cast_rays(occ, RES, ORIGIN, P[i], RING, 2.0)
            np.testing.assert_array_equal(np.asarray(got.hit[i]), np.asarray(one.hit))
            np.testing.assert_allclose(got.distance[i], one.distance, rtol=0, atol=1e-12)
            d_ref, _, h_ref = _reference(occ, P[i], RING, 2.0)
            np.testing.assert_array_equal(np.asarray(one.hit), h_ref)
            np.testing.assert_allclose(np.asarray(one.distance)[h_ref], d_ref[h_ref], atol=1e-9)
    assert len(traces) == 1


def test_float32() -> None:
    occ = _map(4)
    rng = np.random.default_rng(8)
    P = _poses(rng)
    angles = np.concatenate([RING, rng.uniform(-np.pi, np.pi, 8)])
    f32 = np.float32
    got = _batched(occ, f32(RES), ORIGIN.astype(f32), P.astype(f32), angles.astype(f32), 2.0)
    assert got.distance.dtype == jnp.float32 and got.points.dtype == jnp.float32
    for i, p in enumerate(P):
        d_ref, _, h_ref = _reference(occ, p, angles, 2.0)
        np.testing.assert_array_equal(np.asarray(got.hit[i]), h_ref)
        np.testing.assert_allclose(np.asarray(got.distance[i])[h_ref], d_ref[h_ref], atol=1e-4)


def test_no_nan_under_grad() -> None:
    occ = _map(5)
    p0 = ORIGIN + RES * np.array([11.5, 11.5])
    occ[11, 11] = False

    def loss(p):
        h = cast_rays(occ, RES, ORIGIN, p, RING, math.inf)
        return jnp.sum(h.distance) + jnp.sum(h.points)

    for p in (p0, ORIGIN + RES * np.array([11.0, 11.0])):  # a cell centre and a corner
        g = jax.grad(loss)(jnp.asarray(p))
        assert np.all(np.isfinite(np.asarray(g))) and np.all(np.asarray(g) == 0)


def test_bad_shapes() -> None:
    with pytest.raises(ValueError, match="origin"):
        cast_rays(np.zeros((3, 4), bool), RES, ORIGIN, np.zeros(3), RING, 1.0)
