"""fscbf.schema's value checks (the loader itself is exercised through the studies'
scenarios in test_scenario.py and the ROS parameters in test_ros2.py)."""

import dataclasses
import math
from collections.abc import Iterator

import pytest

from fscbf import schema
from fscbf.schema import Problem, SchemaError, finite, in_range


@dataclasses.dataclass(frozen=True, kw_only=True)
class Limits(schema.Section):
    count: int = 3
    speed: float = -0.5
    offset: tuple[float, float] = (0.0, 1.0)

    def validate(self) -> Iterator[Problem]:
        yield from in_range(self, "count", lo=1, hi=10)
        yield from in_range(self, "speed", hi=0)
        yield from finite(self, "offset")


@pytest.mark.parametrize("v", [0.0, -1.5, 2, 1e300])
def test_finite_accepts_finite_numbers(v):
    assert list(finite(Limits(offset=(v, v)), "offset")) == []


@pytest.mark.parametrize("v", [math.nan, math.inf, -math.inf])
def test_finite_names_each_bad_element(v):
    with pytest.raises(SchemaError) as err:
        Limits(offset=(0.0, v))
    assert (err.value.source, err.value.key) == ("<Limits>", "offset[1]")
    assert err.value.problem == f"expected a finite number, got {v!r}"


@pytest.mark.parametrize(
    "lo, hi, strict, ok, bad, expected",
    [
        (1, 10, False, [1, 5, 10], [0, 11, math.nan], "a number in [1, 10]"),
        (1, 10, True, [2, 9.5], [1, 10], "a number in (1, 10)"),
        (0, None, False, [0, 1e9], [-1, math.inf, math.nan], "a finite number >= 0"),
        (0, None, True, [1e-9], [0, math.inf], "a finite number > 0"),
        (None, 0, False, [0, -3.0], [0.1, -math.inf], "a finite number <= 0"),
        (None, 0, True, [-1e-9], [0, -math.inf], "a finite number < 0"),
        (None, None, False, [-1e9, 1e9], [math.nan, math.inf], "a finite number"),
    ],
)
def test_in_range_checks_each_bound_and_says_which(lo, hi, strict, ok, bad, expected):
    for v in ok:
        section = Limits(offset=(v, v))
        assert list(in_range(section, "offset", lo=lo, hi=hi, strict=strict)) == []
    for v in bad:
        section = Limits()
        object.__setattr__(section, "speed", v)  # bypass the section's own checks
        assert list(in_range(section, "speed", lo=lo, hi=hi, strict=strict)) == [
            ("speed", f"expected {expected}, got {schema._show(v)}")
        ]


def test_in_range_problems_reach_the_loader_with_the_key_path():
    with pytest.raises(
        SchemaError, match=r"^f\.toml: count: expected a number in \[1, 10\], got 0$"
    ):
        schema.parse({"count": 0}, Limits, "f.toml")
    with pytest.raises(
        SchemaError, match=r"^f\.toml: speed: expected a finite number <= 0, got 0\.5$"
    ):
        schema.parse({"speed": 0.5}, Limits, "f.toml")
    assert schema.parse({"count": 10, "speed": 0, "offset": [1, 2]}, Limits) == Limits(
        count=10, speed=0.0, offset=(1.0, 2.0)
    )
