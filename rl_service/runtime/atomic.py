"""Files and folders replaced so that a kill at any instruction leaves the old one or the new.

:func:`atomic_write` replaces a file: the bytes go to ``.<name>.tmp`` beside it, fsynced,
renamed over the file (``os.replace``), the folder fsynced. A kill before the rename leaves
the old file (and a stray temporary one, overwritten by the next write); after it, the new.

:func:`replace_folder` replaces a folder by one written beside it (every file and folder in
it fsynced first): the old folder is renamed aside to ``.<name>.old``, the new one into
place, the parent fsynced, the old one removed. A folder cannot be renamed over another,
so for the instant between the two renames only the aside copy is whole: a reader looks
there when the folder is missing (:func:`aside`). :func:`fsync_path` and
:func:`fsync_tree` fsync a file or folder, and everything under a folder.

Used by the learner's run folder (:mod:`learner.grpo.runstate`), the SFT resume state
(:mod:`learner.sft.resume`) and the inference server's version floor.

Offers:
    atomic_write, replace_folder, aside, fsync_path, fsync_tree.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

__all__ = ["aside", "atomic_write", "fsync_path", "fsync_tree", "replace_folder"]


def fsync_path(path: Path) -> None:
    """Flush a file or a folder to disk (a folder: its entries, i.e. the renames into it)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(folder: Path) -> None:
    """Flush every file and folder under ``folder`` to disk, then ``folder`` itself."""
    for p in sorted(folder.rglob("*")):
        fsync_path(p)
    fsync_path(folder)


def atomic_write(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data``: temporary file, fsync, rename, fsync of the folder."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with tmp.open("wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_path(path.parent)


def aside(folder: Path) -> Path:
    """``.<name>.old`` beside ``folder``: where :func:`replace_folder` puts the old one."""
    return folder.with_name(f".{folder.name}.old")


def replace_folder(tmp: Path, folder: Path) -> None:
    """Replace ``folder`` (absent or not) with the folder ``tmp`` written beside it.

    ``tmp`` is fsynced whole first; then the old folder goes aside (:func:`aside`), ``tmp``
    is renamed into place, the parent fsynced and the aside copy removed. At every instant
    ``folder`` or its aside copy is a whole folder, the old one or the new.
    """
    fsync_tree(tmp)
    old = aside(folder)
    shutil.rmtree(old, ignore_errors=True)
    if folder.exists():  # rename aside, then into place: one of the two is always whole
        os.rename(folder, old)
    os.rename(tmp, folder)
    fsync_path(folder.parent)
    shutil.rmtree(old, ignore_errors=True)
