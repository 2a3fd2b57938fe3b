"""Typed, validated settings files: one schema language for the studies' TOML scenarios and
the ROS 2 nodes' parameter files.

A schema is a frozen dataclass whose type hints say what the file must hold: nested
sections are nested dataclasses, ``[[arrays of tables]]`` are tuples of dataclasses, arrays
are tuples. :func:`load` reads a TOML file and :func:`parse` an in-memory table (a TOML
document, a YAML mapping) into such a schema; anything that does not fit (a missing or
unknown key, a wrong type or length, a bad value) is a :class:`SchemaError` (or the root
schema's `ERROR` subclass) naming the source, the full key path (``fs.alpha_v``,
``table1.scenes[1].ranges.k_v``; array indices count from 0) and what was expected vs what
came.

Supported field types: ``float`` (an integer is accepted and converted; a boolean never is),
``int``, ``str``, ``bool``, ``tuple[X, ...]``, fixed-length tuples such as
``tuple[float, float]``, ``dict[str, X]``, nested dataclasses, ``X | None`` and ``Any``
(taken as it comes: free-form details of a result). A field with a default is optional.

Value checks beyond the type live in a :class:`Section`'s :meth:`~Section.validate`, which
yields ``(key relative to the section, message)`` problems; the section runs it on
construction (so ``dataclasses.replace`` is checked too) and the loader prefixes the
section's path. :func:`positive`, :func:`finite`, :func:`in_range`, :func:`increasing`,
:func:`one_of` and :func:`nonempty` cover the common cases. :func:`as_data` turns a schema
instance back into the table it was read from, so that
``parse(merge(as_data(s), overrides), type(s))`` is the one way to
change settings (:meth:`Section.replace`).
"""

import dataclasses
import difflib
import functools
import math
import os
import re
import tomllib
import types
import typing
from collections.abc import Iterable, Iterator, Mapping, Sequence
from typing import Any, ClassVar, Self, TypeVar

__all__ = [
    "Problem",
    "SchemaError",
    "Section",
    "as_data",
    "finite",
    "in_range",
    "increasing",
    "load",
    "nonempty",
    "one_of",
    "parse",
    "positive",
    "problem",
    "toml_key",
]

T = TypeVar("T")

#: ``(key relative to its section, what was expected vs what came)``
Problem = tuple[str, str]


class SchemaError(ValueError):
    """A settings file or table that cannot be read or does not fit its schema.

    `source` is the file (or ``<...>`` for in-memory data), `key` the full key path (empty
    for a file-level problem such as a TOML syntax error) and `problem` what is wrong."""

    def __init__(self, source: str, key: str, problem: str) -> None:
        # all three as args, so the exception pickles and compares like the builtins
        super().__init__(source, key, problem)
        self.source, self.key, self.problem = source, key, problem

    def __str__(self) -> str:
        where = f"{self.source}: {self.key}" if self.key else self.source
        return f"{where}: {self.problem}"


# ---------------------------------------------------------------- loading


def _error(schema: type) -> type[SchemaError]:
    return getattr(schema, "ERROR", SchemaError)


