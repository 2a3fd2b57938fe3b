"""`fscbf cache info|clear`: the persistent compilation cache the commands keep
(:mod:`fscbf._cache`: `$FSCBF_CACHE_DIR`, capped at `$FSCBF_CACHE_MAX_SIZE`, default
1 GiB)."""

from __future__ import annotations

from pathlib import Path

import typer

from .. import _cache
from ._common import console, guarded

app = typer.Typer(
    help="The compilation cache the commands keep on disk: where, how big, clear it.",
    no_args_is_help=True,
)


def _size(n: int) -> str:
    """`n` bytes in binary units, as `3.4 MiB (3565158 bytes)`."""
    value, unit = float(n), "bytes"
    for next_unit in ("KiB", "MiB", "GiB", "TiB"):
        if value < 1024:
            break
        value, unit = value / 1024, next_unit
    return f"{n} bytes" if unit == "bytes" else f"{value:.1f} {unit} ({n} bytes)"


def _where() -> tuple[Path, int, bool]:
    """`(directory, cap, on)` as this run's JAX settings have them (the main callback set
    them from the environment and `--cache/--no-cache`); off: fscbf's directory and cap."""
    import jax

    if jax.config.jax_compilation_cache_dir:
        path = Path(jax.config.jax_compilation_cache_dir).expanduser()
        return path, jax.config.jax_compilation_cache_max_size, True
    return _cache.cache_dir(), _cache.max_size(), False


@app.command("info")
@guarded
def info() -> None:
    """Print the cache's directory, whether the commands use it, its entries (compiled
    programs), their size and the cap."""
    path, cap, on = _where()
    got = _cache.info(path, cap)
    state = "on" if on else "off (--no-cache or FSCBF_NO_CACHE)"
    limit = (
        "none" if cap == -1 else f"{_size(cap)}, the least recently read entries evicted beyond it"
    )
    console.print(f"directory: {got.path}", highlight=False)
    console.print(f"state: {state}", highlight=False)
    console.print(f"entries: {got.entries}", highlight=False)
    console.print(f"size: {_size(got.size)}", highlight=False)
    console.print(f"cap: {limit}", highlight=False)


@app.command("clear")
@guarded
def clear() -> None:
    """Remove every entry of the cache (the next run of each command compiles again);
    nothing else in its directory is touched."""
    path, cap, _ = _where()
    size = _cache.info(path, cap).size
    n = _cache.clear(path)
    console.print(f"removed {n} entries ({_size(size)}) from {path}", highlight=False)
