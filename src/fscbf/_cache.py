"""JAX's persistent compilation cache as the `fscbf` command keeps it (and a Ray worker
that a sweep starts from such a process, each on its own node): where it is, its size cap,
what it holds.

The library never turns the cache on by itself; the command line does (an application may
configure JAX), and :func:`fscbf.sim.sweep`'s Ray workers do where the driver has a cache.

- Directory (:func:`cache_dir`): `$FSCBF_CACHE_DIR`, else `$XDG_CACHE_HOME/fscbf/jax`,
  else `~/.cache/fscbf/jax`, resolved on the machine that compiles (a Ray worker on a
  remote node takes its own node's environment and home, never the driver's path). A
  `JAX_COMPILATION_CACHE_DIR` the user set wins.
- Size cap (:func:`max_size`): `$FSCBF_CACHE_MAX_SIZE` (bytes, or with a unit: `512M`,
  `2G`, `1GiB`; `-1` no cap), default :data:`DEFAULT_MAX_SIZE` (1 GiB). JAX evicts the
  least recently read entries when a new one would pass it (LRU: JAX's
  `jax_compilation_cache_max_size`). A directory the user chose for JAX keeps JAX's own
  cap (`JAX_COMPILATION_CACHE_MAX_SIZE`, none by default).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import re
from pathlib import Path

__all__ = [
    "DEFAULT_MAX_SIZE",
    "CacheInfo",
    "cache_dir",
    "clear",
    "enable",
    "info",
    "max_size",
    "parse_size",
]

#: the cache's default size cap (bytes): 1 GiB, some 300-3000 compiled programs
DEFAULT_MAX_SIZE = 1 << 30

#: the file suffixes of JAX's cache entries (`<key>-cache`) and their read times
#: (`<key>-atime`, written while a cap is set)
_CACHE, _ATIME = "-cache", "-atime"

_UNITS = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def cache_dir() -> Path:
    """Where fscbf keeps JAX's persistent compilation cache on this machine:
    `$FSCBF_CACHE_DIR`, else `$XDG_CACHE_HOME/fscbf/jax`, else `~/.cache/fscbf/jax`."""
    if os.environ.get("FSCBF_CACHE_DIR"):
        return Path(os.environ["FSCBF_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "fscbf" / "jax"


def parse_size(text: str) -> int:
    """Bytes of a size such as `1073741824`, `512M`, `2G`, `1.5GiB` (binary units) or `-1`
    (no cap); a `ValueError` naming `FSCBF_CACHE_MAX_SIZE` otherwise."""
    if text.strip() == "-1":
        return -1
    m = re.fullmatch(r"\s*(\d+(?:\.\d*)?)\s*([KMGT]?)(?:i?B)?\s*", text, flags=re.IGNORECASE)
    if m is None:
        raise ValueError(
            f"`FSCBF_CACHE_MAX_SIZE` must be a size in bytes (e.g. 1073741824, 512M, 2G) "
            f"or -1 (no cap); got {text!r}."
        )
    return int(float(m.group(1)) * _UNITS[m.group(2).upper()])


def max_size() -> int:
    """The cache's size cap in bytes on this machine: `$FSCBF_CACHE_MAX_SIZE` (see
    :func:`parse_size`), default :data:`DEFAULT_MAX_SIZE`; -1: no cap."""
    text = os.environ.get("FSCBF_CACHE_MAX_SIZE", "")
    return parse_size(text) if text.strip() else DEFAULT_MAX_SIZE


def disabled() -> bool:
    """`FSCBF_NO_CACHE` is set (to anything but `0` or empty)."""
    return os.environ.get("FSCBF_NO_CACHE", "") not in ("", "0")


def _entries(path: Path) -> list[Path]:
    return sorted(path.glob(f"*{_CACHE}")) if path.is_dir() else []


def _backfill_read_times(path: Path) -> None:
    """Give every entry without a read time (written while no cap was set: by an earlier
    fscbf, or with `FSCBF_CACHE_MAX_SIZE=-1`) its file's modification time, which JAX's
    LRU eviction needs for every entry (without it every new entry failed to write)."""
    for entry in _entries(path):
        atime = entry.with_name(entry.name[: -len(_CACHE)] + _ATIME)
        if not atime.exists():
            try:
                atime.write_bytes(entry.stat().st_mtime_ns.to_bytes(8, "little"))
            except OSError:  # a read-only or vanished entry: JAX copes with the rest
                pass


def enable(path: Path | None = None) -> Path | None:
    """Turn JAX's persistent compilation cache on in `path` (default :func:`cache_dir`),
    capped at :func:`max_size` (LRU) and with every program kept (JAX skips those that
    compile in under 1 s by default). A cache directory the user gave JAX
    (`JAX_COMPILATION_CACHE_DIR`) is theirs: kept with JAX's own settings for it (its cap
    `JAX_COMPILATION_CACHE_MAX_SIZE`, none by default). Does nothing where `FSCBF_NO_CACHE`
    is set; a bad `FSCBF_CACHE_MAX_SIZE` is a `ValueError` before JAX is touched. Returns
    the directory in use, None if off."""
    if disabled():
        return None
    import jax

    cap = max_size()
    if cap != -1 and importlib.util.find_spec("filelock") is None:
        cap = -1  # JAX's LRU eviction needs filelock (a dependency of fscbf): no cap without
    if jax.config.jax_compilation_cache_dir:  # set by the user (JAX_COMPILATION_CACHE_DIR)
        return Path(jax.config.jax_compilation_cache_dir).expanduser()
    where = (path or cache_dir()).expanduser()
    if cap != -1:
        _backfill_read_times(where)  # before JAX first writes there with a cap
    jax.config.update("jax_compilation_cache_max_size", cap)
    jax.config.update("jax_compilation_cache_dir", str(where))
    # a warm `crowd table1 --samples 2` took 6.2 s with every program, 6.7 s with those
    # over 0.1 s: keep them all
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return where


@dataclasses.dataclass(frozen=True)
class CacheInfo:
    """A cache directory's contents: `path`, `entries` (compiled programs), `size`
    (bytes of the entries) and `cap` (bytes, -1: none)."""

    path: Path
    entries: int
    size: int
    cap: int


def info(path: Path | None = None, cap: int | None = None) -> CacheInfo:
    """What the cache at `path` (default :func:`cache_dir`) holds, with the cap `cap`
    (default :func:`max_size`)."""
    path = path or cache_dir()
    entries = _entries(path)
    size = sum(e.stat().st_size for e in entries)
    return CacheInfo(path, len(entries), size, max_size() if cap is None else cap)


def clear(path: Path | None = None) -> int:
    """Remove every entry of the cache at `path` (default :func:`cache_dir`) and its read
    time; nothing else in the directory is touched. Returns the number of entries
    removed."""
    path = path or cache_dir()
    if not path.is_dir():
        return 0
    entries = _entries(path)
    for f in [*entries, *path.glob(f"*{_ATIME}")]:
        f.unlink(missing_ok=True)
    return len(entries)
