"""Checks every contract of store format v1 and reports one line per problem.

Two layers. Storage: every chunk (every shard, every inner chunk of a shard) that the committed frames
need must exist (zarr would read a missing one as zeros) and decode through its codecs, checksums
included, and every float must be finite. Content: the format's contracts (monotone episode ends and
timestamps, valid K and poses, rays equal to those recomputed from them). Content checks skip frames
the storage layer already reported, so each fault is one line; per-frame checks name the array,
episode and frame of the first offending frame with a count of the others.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import zarr

from raydata.errors import StoreError
from raydata.geometry import Distortion, intrinsics_faults, patch_rays, transform_faults
from raydata.store import binding, integrity, spec
from raydata.store import format as fmt
from raydata.store.reader import StoreReader

RAY_TOLERANCE = 1e-4
BLOCK_FRAMES = 4096
#: Shards read per image or ray array by ``quick=True``: the first, the last and evenly spread ones.
QUICK_UNITS = 8
#: Damaged ranges reported per array and kind before the rest is summed up in one line.
MAX_LINES_PER_ARRAY = 10

#: ``progress(phase, advance, total)``: ``phase`` is "chunks" (stored objects read) or "rays" (frames of one
#: camera compared); each phase starts with a call with ``advance == 0``.
Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class Problem:
    """``severity`` is ``"error"`` (the store breaks a contract) or ``"warning"`` (works, but look)."""

    severity: str
    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.severity}: {self.where}: {self.message}"


def validate_store(url: str | os.PathLike[str], storage_options: dict[str, Any] | None = None,
                   check_rays: bool = True, quick: bool = False, progress: Progress | None = None) -> list[Problem]:
    """Every problem of the store at ``url``; an empty list means valid.

    Args:
        check_rays: recompute ray maps from K and poses and compare (the slowest check).
        quick: read only :data:`QUICK_UNITS` stored objects per array (and compare rays only there);
            the storage listing and the low-dimensional checks still cover everything.
        progress: see :data:`Progress`.
    """
    try:
        reader = StoreReader(url, storage_options)
    except spec.AttrsError as exc:  # camera entries no reader can use: each is its own line
        return [Problem("error", where, message) for where, message in exc.problems]
    except StoreError as exc:
        return [Problem("error", str(url), str(exc).removeprefix(f"{url}: "))]
    return list(_Validator(reader, check_rays, quick, progress).run())


class _Validator:
    def __init__(self, reader: StoreReader, check_rays: bool, quick: bool, progress: Progress | None) -> None:
        self.r = reader
        self.check_rays = check_rays
        self.quick = quick
        self.progress = progress
        self.arrays: dict[str, zarr.Array[Any]] = {}  # every array whose metadata opens
        self.broken: set[str] = set()  # nodes whose metadata does not
        self.scans: dict[str, integrity.ArrayScan] = {}
        self.sampled: dict[str, list[int]] = {}  # quick mode: stored objects read per array
        self.keys: set[str] | None = None  # the store's listing

    # -- locating ------------------------------------------------------------------------------
    def locate(self, path: str, frame: int, count: int = 1) -> str:
        e = int(self.r.episode_of_frame(frame))
        start = int(self.r.episode_starts[e]) if e < self.r.num_episodes else 0
        more = f" (and {count - 1} more frames)" if count > 1 else ""
        return f"{path}: episode {e}, frame {frame - start} (global frame {frame}){more}"

    def locate_range(self, path: str, start: int, stop: int) -> str:
        """``path`` and the entries ``[start, stop)``: frames with their episodes, or episodes of meta/."""
        last = stop - 1
        if path.startswith("meta/episode_"):
            return f"{path}: episode {start}" if stop - start == 1 else f"{path}: episodes {start}-{last}"
        if not path.startswith("data/"):
            return f"{path}: rows {start}-{last}"
        if stop - start == 1:
            return self.locate(path, start)
        e0, e1 = int(self.r.episode_of_frame(start)), int(self.r.episode_of_frame(last))
        if e0 == e1:
            s = int(self.r.episode_starts[e0])
            return f"{path}: episode {e0}, frames {start - s}-{last - s} (global frames {start}-{last})"
        return f"{path}: episodes {e0}-{e1}, global frames {start}-{last}"

    # -- the run -------------------------------------------------------------------------------
    def run(self) -> Iterator[Problem]:
        meta = list(self.check_attrs())
        yield from meta
        if any(p.severity == "error" for p in meta):
            return
        yield from self.open_arrays()
        if self.keys is None:  # no listing: no array can be found, let alone checked
            return
        ends = self.arrays.get(fmt.EPISODE_ENDS)
        if ends is not None:  # every other check locates frames through it: a missing chunk (zeros) ends the run
            scan = integrity.scan_array(ends, self.keys, ends.shape[0])
            if scan.missing or scan.unreadable:
                yield from self._report_scan(scan)
                return
        ordered = list(self.check_ends())
        yield from ordered
        if ordered:
            return
        yield from self.check_lengths()
        yield from self.scan_storage()
        yield from self.check_binding()
        yield from self.check_meta()
        yield from self.check_timestamps()
        for cam in self.r.cameras:
            yield from self.check_camera(cam)

    def check_attrs(self) -> Iterator[Problem]:
        # The document as stored: what the reader filled in with defaults is still reported missing.
        stored = self.r.root.attrs.get(fmt.ATTRS_KEY)
        for where, message in spec.attrs_problems(stored if isinstance(stored, dict) else {}):
            yield Problem("error", where, message)

    def check_ends(self) -> Iterator[Problem]:
        ends = self.r.episode_ends
        steps = np.diff(np.concatenate([[0], ends]))
        if (steps <= 0).any():
            e = int(np.argmax(steps <= 0))
            yield Problem("error", f"{fmt.EPISODE_ENDS}: episode {e}",
                          f"episode_ends not strictly increasing ({int(ends[e - 1]) if e else 0} then {int(ends[e])})")

    def open_arrays(self) -> Iterator[Problem]:
        """Open every node the store lists (zarr's own walk stops or skips at a damaged zarr.json)."""
        try:
            self.keys = integrity.list_keys(self.r.root)
        except Exception as exc:  # the store's listing failed: nothing below can be trusted
            yield Problem("error", "store", f"cannot list keys ({integrity.describe_error(exc)})")
            return
        for path in integrity.node_paths(self.keys, self.r.root.store_path.path):
            if not path.startswith(("data/", "meta/")):
                continue
            try:
                node = integrity.open_node(self.r.root, path)
            except (KeyError, ValueError) as exc:
                self.broken.add(path)
                yield Problem("error", path, str(exc))
                continue
            if isinstance(node, zarr.Array):
                self.arrays[path] = node

    def _length(self, path: str) -> int:
        """Entries along axis 0 the committed store needs from ``path``."""
        array = self.arrays[path]
        if path.startswith("data/"):
            return min(array.shape[0], self.r.num_frames)
        if path.startswith("meta/episode_"):
            return min(array.shape[0], self.r.num_episodes)
        return array.shape[0]

    def check_lengths(self) -> Iterator[Problem]:
        n, r = self.r.num_frames, self.r
        for path, array in self.arrays.items():
            if path.startswith("data/"):
                if array.shape[0] < n:
                    yield Problem("error", path, f"{array.shape[0]} frames, but episode_ends says {n}")
                elif array.shape[0] > n:
                    yield Problem("warning", path,
                                  f"{array.shape[0] - n} uncommitted frames past the last episode (an interrupted "
                                  "write; ignored by readers, dropped by the next writer)")
            elif path in (fmt.EPISODE_TASK, fmt.EPISODE_SOURCE) and array.shape[0] < r.num_episodes:
                yield Problem("error", path, f"{array.shape[0]} entries for {r.num_episodes} episodes")
        required = [fmt.EPISODE_TASK, fmt.EPISODE_SOURCE]
        if n:
            required += [fmt.TIMESTAMP, fmt.ACTION] + [fmt.state_array(k) for k in r.state_keys]
            for cam, c in r.cameras.items():
                required.append(fmt.camera_array(cam, "rgb"))
                if c.has_intrinsics:
                    required.append(fmt.camera_array(cam, "intrinsics"))
                if c.has_extrinsics:
                    required.append(fmt.camera_array(cam, "cam_from_world"))
                if c.calibrated:
                    required.append(fmt.camera_array(cam, "rays"))
        for path in required:
            if path not in self.arrays and path not in self.broken:
                yield Problem("error", path, "missing")

    def scan_storage(self) -> Iterator[Problem]:
        lengths = {path: self._length(path) for path in self.arrays}
        units = {path: integrity.storage_units(a, lengths[path]) for path, a in self.arrays.items()}
        if self.quick:  # images and rays; the low-dimensional arrays are read whole by the content checks anyway
            self.sampled = {path: integrity.sample_units(u, QUICK_UNITS) for path, u in units.items()
                            if self.arrays[path].shards is not None}
        total = sum(len(self.sampled[p]) if p in self.sampled else u for p, u in units.items())
        progress = self.progress
        if progress is not None:
            progress("chunks", 0, total)

        def advance(k: int) -> None:
            if progress is not None:
                progress("chunks", k, total)
        unchecked = []
        for path, array in self.arrays.items():
            if not integrity.has_checksum(array):
                unchecked.append(path)
            scan = integrity.scan_array(array, self.keys, lengths[path], units=self.sampled.get(path), progress=advance)
            self.scans[path] = scan
            yield from self._report_scan(scan)
        if unchecked:
            yield Problem("warning", "store",
                          f"{len(unchecked)} of {len(self.arrays)} arrays have no chunk checksums (written before "
                          f"raydata stored crc32c), so a flipped bit may read as valid data: {', '.join(unchecked[:3])}"
                          + (", ..." if len(unchecked) > 3 else ""))

    def check_binding(self) -> Iterator[Problem]:
        """Every committed chunk under data/ holds the bytes its writer recorded for that array and position."""
        assert self.keys is not None
        for f in binding.check(self.r.root, self.r.info.binding, self.arrays, self.keys, self.r.num_frames,
                               units=self.sampled, scans=self.scans, max_lines=MAX_LINES_PER_ARRAY):
            yield Problem(f.severity, self.locate_range(f.path, *f.span) if f.span else f.path, f.message)

    def _report_scan(self, scan: integrity.ArrayScan) -> Iterator[Problem]:
        path = scan.path
        missing = scan.missing
        if path == fmt.EPISODE_TASK and len(self.r.tasks) == 1 and missing:
            # Writers before raydata kept every chunk skipped all-zero ones, and with one task every
            # index is 0: the fill value is the stored value, nothing is lost.
            yield Problem("warning", path, "chunk absent (reads as task 0, the store's only task)")
            missing = []
        lines = [Problem("error", self.locate_range(path, a, b), "chunk missing from storage (reads as zeros)")
                 for a, b in missing]
        lines += [Problem("error", self.locate_range(path, a, b), f"chunk does not decode: {why}")
                  for a, b, why in scan.unreadable]
        yield from lines[:MAX_LINES_PER_ARRAY]
        if len(lines) > MAX_LINES_PER_ARRAY:
            yield Problem("error", path, f"and {len(lines) - MAX_LINES_PER_ARRAY} more damaged ranges")
        if scan.nonfinite:
            first, count = scan.nonfinite[0], len(scan.nonfinite)
            where = (self.locate(path, first, count) if path.startswith("data/")
                     else self.locate_range(path, first, first + 1) + (f" (and {count - 1} more)" if count > 1 else ""))
            yield Problem("error", where, "NaN or inf")

    # -- content -------------------------------------------------------------------------------
    def _readable(self, path: str) -> bool:
        """Whether ``path`` opened, is long enough and every chunk decodes (content checks need all of it)."""
        if path not in self.arrays or self.arrays[path].shape[0] < self._length_needed(path):
            return False
        scan = self.scans.get(path)
        return scan is not None and not scan.unreadable

    def _length_needed(self, path: str) -> int:
        return self.r.num_frames if path.startswith("data/") else self.r.num_episodes

    def _damaged(self, path: str) -> np.ndarray:
        scan = self.scans.get(path)
        return scan.damaged_frames() if scan is not None else np.zeros(self.r.num_frames, dtype=bool)

    def check_meta(self) -> Iterator[Problem]:
        r = self.r
        if not r.num_episodes or not self._readable(fmt.EPISODE_TASK):
            return
        tasks = r.episode_task_index
        bad = ((tasks < 0) | (tasks >= len(r.tasks))) & ~self._damaged(fmt.EPISODE_TASK)
        if bad.any():
            yield Problem("error", f"{fmt.EPISODE_TASK}: episode {int(np.argmax(bad))}",
                          f"task index {int(tasks[bad][0])} outside the {len(r.tasks)} tasks in attrs")

    def check_timestamps(self) -> Iterator[Problem]:
        r = self.r
        if not r.num_frames or not self._readable(fmt.TIMESTAMP):
            return
        ts = r.lowdim(fmt.TIMESTAMP)
        back = np.diff(ts) < 0
        back[r.episode_ends[:-1] - 1] = False  # a new episode may start at any time
        damaged = self._damaged(fmt.TIMESTAMP)
        back &= ~(damaged[1:] | damaged[:-1])
        if back.any():
            bad = np.flatnonzero(back) + 1
            yield Problem("error", self.locate(fmt.TIMESTAMP, int(bad[0]), len(bad)), "timestamp goes backwards")

    def check_camera(self, cam: str) -> Iterator[Problem]:
        r = self.r
        c = r.cameras[cam]
        n = r.num_frames
        rgb_path = fmt.camera_array(cam, "rgb")
        if rgb_path in self.arrays and n:
            shape = self.arrays[rgb_path].shape[1:]
            if shape != (c.height, c.width, 3):
                yield Problem("error", rgb_path, f"frames are {shape}, attrs say {(c.height, c.width, 3)}")
        distortion = c.distortion
        k_path, t_path = fmt.camera_array(cam, "intrinsics"), fmt.camera_array(cam, "cam_from_world")
        K = T = None
        bad = np.zeros(n, dtype=bool)  # frames whose K or pose is unusable (each reported once)
        if c.has_intrinsics and self._readable(k_path) and n:
            K = r.lowdim(k_path).astype(np.float64)
            bad |= (yield from self.check_matrices(k_path, intrinsics_faults(K), K, "bad K"))
        if c.has_extrinsics and self._readable(t_path) and n:
            T = r.lowdim(t_path)
            bad |= (yield from self.check_matrices(t_path, transform_faults(T), T, "bad cam_from_world"))
        ray_path = fmt.camera_array(cam, "rays")
        if K is None or T is None or ray_path not in self.arrays or not self.check_rays or self._length(ray_path) < n:
            return
        p = c.patch_size
        expected_shape = (c.height // p, c.width // p, 6)
        if self.arrays[ray_path].shape[1:] != expected_shape:
            yield Problem("error", ray_path,
                          f"ray maps are {self.arrays[ray_path].shape[1:]}, expected {expected_shape} for patch {p}")
            return
        yield from self.check_rays_agree(ray_path, K, T, bad | self._damaged(ray_path), c, distortion)

    def check_matrices(self, path: str, faults: dict[str, np.ndarray], M: np.ndarray,
                       what: str) -> Generator[Problem, None, np.ndarray]:
        """Yield one problem per kind of fault (NaN/inf is the storage layer's line); return the bad frames."""
        damaged = self._damaged(path)
        bad = damaged.copy()
        for reason, mask in faults.items():
            bad |= mask
            mask = mask & ~damaged
            if reason.startswith("contains NaN") or not mask.any():
                continue
            frames = np.flatnonzero(mask)
            f = int(frames[0])
            yield Problem("error", self.locate(path, f, frames.size), f"{what}: {reason}: {np.round(M[f], 6).tolist()}")
        return bad

    def check_rays_agree(self, ray_path: str, K: np.ndarray, T: np.ndarray, skip: np.ndarray, c: spec.CameraMeta,
                         distortion: Distortion | None) -> Iterator[Problem]:
        r, n = self.r, self.r.num_frames
        wanted = ~skip
        if self.quick:  # only the frames whose stored objects the scan read
            unit = integrity.storage_shape(self.arrays[ray_path])[0]
            sampled = np.zeros(n, dtype=bool)
            for u in self.sampled.get(ray_path, []):
                sampled[u * unit:(u + 1) * unit] = True
            wanted &= sampled
        total = int(wanted.sum())
        if self.progress:
            self.progress("rays", 0, total)
        worst, bad_frames = 0.0, []
        blocks = [(a, min(b, a + BLOCK_FRAMES)) for run_start, b in integrity.frame_runs(wanted)
                  for a in range(run_start, b, BLOCK_FRAMES)]
        for start, stop in blocks:
            ok = wanted[start:stop]
            try:
                stored = r.read(ray_path, start, stop)
            except StoreError:  # a chunk the scan reported (or, quick, did not read): damage, not a ray mismatch
                if self.quick:
                    yield Problem("error", self.locate_range(ray_path, start, stop), "chunk does not decode")
                continue
            expected = np.zeros_like(stored)
            expected[ok] = patch_rays(K[start:stop][ok], T[start:stop][ok], c.height, c.width, c.patch_size,
                                      distortion)
            err = np.abs(stored.astype(np.float64) - expected).reshape(stop - start, -1).max(axis=1)
            err = np.where(ok, err, 0.0)
            worst = max(worst, float(err.max()))
            bad_frames.extend((np.flatnonzero(err > RAY_TOLERANCE) + start).tolist())
            if self.progress:
                self.progress("rays", int(ok.sum()), total)
        if bad_frames:
            yield Problem("error", self.locate(ray_path, bad_frames[0], len(bad_frames)),
                          f"rays disagree with intrinsics and cam_from_world (max error {worst:.3g} > "
                          f"{RAY_TOLERANCE:g}); run `raydata rays` to recompute")