def load(path: str | os.PathLike[str], schema: type[T]) -> T:
    """Read the TOML file `path` into the dataclass `schema`; raise :class:`SchemaError`
    (the schema's `ERROR`, naming the file and the key) if it cannot be read or does not
    fit."""
    source, error = os.fspath(path), _error(schema)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as e:
        raise error(source, "", f"cannot read the file: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise error(source, "", f"invalid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise error(source, "", f"invalid TOML: not UTF-8 ({e.reason})") from None
    return parse(data, schema, source)


def parse(data: Mapping[str, Any], schema: type[T], source: str = "<data>") -> T:
    """Convert the table `data` (as from :func:`tomllib.load` or a YAML mapping) into the
    dataclass `schema`; `source` names the data in error messages, raised as the schema's
    `ERROR` (a :class:`SchemaError`)."""
    if not (isinstance(schema, type) and dataclasses.is_dataclass(schema)):
        raise TypeError(f"`schema` must be a dataclass type; got {schema!r}.")
    error = _error(schema)
    try:
        return typing.cast(T, _convert(data, schema, "", source))
    except SchemaError as e:
        if isinstance(e, error):
            raise
        raise error(e.source, e.key, e.problem) from None


def as_data(section: Any) -> dict[str, Any]:
    """The table a schema instance is read from (tuples as lists, absent options left
    out): ``parse(as_data(s), type(s)) == s``."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return as_data(v)
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        if isinstance(v, Mapping):
            return {k: plain(x) for k, x in v.items()}
        return v

    return {
        f.name: plain(getattr(section, f.name))
        for f in dataclasses.fields(section)
        if f.init and getattr(section, f.name) is not None
    }


def _merge(data: dict[str, Any], overrides: Mapping[str, Any], path: str) -> dict[str, Any]:
    out = dict(data)
    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(out[key], value, _join(path, key))
        elif value is None:
            out.pop(key, None)
        else:
            out[key] = value
    return out


def _convert(value: Any, tp: Any, path: str, source: str) -> Any:
    """`value` as the type hint `tp`, or a SchemaError at `path`."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:  # free-form data (a result's details), taken as it comes
        return value
    if origin in (types.UnionType, typing.Union):
        return _convert(value, _optional(tp), path, source) if value is not None else None
    if tp is bool or tp is str:
        if not isinstance(value, tp):
            _mismatch(value, tp, path, source)
        return value
    if tp is int:
        # bool is an int subclass, but `true` is never a count
        if not isinstance(value, int) or isinstance(value, bool):
            _mismatch(value, tp, path, source)
        return value
    if tp is float:
        if not isinstance(value, int | float) or isinstance(value, bool):
            _mismatch(value, tp, path, source)
        return float(value)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            _mismatch(value, tp, path, source)
        return _table(value, tp, path, source)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            _mismatch(value, tp, path, source)
        if len(args) == 2 and args[1] is Ellipsis:
            items = (args[0],) * len(value)
        elif len(value) != len(args):
            _mismatch(value, tp, path, source)
        else:
            items = args
        return tuple(
            _convert(v, t, f"{path}[{i}]", source)
            for i, (v, t) in enumerate(zip(value, items, strict=True))
        )
    if origin is dict and args and args[0] is str:
        if not isinstance(value, Mapping):
            _mismatch(value, tp, path, source)
        return {k: _convert(v, args[1], _join(path, toml_key(k)), source) for k, v in value.items()}
    # a schema bug, not a file's
    raise TypeError(f"unsupported schema field type {tp!r} (at `{path or '<root>'}`).")


def _table(value: Mapping[str, Any], schema: type, path: str, source: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(schema) if f.init}
    hints = _hints(schema)
    # unknown keys first: a typo'd key would otherwise surface as a "missing" one
    for key in value:
        if key not in fields:
            close = difflib.get_close_matches(key, fields, n=1)
            hint = f"did you mean '{close[0]}'? " if close else ""
            raise SchemaError(
                source,
                _join(path, toml_key(key)),
                f"unknown key; {hint}expected one of: {', '.join(sorted(fields))}",
            )
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key = _join(path, name)
        if name in value:
            kwargs[name] = _convert(value[name], hints[name], key, source)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise SchemaError(source, key, f"missing required key; expected {_expect(hints[name])}")
    try:
        return schema(**kwargs)
    except SchemaError as e:
        # raised by this section's own checks, with a key relative to it
        raise SchemaError(source, _join(path, e.key), e.problem) from None


@functools.cache
def _hints(schema: type) -> dict[str, Any]:
    return typing.get_type_hints(schema)


def _optional(tp: Any) -> Any:
    """`X` of `X | None`; other unions are not supported."""
    args = typing.get_args(tp)
    inner = [a for a in args if a is not type(None)]
    if len(args) != 2 or len(inner) != 1:
        raise TypeError(f"unsupported schema field type {tp!r}: only `X | None` unions.")
    return inner[0]


def _mismatch(value: Any, tp: Any, path: str, source: str) -> typing.NoReturn:
    raise SchemaError(source, path, f"expected {_expect(tp)}, got {_kind(value)} {_show(value)}")


_NAMES: dict[Any, tuple[str, str]] = {
    bool: ("a boolean", "booleans"),
    int: ("an integer", "integers"),
    float: ("a number", "numbers"),
    str: ("a string", "strings"),
}


def _expect(tp: Any, plural: bool = False) -> str:
    """What a TOML value of type `tp` looks like, in words."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (types.UnionType, typing.Union):
        return _expect(_optional(tp), plural)
    if tp in _NAMES:
        return _NAMES[tp][plural]
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return "tables" if plural else "a table"
    if origin is dict:
        inner = f"of {_expect(args[1], True)}"
        return f"tables {inner}" if plural else f"a table {inner}"
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            inner = _expect(args[0], True)
        elif len(args) >= 2 and len(set(args)) == 1:
            inner = f"{len(args)} {_expect(args[0], True)}"
        else:
            inner = f"{len(args)} items ({', '.join(_expect(a) for a in args)})"
        return f"arrays of {inner}" if plural else f"an array of {inner}"
    return repr(tp)


def _kind(value: Any) -> str:
    """The TOML kind of `value`, with its article."""
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a float"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list | tuple):
        return f"an array of length {len(value)}"
    if isinstance(value, Mapping):
        return "a table"
    return f"a {type(value).__name__}"  # dates and times


def _show(value: Any, limit: int = 60) -> str:
    """`value` as TOML would write it, shortened."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, list | tuple):
        text = "[" + ", ".join(_show(v, limit) for v in value) + "]"
    elif isinstance(value, Mapping):
        text = "{" + ", ".join(f"{toml_key(k)} = {_show(v, limit)}" for k, v in value.items()) + "}"
    else:
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def toml_key(name: str) -> str:
    """A TOML key as written in a dotted path (quoted unless bare)."""
    return name if re.fullmatch(r"[A-Za-z0-9_-]+", name) else '"' + name.replace('"', '\\"') + '"'


def _join(path: str, key: str) -> str:
    if not path or not key:
        return path or key
    return path + key if key.startswith("[") else f"{path}.{key}"


# ---------------------------------------------------------------- value checks


class Section:
    """Base of a schema section: runs :meth:`validate` on construction and raises the first
    problem as its `ERROR` (a :class:`SchemaError`; the loader prefixes the file and the
    section's path; constructed in code, the source is ``<ClassName>``)."""

    ERROR: ClassVar[type[SchemaError]] = SchemaError

    def __post_init__(self) -> None:
        for key, message in self.validate():
            raise self.ERROR(f"<{type(self).__name__}>", key, message)

    def replace(self, source: str = "<overrides>", **overrides: Any) -> Self:
        """These settings with `overrides` (field name -> value; a section's field takes a
        mapping of its own overrides, e.g. ``fs={"method": "exact"}``; `None` restores an
        optional field's default), read and checked as a file would be: a bad value is
        this schema's `ERROR` naming `source` and the key."""
        data = _merge(as_data(self), overrides, "")
        return parse(data, type(self), source)

    def validate(self) -> Iterable[Problem]:
        """Problems beyond the types: ``(key relative to this section, message)``."""
        return ()


def problem(key: str, expected: str, got: Any) -> Problem:
    """The problem ``key: expected <expected>, got <got>``."""
    return key, f"expected {expected}, got {_show(got)}"


def _elements(section: Any, name: str) -> Iterator[tuple[str, Any]]:
    """`(key, value)` of a scalar field, or of each element of a tuple field."""
    value = getattr(section, name)
    if isinstance(value, tuple):
        yield from ((f"{name}[{i}]", v) for i, v in enumerate(value))
    else:
        yield name, value


def positive(section: Any, *names: str, allow_zero: bool = False) -> Iterator[Problem]:
    """Each named field (or each element of a tuple field) finite and > 0 (>= 0)."""
    bound = ">= 0" if allow_zero else "> 0"
    for name in names:
        for key, v in _elements(section, name):
            if not (math.isfinite(v) and (v >= 0 if allow_zero else v > 0)):
                yield problem(key, f"a finite number {bound}", v)


def finite(section: Any, *names: str) -> Iterator[Problem]:
    """Each named field (or each element of a tuple field) finite (not NaN or infinite)."""
    for name in names:
        for key, v in _elements(section, name):
            if not math.isfinite(v):
                yield problem(key, "a finite number", v)


def in_range(
    section: Any,
    *names: str,
    lo: float | None = None,
    hi: float | None = None,
    strict: bool = False,
) -> Iterator[Problem]:
    """Each named field (or each element of a tuple field) finite and in ``[lo, hi]``
    (``(lo, hi)`` if `strict`); a bound of `None` is no bound."""
    below, above = ("<", ">") if strict else ("<=", ">=")
    if lo is not None and hi is not None:
        brackets = "()" if strict else "[]"
        expected = f"a number in {brackets[0]}{_show(lo)}, {_show(hi)}{brackets[1]}"
    elif lo is not None:
        expected = f"a finite number {above} {_show(lo)}"
    elif hi is not None:
        expected = f"a finite number {below} {_show(hi)}"
    else:
        expected = "a finite number"
    for name in names:
        for key, v in _elements(section, name):
            ok = math.isfinite(v)
            if ok and lo is not None:
                ok = v > lo if strict else v >= lo
            if ok and hi is not None:
                ok = v < hi if strict else v <= hi
            if not ok:
                yield problem(key, expected, v)


def increasing(section: Any, lo: str, hi: str, strict: bool = True) -> Iterator[Problem]:
    """Field `hi` > (>=) field `lo`, elementwise for tuples; reported at `hi`."""
    op = ">" if strict else ">="
    for (lo_key, a), (hi_key, b) in zip(
        _elements(section, lo), _elements(section, hi), strict=True
    ):
        if not (b > a if strict else b >= a):
            yield problem(hi_key, f"{op} {lo_key} = {_show(a)}", b)


def one_of(section: Any, name: str, choices: Sequence[str]) -> Iterator[Problem]:
    """Field `name` one of `choices` (with the closest as a suggestion)."""
    value = getattr(section, name)
    if value not in choices:
        close = difflib.get_close_matches(value, choices, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        key, message = problem(name, "one of " + ", ".join(map(repr, choices)), value)
        yield key, message + hint


def nonempty(section: Any, *names: str) -> Iterator[Problem]:
    for name in names:
        if not getattr(section, name):
            yield problem(name, "a non-empty array", getattr(section, name))
