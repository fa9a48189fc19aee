"""Opening input paths safely: stat before open, regular files and directories only, bounded reads.

A FIFO named as a recording would block ``open()`` forever, a symlink loop raises deep inside
``pathlib``, and a device or a multi-gigabyte "recipe" would be read without end. Every path a
user names goes through :func:`check_input` before anything opens it; small text inputs (recipes,
calibration files, training configs) are read with :func:`read_small`, YAML ones with :func:`read_yaml`.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path
from typing import Any

import yaml

from raydata.errors import InputError, RaydataError
from raydata.urls import names_scheme

#: YAML nodes a small input may expand to with every alias followed ("billion laughs" stops here)
MAX_YAML_NODES = 100_000
MAX_YAML_DEPTH = 100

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


def _expanded_size(node: yaml.Node, limit: int) -> int:
    """Nodes in the document with every alias expanded, counted up to ``limit`` (memoised per node,
    so a chain of aliases doubling at each level costs one visit per distinct node)."""
    sizes: dict[int, int] = {}

    def size(n: yaml.Node, depth: int) -> int:
        if id(n) in sizes:
            return sizes[id(n)]
        if depth > MAX_YAML_DEPTH:
            raise RecursionError
        total = 1
        if isinstance(n, yaml.SequenceNode):
            total += sum(size(c, depth + 1) for c in n.value)
        elif isinstance(n, yaml.MappingNode):
            total += sum(size(k, depth + 1) + size(v, depth + 1) for k, v in n.value)
        sizes[id(n)] = total = min(total, limit + 1)
        return total

    return size(node, 0)


def read_yaml(path: str | os.PathLike[str], limit: int, what: str, max_nodes: int = MAX_YAML_NODES) -> Any:
    """One small YAML document: bounded read, UTF-8, ``yaml.SafeLoader`` only (no tags, no code), and
    bounded alias expansion and nesting. An empty document is ``None``.

    Raises :class:`InputError` with one line naming the file and what is wrong.
    """
    raw = read_small(path, limit, what)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: a {what} is UTF-8 YAML text; byte {exc.start} is not (a binary file?)") from None
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        if _expanded_size(node, max_nodes) > max_nodes:
            raise InputError(f"{path}: {what} expands to more than {max_nodes} YAML nodes "
                             "(anchors and aliases repeated too often)")
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        first = str(exc).strip().splitlines()
        raise InputError(f"{path}: cannot read {what} (YAML: {' '.join(line.strip() for line in first[:4])})") from None
    except RecursionError:
        raise InputError(f"{path}: {what} nests more than {MAX_YAML_DEPTH} levels deep") from None
    finally:
        loader.dispose()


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
    if names_scheme(path):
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
