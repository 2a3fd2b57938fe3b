"""Result sets: whole or not at all, no temporaries left behind, umask permissions."""

from __future__ import annotations

import os
import stat

import pytest

from fscbf.studies._results import check_out, result_set, write_text


def _listing(folder):
    return sorted(p.name for p in folder.iterdir())


def test_a_failed_set_leaves_the_previous_one(tmp_path) -> None:
    with result_set(tmp_path) as stage:
        write_text(stage / "a.json", "old a")
        write_text(stage / "b.md", "old b")
    assert _listing(tmp_path) == ["a.json", "b.md"]
    with pytest.raises(RuntimeError), result_set(tmp_path) as stage:
        write_text(stage / "a.json", "new a")
        raise RuntimeError("the figure failed")
    assert _listing(tmp_path) == ["a.json", "b.md"]  # no stray temporaries
    assert (tmp_path / "a.json").read_text() == "old a"
    with pytest.raises(KeyboardInterrupt), result_set(tmp_path) as stage:
        write_text(stage / "b.md", "new b")
        raise KeyboardInterrupt
    assert (tmp_path / "b.md").read_text() == "old b"
    with result_set(tmp_path) as stage:
        write_text(stage / "a.json", "new a")
    assert (tmp_path / "a.json").read_text() == "new a"
    assert (tmp_path / "b.md").read_text() == "old b"  # files of other sets are kept


def test_files_get_the_umask_permissions(tmp_path) -> None:
    old = os.umask(0o022)
    try:
        with result_set(tmp_path / "out") as stage:
            write_text(stage / "summary.json", "{}")
    finally:
        os.umask(old)
    mode = stat.S_IMODE((tmp_path / "out" / "summary.json").stat().st_mode)
    assert mode == 0o644


def test_check_out_names_the_folder(tmp_path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ValueError, match="existing file"):
        check_out(f)
    with pytest.raises(ValueError, match="existing file"):
        check_out(f, create=False)
    with pytest.raises(ValueError, match="not a folder"):
        check_out(f / "sub", create=False)
    assert not (tmp_path / "new").exists()
    check_out(tmp_path / "new" / "deeper", create=False)  # checks, makes nothing
    assert not (tmp_path / "new").exists()
    assert check_out(tmp_path / "new" / "deeper").is_dir()
