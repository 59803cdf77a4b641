"""rl_service.runtime.atomic: a crash before or between the renames leaves the old whole.

The crash is a raise in ``os.replace`` / ``os.rename`` (monkeypatched): what is on disk at that
instant is what a kill there would leave. The kill-at-each-syscall tests of a whole
checkpoint (strace) are in ``tests/test_runstate.py``.
"""

from __future__ import annotations

import os

import pytest

from rl_service.runtime.atomic import aside, atomic_write, replace_folder


class Crash(RuntimeError):
    """Stands for a kill at the patched call."""


def test_atomic_write_replaces_the_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "state.json"
    atomic_write(path, b"old")
    atomic_write(path, b"new")
    assert path.read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


def test_a_crash_between_write_and_rename_leaves_the_old_file_intact(tmp_path, monkeypatch):
    path = tmp_path / "state.json"
    atomic_write(path, b"old")

    def crash(src, dst):
        raise Crash(f"killed before renaming {src} over {dst}")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(Crash):
        atomic_write(path, b"new, never renamed into place")
    assert path.read_bytes() == b"old"
    monkeypatch.undo()
    atomic_write(path, b"next")  # the stray temporary file is overwritten, not in the way
    assert path.read_bytes() == b"next"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


def _folder(path, text: str):
    path.mkdir()
    (path / "a.txt").write_text(text)
    (path / "sub").mkdir()
    (path / "sub" / "b.txt").write_text(text * 2)
    return path


def test_replace_folder_swaps_the_folder_and_removes_the_aside_copy(tmp_path):
    folder = tmp_path / "state"
    replace_folder(_folder(tmp_path / ".state.tmp", "old"), folder)
    replace_folder(_folder(tmp_path / ".state.tmp", "new"), folder)
    assert (folder / "a.txt").read_text() == "new"
    assert (folder / "sub" / "b.txt").read_text() == "newnew"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state"]


@pytest.mark.parametrize("crash_at", [1, 2])
def test_a_crash_at_either_rename_of_a_folder_leaves_the_old_one_whole(
    tmp_path, monkeypatch, crash_at
):
    """Rename 1 moves the old folder aside, rename 2 the new one into place: a crash at
    the first leaves the old folder where it was, at the second only its aside copy."""
    folder = tmp_path / "state"
    replace_folder(_folder(tmp_path / ".state.tmp", "old"), folder)
    real, calls = os.rename, []

    def rename(src, dst):
        calls.append((src, dst))
        if len(calls) == crash_at:
            raise Crash(f"killed at rename {crash_at}")
        real(src, dst)

    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(Crash):
        replace_folder(_folder(tmp_path / ".state.tmp", "new"), folder)
    whole = folder if crash_at == 1 else aside(folder)
    assert folder.exists() == (crash_at == 1)
    assert (whole / "a.txt").read_text() == "old"
    assert (whole / "sub" / "b.txt").read_text() == "oldold"
