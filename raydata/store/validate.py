"""Checks every contract of store format v1 and reports one line per problem.

Per-frame checks run vectorised over blocks of frames and name the array, episode and frame of the
first offending frame with a count of the others, so a corrupted store gives a short, exact report.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import numpy as np

from raydata.errors import StoreError
from raydata.geometry import Distortion, GeometryError, patch_rays
from raydata.store import format as fmt
from raydata.store.group import walk_arrays
from raydata.store.reader import StoreReader

RAY_TOLERANCE = 1e-4
BLOCK_FRAMES = 4096


@dataclass(frozen=True)
class Problem:
    """``severity`` is ``"error"`` (the store breaks a contract) or ``"warning"`` (works, but look)."""

    severity: str
    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.severity}: {self.where}: {self.message}"


def validate_store(url: str | os.PathLike[str], storage_options: dict[str, Any] | None = None,
                   check_rays: bool = True) -> list[Problem]:
    try:
        reader = StoreReader(url, storage_options)
    except StoreError as exc:
        return [Problem("error", str(url), str(exc))]
    return list(_Validator(reader, check_rays).run())


class _Validator:
    def __init__(self, reader: StoreReader, check_rays: bool) -> None:
        self.r = reader
        self.check_rays = check_rays

    def locate(self, path: str, frame: int, count: int = 1) -> str:
        e = int(self.r.episode_of_frame(frame))
        start = int(self.r.episode_starts[e]) if e < self.r.num_episodes else 0
        more = f" (and {count - 1} more frames)" if count > 1 else ""
        return f"{path}: episode {e}, frame {frame - start} (global frame {frame}){more}"

    def run(self) -> Iterator[Problem]:
        meta = list(self.check_meta())
        yield from meta
        if any(p.severity == "error" for p in meta):
            return
        yield from self.check_lengths()
        yield from self.check_lowdim()
        for cam in self.r.cameras:
            yield from self.check_camera(cam)

    def check_meta(self) -> Iterator[Problem]:
        r = self.r
        info = r.info
        for key in ("fps", "world_frame", "tasks", "cameras", "conventions"):
            if key not in info:
                yield Problem("error", "attrs", f"attrs['raydata'] lacks {key!r}")
        ends = r.episode_ends
        steps = np.diff(np.concatenate([[0], ends]))
        if (steps <= 0).any():
            e = int(np.argmax(steps <= 0))
            yield Problem("error", f"{fmt.EPISODE_ENDS}: episode {e}",
                          f"episode_ends not strictly increasing ({int(ends[e - 1]) if e else 0} then {int(ends[e])})")
        for path in (fmt.EPISODE_TASK, fmt.EPISODE_SOURCE):
            if path not in r.root:
                yield Problem("error", path, "missing")
            elif r.root[path].shape[0] < r.num_episodes:
                yield Problem("error", path, f"{r.root[path].shape[0]} entries for {r.num_episodes} episodes")
        if fmt.EPISODE_TASK in r.root and r.num_episodes and r.root[fmt.EPISODE_TASK].shape[0] >= r.num_episodes:
            tasks = r.episode_task_index
            bad = (tasks < 0) | (tasks >= len(info.get("tasks", [])))
            if bad.any():
                yield Problem("error", f"{fmt.EPISODE_TASK}: episode {int(np.argmax(bad))}",
                              f"task index {int(tasks[bad][0])} outside the {len(info.get('tasks', []))} tasks in attrs")

    def check_lengths(self) -> Iterator[Problem]:
        n = self.r.num_frames
        if "data" not in self.r.root:
            if n:
                yield Problem("error", "data", f"missing, but episode_ends says {n} frames")
            return
        for array in walk_arrays(self.r.root["data"]):
            if array.shape[0] < n:
                yield Problem("error", array.path, f"{array.shape[0]} frames, but episode_ends says {n}")
            elif array.shape[0] > n:
                yield Problem("warning", array.path,
                              f"{array.shape[0] - n} uncommitted frames past the last episode (an interrupted write; "
                              "ignored by readers, dropped by the next writer)")
        required = [fmt.TIMESTAMP, fmt.ACTION] + [fmt.state_array(k) for k in self.r.state_keys]
        for cam, c in self.r.cameras.items():
            required.append(fmt.camera_array(cam, "rgb"))
            if c.get("has_intrinsics"):
                required.append(fmt.camera_array(cam, "intrinsics"))
            if c.get("has_extrinsics"):
                required.append(fmt.camera_array(cam, "cam_from_world"))
            if c.get("has_intrinsics") and c.get("has_extrinsics"):
                required.append(fmt.camera_array(cam, "rays"))
        for path in required:
            if n and path not in self.r.root:
                yield Problem("error", path, "missing")

    def _short(self, path: str) -> bool:
        return path not in self.r.root or self.r.root[path].shape[0] < self.r.num_frames

    def check_lowdim(self) -> Iterator[Problem]:
        r = self.r
        if not self._short(fmt.TIMESTAMP) and r.num_frames:
            ts = r.lowdim(fmt.TIMESTAMP)
            back = np.diff(ts) < 0
            back[r.episode_ends[:-1] - 1] = False  # a new episode may start at any time
            if back.any():
                bad = np.flatnonzero(back) + 1
                yield Problem("error", self.locate(fmt.TIMESTAMP, int(bad[0]), len(bad)), "timestamp goes backwards")
        for path in [fmt.ACTION] + [fmt.state_array(k) for k in r.state_keys]:
            if self._short(path) or not r.num_frames:
                continue
            bad = np.flatnonzero(~np.isfinite(r.lowdim(path)).all(axis=1))
            if bad.size:
                yield Problem("error", self.locate(path, int(bad[0]), bad.size), "NaN or inf")

    def check_camera(self, cam: str) -> Iterator[Problem]:
        r = self.r
        c = r.cameras[cam]
        n = r.num_frames
        rgb_path = fmt.camera_array(cam, "rgb")
        if not self._short(rgb_path):
            shape = r.root[rgb_path].shape[1:]
            if shape != (c["height"], c["width"], 3):
                yield Problem("error", rgb_path, f"frames are {shape}, attrs say {(c['height'], c['width'], 3)}")
        try:
            distortion = Distortion.from_dict(c.get("distortion"))
        except GeometryError as exc:
            yield Problem("error", f"attrs cameras.{cam}.distortion", str(exc))
            return
        k_path, t_path = fmt.camera_array(cam, "intrinsics"), fmt.camera_array(cam, "cam_from_world")
        K = T = None
        if c.get("has_intrinsics") and not self._short(k_path) and n:
            K = r.lowdim(k_path).astype(np.float64)
            yield from self.check_intrinsics(k_path, K)
        if c.get("has_extrinsics") and not self._short(t_path) and n:
            T = r.lowdim(t_path)
            yield from self.check_poses(t_path, T)
        ray_path = fmt.camera_array(cam, "rays")
        if K is None or T is None or self._short(ray_path) or not self.check_rays:
            return
        p = c["patch_size"]
        expected_shape = (c["height"] // p, c["width"] // p, 6)
        if r.root[ray_path].shape[1:] != expected_shape:
            yield Problem("error", ray_path, f"ray maps are {r.root[ray_path].shape[1:]}, expected {expected_shape} for patch {p}")
            return
        good = _good_cameras(K, T)
        worst, bad_frames = 0.0, []
        for start in range(0, n, BLOCK_FRAMES):
            stop = min(n, start + BLOCK_FRAMES)
            ok = good[start:stop]
            stored = r.read(ray_path, start, stop)
            if not ok.any():
                continue
            expected = np.zeros_like(stored)
            expected[ok] = patch_rays(K[start:stop][ok], T[start:stop][ok], c["height"], c["width"], p, distortion)
            err = np.abs(stored.astype(np.float64) - expected).reshape(stop - start, -1).max(axis=1)
            err = np.where(ok, err, 0.0)
            worst = max(worst, float(err.max()))
            bad_frames.extend((np.flatnonzero(err > RAY_TOLERANCE) + start).tolist())
        if bad_frames:
            yield Problem("error", self.locate(ray_path, bad_frames[0], len(bad_frames)),
                          f"rays disagree with intrinsics and cam_from_world (max error {worst:.3g} > {RAY_TOLERANCE:g}); "
                          "run `raydata rays` to recompute")

    def check_intrinsics(self, path: str, K: np.ndarray) -> Iterator[Problem]:
        frames = np.flatnonzero(_bad_intrinsics(K))
        if frames.size:
            f = int(frames[0])
            yield Problem("error", self.locate(path, f, frames.size),
                          f"bad K (need finite [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0): {np.round(K[f], 3).tolist()}")

    def check_poses(self, path: str, T: np.ndarray) -> Iterator[Problem]:
        for mask, message in _pose_faults(T):
            frames = np.flatnonzero(mask)
            if frames.size:
                yield Problem("error", self.locate(path, int(frames[0]), frames.size), message(int(frames[0])))


def _bad_intrinsics(K: np.ndarray) -> np.ndarray:
    """Per frame of ``K`` (N, 3, 3): not a finite upper-triangular K with positive focal lengths."""
    bad = ~np.isfinite(K).all(axis=(1, 2))
    K = np.where(bad[:, None, None], np.eye(3), K)
    bad |= (K[:, 0, 0] <= 0) | (K[:, 1, 1] <= 0) | (np.abs(K[:, 1, 0]) > 1e-6)
    bad |= np.abs(K[:, 2] - [0, 0, 1]).max(axis=1) > 1e-6
    return bad


def _pose_faults(T: np.ndarray) -> list[tuple[np.ndarray, Callable[[int], str]]]:
    """Per frame of ``T`` (N, 4, 4), each way a pose can break the format, with its message."""
    finite = np.isfinite(T).all(axis=(1, 2))
    T = np.where(finite[:, None, None], T, np.eye(4))
    R = T[:, :3, :3]
    ortho = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bottom = np.abs(T[:, 3] - [0, 0, 0, 1]).max(axis=1)
    return [
        (~finite, lambda f: "NaN or inf in cam_from_world"),
        (ortho > 1e-5, lambda f: f"rotation not orthonormal (max |R Rᵀ - I| = {ortho[f]:.3g})"),
        (det < 0, lambda f: f"rotation has det {det[f]:.3g} (a reflection)"),
        (bottom > 1e-9, lambda f: "last row is not [0, 0, 0, 1]"),
    ]


def _good_cameras(K: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Frames whose K and pose are usable for a ray check (bad ones are reported on their own)."""
    bad = _bad_intrinsics(K)
    for mask, _ in _pose_faults(T):
        bad |= mask
    return ~bad
