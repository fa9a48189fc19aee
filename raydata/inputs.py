"""Opening input paths safely: stat before open, regular files and directories only, bounded reads.

A FIFO named as a recording would block ``open()`` forever, a symlink loop raises deep inside
``pathlib``, and a device or a multi-gigabyte "recipe" would be read without end. Every path a
user names goes through :func:`check_input` before anything opens it; small text inputs (recipes,
calibration files) are read with :func:`read_small`.
"""

from __future__ import annotations

import errno
import os
import re
import stat
from pathlib import Path

from raydata.errors import InputError, RaydataError

_KINDS = {stat.S_IFIFO: "a FIFO (named pipe)", stat.S_IFSOCK: "a socket", stat.S_IFCHR: "a character device",
          stat.S_IFBLK: "a block device"}


def check_input(path: str | os.PathLike[str], *, directory_ok: bool = True) -> os.stat_result:
    """``os.stat`` of ``path`` (links followed) if it is a regular file (or a directory when allowed).

    Raises :class:`InputError` with one line naming the path: missing, symlink loop, not
    accessible, or a FIFO / socket / device (which would block or never end).
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file or directory") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise InputError(f"{path}: symlink loop (the link points back at itself)") from None
        raise InputError(f"{path}: cannot access ({exc.strerror or exc})") from None
    if stat.S_ISREG(st.st_mode) or (directory_ok and stat.S_ISDIR(st.st_mode)):
        return st
    kind = "a directory" if stat.S_ISDIR(st.st_mode) else _KINDS.get(stat.S_IFMT(st.st_mode), "not a regular file")
    raise InputError(f"{path}: is {kind}, not a {'file or directory' if directory_ok else 'regular file'}")


def read_small(path: str | os.PathLike[str], limit: int, what: str) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes (``what`` names it in errors)."""
    st = check_input(path, directory_ok=False)
    if st.st_size > limit:
        raise InputError(f"{path}: {what} of {st.st_size} bytes is larger than the {limit} bytes allowed")
    try:
        with open(path, "rb") as f:
            data = f.read(limit + 1)  # a file that grew after stat is still read boundedly
    except OSError as exc:
        raise InputError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    if len(data) > limit:
        raise InputError(f"{path}: {what} is larger than the {limit} bytes allowed")
    return data


def resolved(path: str | os.PathLike[str]) -> Path:
    """``Path(path).resolve()`` that reports a symlink loop as :class:`InputError` (Python 3.11 raises RuntimeError)."""
    try:
        return Path(path).resolve()
    except (RuntimeError, OSError) as exc:
        raise InputError(f"{path}: cannot resolve the path ({exc})") from None


def display_path(path: str | os.PathLike[str]) -> str:
    """The resolved absolute path for ids and messages; the absolute path as given if it cannot be resolved."""
    try:
        return str(Path(path).resolve())
    except (RuntimeError, OSError):
        return os.path.abspath(path)


_URL_SCHEME = re.compile(r"[A-Za-z][A-Za-z0-9+.-]+:")


def check_new_output(path: str | os.PathLike[str], *, directory: bool,
                     error: type[RaydataError] = InputError) -> Path:
    """``path`` as a place to create an output file (``directory=False``) or directory: nothing may
    be there yet (an empty directory is fine for a directory), not even a dangling symlink, and the
    nearest existing ancestor must be a directory. Refuses with ``error``, one line naming the path,
    before anything is written, so a mistyped ``-o`` never replaces a user's file."""
    what = "directory" if directory else "file"
    if not str(path).strip():
        raise error(f"the output path is empty; name a new output {what}")
    p = Path(path)
    # "s3://b/x" (pathlib makes it "s3:/b/x") would quietly become a local folder named "s3:".
    if "://" in str(path) or (p.parts and _URL_SCHEME.fullmatch(p.parts[0])):
        raise error(f"{path}: this command writes local files only; write to a local path and copy it up")
    if p.is_symlink() and not p.exists():
        raise error(f"{path}: is a symlink to a missing target; choose a new output {what}")
    if p.exists():
        if directory and p.is_dir() and not any(p.iterdir()):
            return p
        raise error(f"{path}: exists{' and is not an empty directory' if directory else ''}; "
                    f"choose a new output {what}")
    for ancestor in p.absolute().parents:
        if ancestor.exists():
            if not ancestor.is_dir():
                raise error(f"{path}: {ancestor} is a file, not a directory")
            break
    return p
