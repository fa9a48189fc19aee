"""Other projects' dataset formats and viewers: LeRobot v3 export/import, rerun recordings.

Each format module imports its libraries (pyarrow and PyAV for LeRobot, rerun-sdk for viewing)
through :func:`raydata.optional.require_package` when used, so a core install still loads the CLI.
"""

import contextlib
import os
import shutil
import socket
import tempfile
from pathlib import Path

from raydata.errors import RaydataError
from raydata.process import pid_alive


class InteropError(RaydataError):
    """An export or view that cannot be made: names the store, episode, camera or file at fault."""


def _partial_prefix(out: Path) -> str:
    return f".{out.name}.partial-"


def partial_path(out: Path, *, directory: bool) -> Path:
    """A new temporary file or directory beside ``out`` for an export to fill and rename onto ``out``.

    Its name records this host and process (``.NAME.partial-PID@HOST-XXXX``), so that the next export
    to ``out`` removes what a killed one left (:func:`remove_stale_partials`) instead of leaving a
    half-written copy of the dataset beside it for ever.
    """
    remove_stale_partials(out)
    prefix = f"{_partial_prefix(out)}{os.getpid()}@{socket.gethostname()}-"
    if directory:
        return Path(tempfile.mkdtemp(prefix=prefix, dir=out.parent))
    fd, name = tempfile.mkstemp(prefix=prefix, dir=out.parent)
    os.close(fd)
    return Path(name)


def discard_partial(tmp: Path) -> None:
    """Remove a failed export's temporary directory once zarr's in-flight writes have ended.

    When one chunk write fails (a full disk), zarr raises at once while the batch's other writes
    still run on its event loop; removing the folder before they end lets them create it again.
    """
    import asyncio

    from zarr.core.sync import sync

    async def settle() -> None:
        others = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        if others:
            await asyncio.wait(others, timeout=30)

    with contextlib.suppress(Exception):  # no zarr loop yet, or it is shutting down: nothing in flight
        sync(settle())
    shutil.rmtree(tmp, ignore_errors=True)


def remove_stale_partials(out: Path) -> list[Path]:
    """Remove the temporary exports to ``out`` whose process on this host has ended; returns them.

    Only names :func:`partial_path` makes are touched, and only those of this host (a process on
    another machine sharing the directory cannot be checked, so its files are left alone).
    """
    removed: list[Path] = []
    prefix, host = _partial_prefix(out), socket.gethostname()
    try:
        entries = list(out.parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        if not entry.name.startswith(prefix):
            continue
        owner, _, _random = entry.name[len(prefix):].rpartition("-")
        pid, _, where = owner.partition("@")
        if where != host or not pid.isdigit() or pid_alive(int(pid)):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        removed.append(entry)
    return removed


__all__ = ["InteropError", "discard_partial", "partial_path", "remove_stale_partials"]
