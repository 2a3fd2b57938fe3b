"""fscbf.navigation._map: the ROS map_server loader (Nav2 map_io semantics, every mode and
threshold case, the grey-205 deviation), world <-> cell conversions, and the floor plan."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from fscbf.navigation._map import (
    FLOOR_PLAN_POINTS,
    MAPS,
    MapError,
    OccupancyMap,
    floor_plan,
    load_map,
)

#: the packaged AWS hospital map, and the original it was made from (outside the
#: repository: only the check that the two agree reads it)
HOSPITAL = MAPS["aws-hospital"].path().parent
ORIGINAL = Path(__file__).parents[2] / "shared" / "maps" / "aws_hospital"

FIELDS = {
    "resolution": 0.5,
    "origin": [0.0, 0.0, 0.0],
    "negate": 0,
    "occupied_thresh": 0.65,
    "free_thresh": 0.25,
}


def _yaml_text(fields: dict) -> str:
    lines = []
    for key, value in fields.items():
        if isinstance(value, list):
            value = "[" + ", ".join(str(v) for v in value) + "]"
        lines.append(f"{key}: {value}")
    return "\n".join(lines) + "\n"


def write_map(
    tmp_path: Path, pixels, *, name: str = "map.pgm", image_mode: str | None = None, **fields
) -> Path:
    """Write `pixels` (rows top first, as in the image file) and a YAML next to it."""
    arr = np.asarray(pixels, dtype=np.uint8)
    Image.fromarray(arr, mode=image_mode).save(tmp_path / name)
    doc = {"image": name, **FIELDS, **fields}
    doc = {k: v for k, v in doc.items() if v is not None}
    yaml_path = tmp_path / (Path(name).stem + ".yaml")
    yaml_path.write_text(_yaml_text(doc))
    return yaml_path


def values(m: OccupancyMap) -> np.ndarray:
    return np.asarray(m.values)


def check_consistent(m: OccupancyMap) -> None:
    occ, free = np.asarray(m.occupied), np.asarray(m.free)
    assert not np.any(occ & free)


# ------------------------------------------------------------------ trinary


GREY = [[0, 254, 205, 100], [89, 90, 192, 191]]  # top row first
# p = (255 - v) / 255: 0 -> 1, 254 -> .004, 205 -> .196, 100 -> .608,
#                      89 -> .651, 90 -> .647, 192 -> .247, 191 -> .251


def test_trinary_grey_pgm_default_thresholds(tmp_path):
    m = load_map(write_map(tmp_path, GREY))
    assert m.shape == (2, 4)
    # Row 0 of the map is the image's BOTTOM row.
    np.testing.assert_array_equal(values(m), [[100, -1, 0, -1], [100, 0, -1, -1]])
    np.testing.assert_array_equal(np.asarray(m.occupied), values(m) == 100)
    np.testing.assert_array_equal(np.asarray(m.free), values(m) == 0)
    check_consistent(m)


def test_trinary_grey_205_rule_can_be_turned_off(tmp_path):
    m = load_map(write_map(tmp_path, GREY), unknown_grey=False)
    # map_server's own rule: p(205) = 0.196 < free_thresh 0.25, so free.
    np.testing.assert_array_equal(values(m), [[100, -1, 0, -1], [100, 0, 0, -1]])


def test_trinary_grey_205_unknown_whatever_the_thresholds(tmp_path):
    path = write_map(tmp_path, GREY)
    for occ, free in ((0.65, 0.25), (0.9, 0.5), (0.1, 0.05)):
        m = load_map(path, occupied_thresh=occ, free_thresh=free)
        assert values(m)[1, 2] == -1, (occ, free)
    # Off: with occupied_thresh 0.1 the grey is occupied (p = 0.196 > 0.1).
    m = load_map(path, occupied_thresh=0.1, free_thresh=0.05, unknown_grey=False)
    assert values(m)[1, 2] == 100


def test_trinary_threshold_overrides(tmp_path):
    path = write_map(tmp_path, GREY)
    m = load_map(path, occupied_thresh=0.9, free_thresh=0.1)
    # 89 (p .651) is no longer occupied, 192 (p .247) no longer free, 254 still free.
    np.testing.assert_array_equal(values(m), [[-1, -1, -1, -1], [100, 0, -1, -1]])
    m = load_map(path, occupied_thresh=0.6, free_thresh=0.252)
    # 100 (p .608) and 90 (.647) now occupied, 191 (.251) now free.
    np.testing.assert_array_equal(values(m), [[100, 100, 0, 0], [100, 0, -1, 100]])


def test_trinary_negate(tmp_path):
    # p = v / 255: 0 -> 0 free, 254 -> .996 occ, 205 -> .804 occ (the grey rule is for
    # negate = 0 only), 100 -> .392, 89 -> .349, 90 -> .353, 192 -> .753 occ, 191 -> .749 occ
    expected = [[-1, -1, 100, 100], [0, 100, 100, -1]]
    m = load_map(write_map(tmp_path, GREY, negate=1))
    np.testing.assert_array_equal(values(m), expected)
    m = load_map(write_map(tmp_path, GREY), negate=1)  # keyword override of negate: 0
    np.testing.assert_array_equal(values(m), expected)
    m = load_map(write_map(tmp_path, GREY, negate="true"))  # YAML bool
    np.testing.assert_array_equal(values(m), expected)


def test_trinary_colour_png_averages_channels(tmp_path):
    pixels = [
        [(255, 0, 0), (0, 255, 255), (255, 255, 240)],
        [(205, 205, 205), (205, 205, 206), (30, 30, 30)],
    ]
    # means 85 (p .667 occ), 170 (.333 unk), 250 (.020 free);
    # exact grey 205 (rule: unknown), 205.33 (p .195 free, not the exact grey), 30 (occ)
    m = load_map(write_map(tmp_path, pixels, name="c.png"))
    np.testing.assert_array_equal(values(m), [[-1, 0, 100], [100, -1, 0]])


def test_trinary_alpha_is_averaged_in(tmp_path):
    pixels = [
        [(255, 255, 255, 255), (255, 255, 255, 0), (0, 0, 0, 0)],
        [(0, 0, 0, 255), (255, 255, 255, 128), (205, 205, 205, 255)],
    ]
    # (R+G+B+A)/4: 255 free; 191.25 -> p = 0.25 exactly, not < 0.25: unknown; 0 -> occ;
    # 63.75 -> p .75 occ; 223.25 -> p .125 free; opaque 205 grey -> rule: unknown
    m = load_map(write_map(tmp_path, pixels, name="a.png"))
    np.testing.assert_array_equal(values(m), [[100, 0, -1], [0, -1, 100]])


def test_trinary_grey_alpha_weights_grey_three_times(tmp_path):
    # map_io averages R, G, B (all = L) and A: (3 * 255 + 100) / 4 = 216.25, p = .152: free.
    # (A two-channel mean (255 + 100) / 2 = 177.5 would give p = .304: unknown.)
    m = load_map(write_map(tmp_path, [[(255, 100)]], name="la.png", image_mode="LA"))
    np.testing.assert_array_equal(values(m), [[0]])


# ------------------------------------------------------------------ scale and raw


def test_scale_mode(tmp_path):
    # 0 -> occ, 254 -> free, 128: p = 127/255, (p - .25)/.4*100 = 62.01 -> 62;
    # 160: p = 95/255 -> 30.64 -> 31; 205: p .196 -> free (no grey rule outside trinary)
    m = load_map(write_map(tmp_path, [[0, 254, 128, 160, 205]], mode="scale"))
    np.testing.assert_array_equal(values(m), [[100, 0, 62, 31, 0]])
    np.testing.assert_array_equal(np.asarray(m.occupied), [[True, False, False, False, False]])
    np.testing.assert_array_equal(np.asarray(m.free), [[False, True, False, False, True]])


def test_scale_mode_transparency_is_unknown_and_alpha_not_averaged(tmp_path):
    pixels = [[(255, 255, 255, 255), (255, 255, 255, 254), (0, 0, 0, 0), (0, 0, 0, 255)]]
    m = load_map(write_map(tmp_path, pixels, name="s.png", mode="scale"))
    np.testing.assert_array_equal(values(m), [[0, -1, -1, 100]])


def test_raw_mode(tmp_path):
    pixels = [[0, 24, 25, 50, 65, 66, 100, 101, 255]]
    expected_values = [[0, 24, 25, 50, 65, 66, 100, -1, -1]]
    m = load_map(write_map(tmp_path, pixels, mode="raw"))
    np.testing.assert_array_equal(values(m), expected_values)
    # Thresholds read the values as percentages: free < 25, occupied > 65.
    np.testing.assert_array_equal(
        np.asarray(m.free), [[True, True, False, False, False, False, False, False, False]]
    )
    np.testing.assert_array_equal(
        np.asarray(m.occupied), [[False, False, False, False, False, True, True, False, False]]
    )
    # Nav2 ignores negate in raw mode.
    np.testing.assert_array_equal(
        values(load_map(write_map(tmp_path, pixels, mode="raw"), negate=1)), expected_values
    )


def test_raw_mode_colour_rounds_the_channel_mean(tmp_path):
    pixels = [[(10, 20, 31), (1, 2, 2), (0, 0, 1), (200, 0, 0)]]  # means 20.33, 1.67, .33, 66.7
    m = load_map(write_map(tmp_path, pixels, name="r.png", mode="raw"))
    np.testing.assert_array_equal(values(m), [[20, 2, 0, 67]])


def test_mode_is_case_insensitive_and_can_be_overridden(tmp_path):
    path = write_map(tmp_path, [[0, 128]], mode="Scale")
    np.testing.assert_array_equal(values(load_map(path)), [[100, 62]])
    np.testing.assert_array_equal(values(load_map(path, mode="trinary")), [[100, -1]])
    # No mode field: trinary.
    np.testing.assert_array_equal(values(load_map(write_map(tmp_path, [[0, 128]]))), [[100, -1]])


def test_relative_image_path_is_relative_to_the_yaml(tmp_path, monkeypatch):
    (tmp_path / "img").mkdir()
    (tmp_path / "cfg").mkdir()
    Image.fromarray(np.array([[0, 254]], dtype=np.uint8)).save(tmp_path / "img" / "m.pgm")
    yaml_path = tmp_path / "cfg" / "m.yaml"
    yaml_path.write_text(_yaml_text({"image": "../img/m.pgm", **FIELDS}))
    monkeypatch.chdir(tmp_path / "img")  # a cwd from which "../img/m.pgm" also resolves
    (tmp_path / "img" / "decoy").mkdir()
    monkeypatch.chdir(tmp_path / "img" / "decoy")  # ... and one from which it does not
    np.testing.assert_array_equal(values(load_map(yaml_path)), [[100, 0]])
    abs_yaml = tmp_path / "abs.yaml"
    abs_yaml.write_text(_yaml_text({"image": str(tmp_path / "img" / "m.pgm"), **FIELDS}))
    np.testing.assert_array_equal(values(load_map(abs_yaml)), [[100, 0]])


def test_overrides_stand_in_for_missing_fields(tmp_path):
    path = write_map(tmp_path, [[0, 254]], negate=None, occupied_thresh=None, free_thresh=None)
    m = load_map(path, negate=0, occupied_thresh=0.65, free_thresh=0.25)
    np.testing.assert_array_equal(values(m), [[100, 0]])
    m = load_map(write_map(tmp_path, [[0]], origin=[1.5, -2, 0.25], resolution=0.1))
    assert m.resolution == 0.1 and m.origin == (1.5, -2.0, 0.25)


# ------------------------------------------------------------------ errors


def _expect(path: Path, field: str | None, call=None, **kwargs) -> MapError:
    with pytest.raises(MapError) as info:
        (call or load_map)(path, **kwargs)
    msg = str(info.value)
    assert str(path) in msg, msg
    if field is not None:
        assert field in msg, msg
    assert isinstance(info.value, ValueError)
    return info.value


def test_error_missing_yaml(tmp_path):
    _expect(tmp_path / "nope.yaml", None)


@pytest.mark.parametrize("text", ["image: [unclosed\n", "a: b: c\n", "- just\n- a list\n"])
def test_error_malformed_yaml(tmp_path, text):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    _expect(path, None)


@pytest.mark.parametrize(
    "field", ["image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh"]
)
def test_error_missing_required_field(tmp_path, field):
    path = write_map(tmp_path, [[0]])
    doc = {"image": "map.pgm", **FIELDS}
    del doc[field]
    path.write_text(_yaml_text(doc))
    err = _expect(path, field)
    assert "missing" in str(err)


def test_error_missing_image_file(tmp_path):
    path = tmp_path / "m.yaml"
    path.write_text(_yaml_text({"image": "ghost.pgm", **FIELDS}))
    err = _expect(path, "image")
    assert "ghost.pgm" in str(err)


def test_error_unreadable_image(tmp_path):
    (tmp_path / "junk.pgm").write_bytes(b"not an image")
    path = tmp_path / "m.yaml"
    path.write_text(_yaml_text({"image": "junk.pgm", **FIELDS}))
    _expect(path, "image")


def test_error_unknown_mode(tmp_path):
    path = write_map(tmp_path, [[0]], mode="ternary")
    assert "ternary" in str(_expect(path, "mode"))
    _expect(write_map(tmp_path, [[0]]), "mode (keyword override)", mode="fuzzy")


@pytest.mark.parametrize(
    ("occ", "free", "field"),
    [
        (1.5, 0.25, "occupied_thresh"),
        (0.65, -0.1, "free_thresh"),
        (0.65, 0.7, "free_thresh"),
        (0.5, 0.5, "free_thresh"),
        ("high", 0.25, "occupied_thresh"),
    ],
)
def test_error_bad_threshold(tmp_path, occ, free, field):
    _expect(write_map(tmp_path, [[0]], occupied_thresh=occ, free_thresh=free), field)


def test_error_bad_threshold_override_names_the_keyword(tmp_path):
    path = write_map(tmp_path, [[0]])
    _expect(path, "occupied_thresh (keyword override)", occupied_thresh=2.0)
    _expect(path, "free_thresh (keyword override)", free_thresh=0.9)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("resolution", 0),
        ("resolution", -0.05),
        ("resolution", "fine"),
        ("origin", [0, 0]),
        ("origin", "[0, x, 0]"),
        ("negate", 0.5),
        ("image", "''"),
    ],
)
def test_error_bad_field_value(tmp_path, field, value):
    _expect(write_map(tmp_path, [[0]], **{field: value}), field)


# ------------------------------------------------------------------ conversions


def small_map(origin=(1.0, 2.0, 0.0)) -> OccupancyMap:
    occ = np.zeros((4, 6), dtype=bool)
    occ[0, 0] = True
    free = ~occ
    free[3, 5] = False  # unknown
    return OccupancyMap(occ, free, 0.5, origin)


def test_cell_centres_and_lower_left_convention():
    m = small_map()
    assert m.shape == (4, 6)
    np.testing.assert_allclose(m.cell_to_world(jnp.array([0, 0])), [1.25, 2.25])
    np.testing.assert_allclose(m.cell_to_world(jnp.array([3, 5])), [3.75, 3.75])
    np.testing.assert_allclose(m.cell_to_world(jnp.array([1, 0])), [1.25, 2.75])  # row = +y
    # The origin is the lower-left corner of cell (0, 0).
    np.testing.assert_array_equal(m.world_to_cell(jnp.array([1.01, 2.01])), [0, 0])
    np.testing.assert_array_equal(m.world_to_cell(jnp.array([1.6, 2.0])), [0, 1])
    np.testing.assert_array_equal(m.world_to_cell(jnp.array([1.0, 2.5])), [1, 0])
    np.testing.assert_array_equal(m.world_to_cell(jnp.array([0.99, 1.99])), [-1, -1])
    assert m.world_to_cell(jnp.array([1.0, 2.0])).dtype == jnp.int32


def test_round_trip_cells_and_points():
    m = small_map(origin=(-3.0, 0.7, 0.3))
    rows, cols = np.meshgrid(np.arange(4), np.arange(6), indexing="ij")
    rc = np.stack([rows, cols], axis=-1)  # (4, 6, 2)
    np.testing.assert_array_equal(m.world_to_cell(m.cell_to_world(rc)), rc)
    xy = np.random.default_rng(0).uniform(-5, 5, size=(3, 50, 2))
    centre = m.cell_to_world(m.world_to_cell(xy))
    local_gap = m.world_to_local(xy) - m.world_to_local(centre)
    assert np.all(np.abs(local_gap) <= 0.25 + 1e-12)


def test_yawed_origin():
    m = small_map(origin=(1.0, 2.0, math.pi / 2))
    # Local x (columns) points along world +y, local y (rows) along world -x.
    np.testing.assert_allclose(m.cell_to_world(jnp.array([0, 0])), [0.75, 2.25], atol=1e-12)
    np.testing.assert_allclose(m.cell_to_world(jnp.array([0, 1])), [0.75, 2.75], atol=1e-12)
    np.testing.assert_allclose(m.cell_to_world(jnp.array([1, 0])), [0.25, 2.25], atol=1e-12)
    np.testing.assert_array_equal(m.world_to_cell(jnp.array([0.75, 2.75])), [0, 1])
    assert bool(m.contains(jnp.array([0.9, 2.1])))
    assert not bool(m.contains(jnp.array([1.1, 2.1])))


def test_contains_and_is_free_unknown_is_never_free():
    m = small_map()
    pts = jnp.array(
        [
            m.cell_to_world(jnp.array([0, 0])),  # occupied
            m.cell_to_world(jnp.array([3, 5])),  # unknown
            m.cell_to_world(jnp.array([2, 2])),  # free
            [0.0, 0.0],  # outside
            [4.01, 3.0],  # just past the right edge (x = 1 + 6 * 0.5 = 4)
        ]
    )
    np.testing.assert_array_equal(m.contains(pts), [True, True, True, False, False])
    np.testing.assert_array_equal(m.is_free(pts), [False, False, True, False, False])
    np.testing.assert_array_equal(m.is_occupied(pts), [True, False, False, False, False])
    np.testing.assert_array_equal(np.asarray(m.unknown).sum(), 1)
    np.testing.assert_array_equal(m.values[0, 0], 100)
    np.testing.assert_array_equal(m.values[3, 5], -1)


def test_conversions_jit_and_pytree():
    m = small_map(origin=(0.5, -1.0, 0.4))
    xy = jnp.asarray(np.random.default_rng(1).uniform(-2, 5, size=(2, 7, 2)))
    f = jax.jit(lambda mm, p: (mm.world_to_cell(p), mm.contains(p), mm.is_free(p)))
    for got, want in zip(
        f(m, xy), (m.world_to_cell(xy), m.contains(xy), m.is_free(xy)), strict=True
    ):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_allclose(
        jax.jit(lambda mm, r: mm.cell_to_world(r))(m, jnp.array([1, 2])),
        m.cell_to_world(jnp.array([1, 2])),
    )
    leaves = jax.tree_util.tree_leaves(m)
    assert len(leaves) == 3  # occupied, free, values; resolution and origin are static


def test_occupied_wins_over_free_and_input_checks():
    occ = np.array([[True, False]])
    m = OccupancyMap(occ, np.array([[True, True]]), 0.1)
    np.testing.assert_array_equal(m.free, [[False, True]])
    with pytest.raises(ValueError, match="resolution"):
        OccupancyMap(occ, occ, 0.0)
    with pytest.raises(ValueError, match="shape"):
        OccupancyMap(occ, np.zeros((2, 2), bool), 0.1)


# ------------------------------------------------------------------ the real hospital map


@pytest.fixture(scope="module")
def hospital() -> OccupancyMap:
    return load_map("aws-hospital")


def _pixels(path: Path) -> tuple[np.ndarray, str]:
    with Image.open(path) as img:
        return np.asarray(img), img.mode


@pytest.fixture(scope="module")
def hospital_image() -> np.ndarray:
    return _pixels(HOSPITAL / "hospital.png")[0]


def test_packaged_hospital_is_the_original(hospital):
    """The shipped map is the shared original: every pixel of the PNG equals the PGM's,
    the YAMLs differ only in the image's name, the licence is the same text, and both
    load to the same grid."""
    if not (ORIGINAL / "hospital.yaml").is_file():
        pytest.skip(f"the original AWS hospital map is not present at {ORIGINAL}")
    (ours, mode), (theirs, their_mode) = (
        _pixels(HOSPITAL / "hospital.png"),
        _pixels(ORIGINAL / "hospital.pgm"),
    )
    np.testing.assert_array_equal(ours, theirs)
    assert mode == their_mode == "L"  # 8-bit grey
    yaml = (HOSPITAL / "hospital.yaml").read_text().replace("hospital.png", "hospital.pgm")
    assert yaml == (ORIGINAL / "hospital.yaml").read_text()
    assert (HOSPITAL / "LICENSE").read_text() == (ORIGINAL / "LICENSE").read_text()
    original = load_map(ORIGINAL / "hospital.yaml")
    for a, b in zip(
        jax.tree_util.tree_leaves(hospital), jax.tree_util.tree_leaves(original), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    assert (hospital.resolution, hospital.origin) == (original.resolution, original.origin)


def test_hospital_map_loads(hospital, hospital_image):
    assert hospital.shape == (1164, 531)  # (H, W) = (rows, cols); the image is 531 x 1164
    assert hospital.resolution == 0.05
    assert hospital.origin == (-13.4, -35.7, 0.0)
    img = hospital_image
    v = values(hospital)
    # Every pixel class maps to its cell (rows flipped: the image's last row is row 0).
    np.testing.assert_array_equal(v == -1, (img == 205)[::-1])
    np.testing.assert_array_equal(v == 100, (img == 0)[::-1])
    np.testing.assert_array_equal(np.asarray(hospital.free), (img == 254)[::-1])
    # by name and by its installed path: one map
    by_path = load_map(MAPS["aws-hospital"].path())
    np.testing.assert_array_equal(values(by_path), v)


def test_hospital_grey_205_cell_is_not_free(hospital, hospital_image):
    img = hospital_image
    ys, xs = np.nonzero(img == 205)
    k = len(ys) // 2
    rc = jnp.array([img.shape[0] - 1 - ys[k], xs[k]])
    xy = hospital.cell_to_world(rc)
    np.testing.assert_array_equal(hospital.world_to_cell(xy), rc)
    assert bool(hospital.contains(xy))
    assert not bool(hospital.is_free(xy))
    assert bool(hospital.unknown[rc[0], rc[1]])
    # A free (254) pixel is free there.
    ys, xs = np.nonzero(img == 254)
    xy_free = hospital.cell_to_world(jnp.array([img.shape[0] - 1 - ys[0], xs[0]]))
    assert bool(hospital.is_free(xy_free))


def test_hospital_map_server_rule_would_call_grey_free():
    m = load_map("aws-hospital", unknown_grey=False)
    assert not np.any(np.asarray(m.unknown))  # map_server: grey 205 (p = .196 < .25) is free


def test_builtin_maps_by_name(tmp_path, monkeypatch):
    """Names are the built-in maps (their default routes free on them); the floor plan
    takes no file options; a near miss is suggested; a file named like a map is read as
    a file when given as a path."""
    np.testing.assert_array_equal(values(load_map("floor-plan")), values(floor_plan()))
    for m in MAPS.values():
        grid = load_map(m.name)
        assert bool(grid.is_free(jnp.asarray(m.start))) and bool(grid.is_free(jnp.asarray(m.goal)))
    with pytest.raises(MapError, match="'floor-plan' is drawn by code and takes no free_thresh"):
        load_map("floor-plan", free_thresh=0.2)
    with pytest.raises(MapError, match="did you mean 'aws-hospital'"):
        load_map("aws-hospitl")
    with pytest.raises(MapError, match="drawn by code"):
        MAPS["floor-plan"].path()
    monkeypatch.chdir(tmp_path)
    (tmp_path / "floor-plan").write_text(_yaml_text(FIELDS) + "image: none.pgm\n")
    with pytest.raises(MapError, match=r"none\.pgm"):
        load_map(Path("floor-plan"))  # a Path is a file, whatever its name


# ------------------------------------------------------------------ floor plan


def test_floor_plan_shape_and_determinism():
    a, b = floor_plan(), floor_plan()
    assert a.shape == (800, 400) and a.resolution == 0.05 and a.origin == (0.0, 0.0, 0.0)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    occ = np.asarray(a.occupied)
    assert occ[0].all() and occ[-1].all() and occ[:, 0].all() and occ[:, -1].all()  # walls
    check_consistent(a)


@pytest.mark.parametrize("resolution", [0.05, 0.1])
def test_floor_plan_free_space_connected(resolution):
    m = floor_plan(resolution=resolution)
    labels, _ = ndimage.label(np.asarray(m.free))  # 4-connectivity
    names = [n for n in FLOOR_PLAN_POINTS if n != "unmapped_room"]
    pts = jnp.array([FLOOR_PLAN_POINTS[n] for n in names])
    assert np.all(np.asarray(m.is_free(pts))), names
    rc = np.asarray(m.world_to_cell(pts))
    ids = labels[rc[:, 0], rc[:, 1]]
    assert np.all(ids == ids[0]) and ids[0] > 0, dict(zip(names, ids, strict=True))
    unmapped = jnp.array(FLOOR_PLAN_POINTS["unmapped_room"])
    assert bool(m.contains(unmapped)) and not bool(m.is_free(unmapped))
    r, c = np.asarray(m.world_to_cell(unmapped))
    assert bool(m.unknown[r, c])


def test_floor_plan_walls_and_doors():
    m = floor_plan()
    assert bool(m.is_occupied(jnp.array([8.4, 1.0])))  # west corridor wall
    assert bool(m.is_free(jnp.array([8.4, 3.2])))  # the south-west ward's door
    assert bool(m.is_occupied(jnp.array([1.0, 1.7])))  # a bed
    narrow = floor_plan(door_width=0.0)
    assert not bool(narrow.is_free(jnp.array([8.4, 3.2])))


def test_floor_plan_origin_shift():
    shift = np.array([-5.0, -10.0])
    m = floor_plan(origin=(shift[0], shift[1], 0.0))
    p = jnp.asarray(np.array(FLOOR_PLAN_POINTS["ward_nw"]) + shift)
    assert bool(m.is_free(p))
    assert not bool(m.contains(jnp.asarray(np.array([19.9, 39.9]) + shift + 0.2)))
