"""Checks of an output folder before any work starts, so a long run never ends in an error
about where its results should go."""

from __future__ import annotations

import os
from pathlib import Path

from .errors import InputError

# A folder still being written holds this file; readers refuse such a folder (a run killed
# before it renamed its staging folder into place leaves one behind).
INCOMPLETE_MARKER = ".sparseloc_incomplete"


def refuse_incomplete(folder: str | os.PathLike) -> None:
    """Raise InputError when ``folder`` is an output that was never completed."""
    if (Path(folder) / INCOMPLETE_MARKER).exists():
        raise InputError(folder, "an interrupted write (incomplete; it holds "
                                 f"{INCOMPLETE_MARKER}): simulate it again")


def check_output_dir(path: str | os.PathLike, option: str = "--out") -> Path:
    """``path`` as a Path, after checking that it is, or can be created as, a writable folder.

    Nothing is created. Raises:
        InputError: ``path`` is a file; a parent is a file; the nearest existing parent (or the
            folder itself) is not writable.
    """
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise InputError(p, f"{option} exists and is not a folder")
        if not os.access(p, os.W_OK | os.X_OK):
            raise InputError(p, f"{option} folder is not writable")
        return p
    parent = p.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(p, f"{option} cannot be created: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(p, f"{option} cannot be created: {parent} is not writable")
    return p


def check_output_file(path: str | os.PathLike, option: str = "--out") -> Path:
    """``path`` as a Path, after checking that it is not a folder and that its folder is, or
    can be created as, a writable folder (nothing is created)."""
    p = Path(path)
    if p.is_dir():
        raise InputError(p, f"{option} is a folder; give a file name")
    check_output_dir(p.absolute().parent, option)
    return p
