"""Files and folders a user asks to be written, checked before the work starts: a missing or
read-only folder is a one-line :class:`~daif_mav.errors.UsageError` naming the option and the
path, not a traceback (nor another option's name) once the flight is over."""

from __future__ import annotations

import os
from pathlib import Path

from daif_mav.errors import UsageError


def check_file(option: str, path) -> None:
    """``path`` (given with ``option``) can be written: its folder exists and is writable, and
    it is not itself a folder. Nothing is created."""
    if path is None:
        return
    p = Path(path).expanduser()
    folder = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise UsageError(f"{option} {path}: is a folder, not a file")
    if not folder.is_dir():
        raise UsageError(f"{option} {path}: no such folder {folder}")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UsageError(f"{option} {path}: cannot write into {folder}")


def make_folder(option: str, path) -> Path:
    """The folder ``path`` (given with ``option``), created with its parents if need be."""
    p = Path(path).expanduser()
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{option} {path}: cannot create the folder ({exc.strerror or exc})") from None
    if not os.access(p, os.W_OK | os.X_OK):
        raise UsageError(f"{option} {path}: cannot write into it")
    return p
