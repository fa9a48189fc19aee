"""What a writer may write to: nothing but a new location, an empty directory or a raydata store.

Anything else at the target (a file, a zarr group or array that is not a raydata store, a directory
holding the user's files) is refused before a single byte is written, so a mistyped ``-o`` costs
nothing. A writer that creates a store and commits nothing removes what it created again
(:func:`remove_created`), and only that.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path
from typing import Any

from raydata.errors import StoreError
from raydata.store import format as fmt
from raydata.store.lock import resolved_store_path
from raydata.urls import filesystem, is_local, local_path

ABSENT, EMPTY, STORE = "absent", "empty", "store"

# A store's root zarr.json holds the attrs (provenance of many episodes): generous, but bounded.
MAX_ROOT_METADATA = 256 * 2**20

# What a process killed inside zarr's atomic write of a new store's zarr.json leaves behind.
_ZARR_TEMP = re.compile(r"zarr\.[0-9a-f]{32}\.partial")


def _classify_metadata(url: str, raw: bytes) -> str:
    """STORE for a raydata store's root ``zarr.json``; refuses any other zarr node."""
    try:
        meta = json.loads(raw)
    except ValueError:
        raise StoreError(f"{url}: zarr.json is not JSON; not a raydata store, refusing to write into it") from None
    node = meta.get("node_type") if isinstance(meta, dict) else None
    attrs = meta.get("attributes") if isinstance(meta, dict) else None
    info = attrs.get(fmt.ATTRS_KEY) if isinstance(attrs, dict) else None
    if node == "group" and isinstance(info, dict) and info.get("format") == fmt.FORMAT_NAME:
        return STORE
    what = f"a zarr {node}" if node in ("group", "array") else "zarr metadata"
    raise StoreError(f"{url}: holds {what} that is not a raydata store (no attrs['raydata'] with format "
                     f"'raydata'); refusing to write into it")


def check_target(url: str, storage_options: dict[str, Any] | None = None) -> str:
    """ABSENT, EMPTY or STORE for the writer's target ``url``; anything else raises :class:`StoreError`.

    Reads only: nothing is created, so it runs before the lock file is made beside the target.
    """
    if not url.strip():
        raise StoreError("the output store path is empty; name a new directory such as out.zarr")
    if not is_local(url):
        return _check_remote(url, storage_options)
    path = Path(local_path(url))
    real = resolved_store_path(url)
    if real.parent == real:
        raise StoreError(f"{url}: a filesystem root cannot be a store; name a new directory such as out.zarr")
    for ancestor in real.parents:
        if ancestor.exists():
            if not ancestor.is_dir():
                raise StoreError(f"{url}: {ancestor} is a file, not a directory")
            break
    if not real.exists():
        if path.is_symlink():
            # A dangling link: writing would create its target somewhere the user may not expect.
            raise StoreError(f"{url}: is a symlink to {real}, which does not exist; create the store there instead")
        return ABSENT
    if not real.is_dir():
        raise StoreError(f"{url}: is a file, not a store; refusing to overwrite it")
    try:
        entries = sorted(os.listdir(real))
    except OSError as exc:
        raise StoreError(f"{url}: cannot list the directory: {exc.strerror}") from None
    if "zarr.json" in entries:
        try:
            with open(real / "zarr.json", "rb") as f:
                raw = f.read(MAX_ROOT_METADATA + 1)
        except OSError as exc:
            raise StoreError(f"{url}: cannot read zarr.json: {exc.strerror}") from None
        if len(raw) > MAX_ROOT_METADATA:
            raise StoreError(f"{url}: zarr.json is larger than {MAX_ROOT_METADATA >> 20} MiB; not a store raydata "
                             "wrote")
        return _classify_metadata(url, raw)
    if all(_ZARR_TEMP.fullmatch(e) for e in entries):
        return EMPTY
    raise StoreError(f"{url}: is a directory with {len(entries)} entries (e.g. {entries[0]!r}) and not a raydata "
                     "store; refusing to write among its files (name a new or empty directory)")


def _check_remote(url: str, storage_options: dict[str, Any] | None) -> str:
    from raydata.store.group import check_reachable

    check_reachable(url, storage_options)
    fs, path = filesystem(url, storage_options)
    meta = path.rstrip("/") + "/zarr.json"
    if fs.exists(meta):
        if (fs.size(meta) or 0) > MAX_ROOT_METADATA:
            raise StoreError(f"{url}: zarr.json is larger than {MAX_ROOT_METADATA >> 20} MiB; not a store raydata "
                             "wrote")
        return _classify_metadata(url, fs.cat_file(meta))
    if fs.isfile(path):
        raise StoreError(f"{url}: is an object, not a store; refusing to overwrite it")
    if fs.isdir(path) and fs.ls(path, detail=False):
        raise StoreError(f"{url}: holds objects and is not a raydata store; refusing to write among them")
    return ABSENT


def make_parents(url: str) -> list[Path]:
    """Create the missing parent directories of a local store; returns them, outermost first."""
    if not is_local(url):
        return []
    parent = resolved_store_path(url).parent
    missing = [d for d in (parent, *parent.parents) if not d.exists()][::-1]
    for d in missing:
        try:
            d.mkdir()
        except FileExistsError:
            pass
        except OSError as exc:
            raise StoreError(f"{url}: cannot create directory {d}: {exc.strerror}") from None
    return missing


def remove_created(url: str, state: str, storage_options: dict[str, Any] | None = None) -> None:
    """Undo a store creation: the store (ABSENT before) or its contents (an EMPTY directory before)."""
    if not is_local(url):
        fs, path = filesystem(url, storage_options)
        if fs.exists(path):
            fs.rm(path, recursive=True)
        return
    real = resolved_store_path(url)
    if state == ABSENT:
        shutil.rmtree(real, ignore_errors=True)
    elif real.is_dir():
        for entry in real.iterdir():
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                entry.unlink(missing_ok=True)


def remove_dirs(made_dirs: list[Path]) -> None:
    """Remove the directories :func:`make_parents` made, innermost first, while they are empty."""
    for d in reversed(made_dirs):
        try:
            d.rmdir()
        except OSError:
            break


def previous_path(real: Path) -> Path:
    """Where a non-atomic swap (raydata.store.update) parks the previous version of a store."""
    return real.parent / f".{real.name}.raydata-old"


def swap_interrupted(url: str) -> bool:
    """Whether a non-atomic swap of the store at ``url`` was killed between its two renames."""
    if not is_local(url):
        return False
    real = resolved_store_path(url)
    return not real.exists() and previous_path(real).is_dir()


def recover_interrupted_swap(url: str) -> None:
    """Put back a store whose non-atomic swap was killed between its two renames (call under the lock)."""
    if swap_interrupted(url):
        real = resolved_store_path(url)
        os.rename(previous_path(real), real)
