"""Writing files so that a failure never leaves a partial or half-replaced one behind."""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def output_problem(path: str | Path, folder: bool = False, make_parents: bool = True) -> str | None:
    """Why ``path`` cannot be written as an output file (a folder when ``folder``), or None.

    Asked before any work, so that a bad path costs nothing and leaves nothing: an existing path
    of the wrong kind, a folder on the way that is a file, missing (unless the writer makes the
    parent folders, ``make_parents``) or not writable."""
    path = Path(path)
    if path.exists():
        if folder and not path.is_dir():
            return "is not a folder"
        if not folder and path.is_dir():
            return "is a directory"
        if not folder and not path.is_file():  # a rename over it would replace a device or a pipe
            return "is not a regular file"
        if folder:
            return None if os.access(path, os.W_OK | os.X_OK) else "folder is not writable"
    parent = path.absolute().parent
    if not parent.exists() and not make_parents:
        return f"folder {path.parent} does not exist"
    while not parent.exists():  # the folder the missing ones will be made in
        parent = parent.parent
    if not parent.is_dir():
        return f"{parent} is not a folder"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"folder {parent} is not writable"
    return None


def write_all_atomically(jobs, binary: bool = False) -> None:
    """Write each ``(path, write)`` through a temporary file beside its path, and rename them only
    once every one has been written: a failure leaves no file created or changed (and no temporary).
    ``write`` gets a text handle (UTF-8), or a binary one when ``binary``."""
    temps: list[tuple[str, Path]] = []
    try:
        for path, write in jobs:
            path = Path(path)
            if path.is_dir():  # a rename onto it would fail only after the others had been renamed
                raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(path))
            directory = path.parent if str(path.parent) else Path(".")
            try:
                fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
            except OSError as exc:  # name the file asked for, not the temporary
                raise OSError(exc.errno, exc.strerror, str(path)) from None
            temps.append((tmp, path))
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; a plain open would honour umask
            with os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", newline="", encoding="utf-8") as handle:
                write(handle)
        for tmp, path in temps:
            try:
                os.replace(tmp, path)
            except OSError as exc:  # name the file asked for, not the temporary
                raise OSError(exc.errno, exc.strerror, str(path)) from None
    except BaseException:
        for tmp, _ in temps:
            Path(tmp).unlink(missing_ok=True)
        raise


def write_atomically(path: str | Path, write, binary: bool = False) -> None:
    """Write through a temporary file beside ``path`` and rename: no partial file is ever left."""
    write_all_atomically([(path, write)], binary)


def write_json(path: str | Path, obj) -> None:
    """Write ``obj`` as indented JSON, atomically, creating the file's folder if needed."""
    import json

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_atomically(path, lambda h: json.dump(obj, h, indent=2))


def save_npz(path: str | Path, **arrays) -> None:
    """``numpy.savez`` of ``arrays`` (``numpy.load`` reads it), atomically, creating the file's
    folder if needed. Unlike ``numpy.savez`` the members carry a fixed time and come in the
    order given, so the same arrays give the same bytes."""
    import zipfile

    import numpy as np

    def write(handle) -> None:
        with zipfile.ZipFile(handle, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as archive:
            for name, value in arrays.items():
                info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                with archive.open(info, "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_atomically(path, write, binary=True)
