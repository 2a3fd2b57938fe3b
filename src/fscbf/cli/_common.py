"""What every command shares: the console, the error and exit-code convention, scenarios
with the options as overrides, the precision and the compilation cache (the options
several commands take are :mod:`._options`).

Exit codes: 0 done; 2 a usage error (a bad option, scenario file or value, named before
any computing); 130 interrupted (Ctrl-C; nothing written); 1 a run that failed (an error
while computing; `--debug` shows the traceback)."""

from __future__ import annotations

import functools
import inspect
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.markup import escape

from .. import _cache
from .._interrupt import Interrupted, defer_sigint
from ..schema import SchemaError
from ..studies import Scenario, ScenarioError

console = Console()

#: exit codes: a usage error, a failed run, an interrupted one
USAGE, FAILED, INTERRUPTED = 2, 1, 130

_DEBUG = {"on": False}

S = TypeVar("S", bound=Scenario)


def set_debug(on: bool) -> None:
    _DEBUG["on"] = on


def fail(hint: str, message: str) -> typer.BadParameter:
    """A usage error of option `hint`."""
    return typer.BadParameter(message, param_hint=hint)


def error(message: str, code: int) -> typer.Exit:
    """Print `message` as an error and end with `code`."""
    console.print(f"[red]Error:[/red] {escape(message)}", highlight=False)
    return typer.Exit(code)


def _option_of(fn: Callable[..., Any], message: str) -> str | None:
    """The option a library error names: a message starting with a backticked argument
    (`` `table_scene` must be ...``) is about the command's option of that name, if it has
    one."""
    m = re.match(r"`(\w+)`", message)
    if m is None or m.group(1) not in inspect.signature(fn).parameters:
        return None
    return "--" + m.group(1).replace("_", "-")


def guarded(fn: Callable[..., Any]) -> Callable[..., Any]:
    """A command under the exit-code convention (module docstring).

    The command runs under :func:`fscbf._interrupt.defer_sigint`: a Ctrl-C stops it at the
    next batch boundary (never inside XLA, whose abandoned work crashed the exit), leaves
    the previous result set as it was and ends in "interrupted; nothing written" on stderr
    and exit code 130; a second Ctrl-C ends the process at once. A bad value the library
    refuses before computing (a `ValueError`, a scenario error) is a usage error naming the
    option where the message names its argument; any other error is a failed run."""

    @functools.wraps(fn)
    def run(*args: Any, **kwargs: Any) -> Any:
        try:
            with defer_sigint():
                return fn(*args, **kwargs)
        except Interrupted:
            typer.echo("interrupted; nothing written", err=True)
            raise typer.Exit(INTERRUPTED) from None
        except (typer.Exit, typer.Abort, typer.BadParameter):
            raise
        except (ValueError, SchemaError) as err:
            if _DEBUG["on"]:
                raise
            hint = _option_of(fn, str(err))
            if hint is not None:
                raise fail(hint, str(err)) from None
            raise error(str(err), USAGE) from None
        except Exception as err:
            if _DEBUG["on"]:
                raise
            raise error(f"the run failed: {type(err).__name__}: {err}", FAILED) from None

    return run


def given(**values: Any) -> dict[str, Any]:
    """The overrides that were given: `None` values (and sections left empty) dropped."""
    out: dict[str, Any] = {}
    for k, v in values.items():
        if isinstance(v, Mapping):
            v = given(**v)
            if not v:
                continue
        if v is not None:
            out[k] = v
    return out


def scenario(schema: type[S], path: Path | None, options: Mapping[str, str], **overrides: Any) -> S:
    """The scenario file `path` (default the built-in one) with the options' `overrides`
    (``scenario.replace(**given(**overrides))``): a usage error of `--scenario` for the
    file, else of the option that set the key the problem is at (`options`: key path ->
    option, e.g. ``{"nominal.k_v": "--k-v"}``)."""
    try:
        sc = schema.load(path)
    except ScenarioError as err:
        raise fail("--scenario", str(err)) from None
    try:
        return sc.replace("options", **given(**overrides))
    except ScenarioError as err:
        for key, option in options.items():
            if err.key == key or err.key.startswith((key + ".", key + "[")):
                raise fail(option, f"{err.problem} ({err.key})") from None
        raise fail("--scenario", str(err)) from None


def x64(enable: bool) -> None:
    # the CLI is an application and may choose the precision (the library never does):
    # the studies run in float64 like the tests
    import jax

    jax.config.update("jax_enable_x64", enable)


def cache_dir() -> Path:
    """Where the CLI keeps JAX's persistent compilation cache: `$FSCBF_CACHE_DIR`, else
    `$XDG_CACHE_HOME/fscbf/jax`, else `~/.cache/fscbf/jax` (:func:`fscbf._cache.cache_dir`)."""
    return _cache.cache_dir()


def compilation_cache(enable: bool) -> None:
    """Keep compiled XLA programs in :func:`cache_dir`, capped at
    `$FSCBF_CACHE_MAX_SIZE` (default 1 GiB, least recently read entries evicted), unless
    `enable` is off or FSCBF_NO_CACHE is set; a cache directory the user chose for JAX is
    kept, with JAX's own cap for it (:func:`fscbf._cache.enable`)."""
    # the CLI is an application and may configure JAX (the library never does): a second
    # run of a command loads its XLA programs from disk instead of compiling them again
    if enable:
        try:
            _cache.enable()
        except ValueError as err:  # a bad FSCBF_CACHE_MAX_SIZE
            raise error(str(err), USAGE) from None
