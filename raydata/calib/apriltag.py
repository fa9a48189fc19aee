"""AprilTag layouts, detection (cv2.aruco) and per-frame tag poses (IPPE_SQUARE).

Tag layout file (YAML or JSON)::

    family: tag36h11           # tag36h11 | tag36h10 | tag25h9 | tag16h5 (or an OpenCV DICT_* name)
    size: 0.08                 # optional default edge of the black square, metres
    tags:
      0: {size: 0.08, world_from_tag: [[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}
      1: {size: 0.08}          # world_from_tag may be omitted where the mode does not need it

The tag frame is AprilTag's/OpenCV's: origin at the tag centre, x right and y up as the tag is read
upright, z out of the printed face. Corners in cv2.aruco order TL, TR, BR, BL sit at
``(-s/2, s/2)``, ``(s/2, s/2)``, ``(s/2, -s/2)``, ``(-s/2, -s/2)``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from raydata.calib.errors import CalibrationFileError, DetectionError
from raydata.calib.images import to_gray
from raydata.calib.pnp import pinhole_view
from raydata.calib.result import FrameObservation
from raydata.geometry import Distortion, invert_transform, make_transform, validate_transform

__all__ = [
    "Tag",
    "TagDetection",
    "TagLayout",
    "aruco_dictionary",
    "detect_tags",
    "load_tag_layout",
    "tag_corners",
    "tag_pose_candidates",
    "target_observations",
]

_FAMILIES = {
    "tag36h11": cv2.aruco.DICT_APRILTAG_36h11,
    "tag36h10": cv2.aruco.DICT_APRILTAG_36h10,
    "tag25h9": cv2.aruco.DICT_APRILTAG_25h9,
    "tag16h5": cv2.aruco.DICT_APRILTAG_16h5,
}


def aruco_dictionary(family: str) -> cv2.aruco.Dictionary:
    """The cv2.aruco dictionary of an AprilTag family name (or any ``DICT_*`` name)."""
    key = family.lower().replace("_", "").replace("apriltag", "tag")
    if key in _FAMILIES:
        return cv2.aruco.getPredefinedDictionary(_FAMILIES[key])
    code = getattr(cv2.aruco, family.upper(), None) if family.upper().startswith("DICT_") else None
    if code is None:
        raise CalibrationFileError(f"unknown tag family {family!r}; expected one of {sorted(_FAMILIES)} or an OpenCV "
                                   "DICT_* name")
    return cv2.aruco.getPredefinedDictionary(code)


def tag_corners(size: float) -> np.ndarray:
    """Corners TL, TR, BR, BL of a tag of edge ``size`` (metres) in its own frame, ``(4, 3)``."""
    h = 0.5 * size
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class Tag:
    id: int
    size: float
    world_from_tag: np.ndarray | None

    def corners_world(self) -> np.ndarray:
        """The four corners in the world frame (needs ``world_from_tag``)."""
        assert self.world_from_tag is not None
        c = tag_corners(self.size)
        return c @ self.world_from_tag[:3, :3].T + self.world_from_tag[:3, 3]


@dataclass(frozen=True)
class TagLayout:
    family: str
    tags: dict[int, Tag]
    source: str = "<memory>"

    def require_poses(self, what: str) -> None:
        missing = sorted(i for i, t in self.tags.items() if t.world_from_tag is None)
        if missing:
            raise CalibrationFileError(f"{self.source}: {what} needs world_from_tag for every tag; missing for tags "
                                       f"{missing}")


def load_tag_layout(path: str | os.PathLike[str]) -> TagLayout:
    """Read and validate a tag layout file (module docstring)."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise CalibrationFileError(f"{path}: cannot read tag layout: {exc.strerror}") from None
    try:
        data = json.loads(text) if str(path).endswith(".json") else yaml.safe_load(text)
    except (ValueError, yaml.YAMLError) as exc:
        raise CalibrationFileError(f"{path}: tag layout is not valid YAML/JSON: {exc}") from None
    if not isinstance(data, dict) or "tags" not in data or not isinstance(data["tags"], dict) or not data["tags"]:
        raise CalibrationFileError(f"{path}: a tag layout needs 'family' and a non-empty 'tags' mapping "
                                   "{ID: {size, world_from_tag}}")
    family = str(data.get("family", "tag36h11"))
    n_ids = aruco_dictionary(family).bytesList.shape[0]
    default_size = data.get("size")
    tags = {}
    for key, spec in data["tags"].items():
        try:
            tag_id = int(key)
        except (TypeError, ValueError):
            raise CalibrationFileError(f"{path}: tag id {key!r} is not an integer") from None
        if not 0 <= tag_id < n_ids:
            raise CalibrationFileError(f"{path}: unknown tag id {tag_id}: family {family} has ids 0..{n_ids - 1}")
        spec = spec or {}
        size = spec.get("size", default_size)
        if size is None:
            raise CalibrationFileError(f"{path}: tag {tag_id}: size missing (edge of the black square in metres; "
                                       "give tags.{tag_id}.size or a top-level size)")
        size = float(size)
        if not np.isfinite(size) or size <= 0 or size > 10:
            raise CalibrationFileError(f"{path}: tag {tag_id}: size {size} m is not a plausible edge length")
        pose = spec.get("world_from_tag")
        if pose is not None:
            try:
                pose = np.asarray(pose, dtype=np.float64).reshape(4, 4)
                validate_transform(pose, f"tag {tag_id} world_from_tag", atol=1e-4)
            except (ValueError, TypeError) as exc:
                raise CalibrationFileError(f"{path}: tag {tag_id}: world_from_tag must be a 4x4 rigid transform "
                                           f"({exc})") from None
        tags[tag_id] = Tag(tag_id, size, pose)
    return TagLayout(family, tags, str(path))


@dataclass(frozen=True)
class TagDetection:
    id: int
    corners: np.ndarray  # (4, 2) pixels, TL TR BR BL


#: ``detect_tags`` corner modes -> cv2.aruco's refinement run inside detectMarkers.
REFINE_MODES = {
    "edges": cv2.aruco.CORNER_REFINE_NONE,  # contour candidates, then refine_quad_edges
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,  # cv2's AprilTag quad fit, then refine_quad_edges
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "none": cv2.aruco.CORNER_REFINE_NONE,
}


def detector_parameters(refine: str = "none") -> cv2.aruco.DetectorParameters:
    """cv2.aruco's parameters as raydata detects tags with (measured in benchmarks/bench_apriltag.py).

    Adaptive-threshold windows of 3 to 33 px in steps of 4 (cv2: 3 to 23 in steps of 10) keep the
    black border of small tags apart from dark surroundings, and a perimeter floor of 1 % of the
    image's larger side (cv2: 3 %) lets 12-20 px tags of a megapixel image through, and sampling
    each cell at 8x8 px before reading its bit (cv2: 4x4) reads 16 px tags under blur 1.4x as often.
    Decoding (the tag's Hamming code) still rejects what is not a tag.
    """
    if refine not in REFINE_MODES:
        raise DetectionError(f"unknown corner refinement {refine!r}; expected one of {', '.join(REFINE_MODES)}")
    params = cv2.aruco.DetectorParameters()
    params.adaptiveThreshWinSizeMin = 3
    params.adaptiveThreshWinSizeMax = 33
    params.adaptiveThreshWinSizeStep = 4
    params.minMarkerPerimeterRate = 0.01
    params.perspectiveRemovePixelPerCell = 8
    params.cornerRefinementMethod = REFINE_MODES[refine]
    params.cornerRefinementWinSize = 3
    params.cornerRefinementMaxIterations = 100
    params.cornerRefinementMinAccuracy = 0.001
    return params


def _detector(family: str, refine: str) -> cv2.aruco.ArucoDetector:
    return cv2.aruco.ArucoDetector(aruco_dictionary(family), detector_parameters(refine))


def refine_quad_edges(gray: np.ndarray, corners: np.ndarray, search_px: float = 3.0) -> np.ndarray:
    """Corners re-estimated as intersections of the four edge lines, each fitted to sub-pixel edge points.

    Along each edge, intensity profiles across it are sampled (bilinear) and the point where the
    profile crosses halfway between the dark inside and the light outside is taken: unbiased for
    straight edges under symmetric blur, unlike corner-window methods.
    """
    img = gray.astype(np.float32)
    c = np.asarray(corners, dtype=np.float64)
    centre = c.mean(axis=0)
    lines = []
    offsets = np.linspace(-search_px, search_px, int(8 * search_px) + 1)
    for i in range(4):
        a, b = c[i], c[(i + 1) % 4]
        length = float(np.linalg.norm(b - a))
        if length < 8:
            return c
        tangent = (b - a) / length
        normal = np.array([-tangent[1], tangent[0]])
        if np.dot(normal, centre - a) > 0:
            normal = -normal  # point outwards, towards the white quiet zone
        ts = np.linspace(0.12, 0.88, max(8, int(length / 2)))
        base = a + ts[:, None] * (b - a)
        samples = base[:, None, :] + offsets[None, :, None] * normal
        prof = cv2.remap(img, samples[..., 0].astype(np.float32), samples[..., 1].astype(np.float32),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        points = []
        for k in range(len(ts)):
            p = prof[k]
            lo, hi = p[:3].mean(), p[-3:].mean()
            if hi - lo < 20:
                continue
            half = 0.5 * (lo + hi)
            idx = np.flatnonzero((p[:-1] < half) & (p[1:] >= half))
            if len(idx) != 1:
                continue
            j = idx[0]
            frac = (half - p[j]) / (p[j + 1] - p[j])
            points.append(base[k] + (offsets[j] + frac * (offsets[1] - offsets[0])) * normal)
        if len(points) < 4:
            return c
        pts = np.asarray(points)
        mean = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - mean)
        lines.append((mean, vt[0]))
    out = np.empty_like(c)
    for i in range(4):
        (p1, d1), (p2, d2) = lines[(i - 1) % 4], lines[i]
        A = np.column_stack([d1, -d2])
        if abs(np.linalg.det(A)) < 1e-9:
            return c
        s = np.linalg.solve(A, p2 - p1)
        out[i] = p1 + s[0] * d1
    if np.abs(out - c).max() > search_px:
        return c
    return out


def _raw_detections(gray: np.ndarray, family: str, refine: str) -> list[tuple[int, np.ndarray]]:
    corners, ids, _ = _detector(family, refine).detectMarkers(gray)
    if ids is None:
        return []
    return [(int(i), np.asarray(c, dtype=np.float64).reshape(4, 2)) for c, i in zip(corners, ids.ravel(), strict=True)]


def _side_px(corners: np.ndarray) -> float:
    return float(np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1).mean())


def _refine_corners(gray: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Candidate corners re-fitted by :func:`refine_quad_edges`, searching at most 0.8 of a tag cell across each edge.

    A fixed 3 px search runs into the tag's data cells on tags under ~30 px (8 cells across, border
    included), so the edge fit gave up and the candidate corners (0.4-1 px off) were kept. The fit
    samples along the edges it starts from, so it is repeated (up to three times, until the corners
    move < 0.01 px): from contour corners a 55 px tag's corner error goes 1.0 -> 0.24 -> 0.12 -> 0.09 px.
    """
    search = float(np.clip(0.1 * _side_px(corners), 1.0, 3.0))
    for _ in range(3):
        refined = refine_quad_edges(gray, corners, search_px=search)
        moved = float(np.abs(refined - corners).max())
        corners = refined
        if moved < 0.01:
            break
    return corners


def detect_tags(image: np.ndarray, family: str = "tag36h11", refine: str = "combined") -> list[TagDetection]:
    """Tags in an RGB or grey image, with corners TL, TR, BR, BL in pixels (centres at integers).

    ``refine="combined"`` (default) runs both of cv2.aruco's candidate searches: the AprilTag quad fit
    (the most precise corners, but it loses tags under ~20 px) and the contour search with
    :func:`detector_parameters` (finds tags down to ~14 px); each tag is taken from the quad fit when
    that found it, else from the contours, and its corners re-fitted by :func:`refine_quad_edges`.
    ``"apriltag"`` and ``"edges"`` are either search alone. The quad fit reports corners in the
    AprilTag library's convention (pixel centres at +0.5; measured on synthetic renders: +0.44 px,
    0.05 px scatter), so half a pixel is taken off first. ``subpix`` is cv2.cornerSubPix, biased
    towards the tag centre by about 0.15 px on blurred edges; ``none`` and ``contour`` are
    cv2.aruco's other modes, unrefined here. benchmarks/bench_apriltag.py measures all of them.
    """
    gray = to_gray(image)
    if refine not in ("combined", *REFINE_MODES):
        raise DetectionError(f"unknown corner refinement {refine!r}; expected combined or one of "
                             f"{', '.join(REFINE_MODES)}")
    quads = _raw_detections(gray, family, "apriltag") if refine in ("combined", "apriltag") else []
    # Quad-fit corners start close: one full edge fit, as measured best under noise, except on tags too
    # small for its 3 px search. Contour corners start 0.5-1 px off and take the repeated fit.
    out = [TagDetection(i, refine_quad_edges(gray, c - 0.5) if _side_px(c) >= 30 else _refine_corners(gray, c - 0.5))
           for i, c in quads]
    if refine == "apriltag":
        return out
    for i, c in _raw_detections(gray, family, "none" if refine == "combined" else refine):
        if any(i == qi and np.linalg.norm(qc.mean(axis=0) - c.mean(axis=0)) < 0.5 * _side_px(c) for qi, qc in quads):
            continue  # the same tag, found by the quad fit too
        out.append(TagDetection(i, _refine_corners(gray, c) if refine in ("combined", "edges") else c))
    return out


def tag_pose_candidates(
    corners_px: np.ndarray, size: float, K: np.ndarray, distortion: Distortion | None
) -> list[np.ndarray]:
    """``cam_from_tag`` solutions of IPPE_SQUARE (usually two: the planar ambiguity), best first."""
    pixels, dist = pinhole_view(corners_px, K, distortion)
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(tag_corners(size), pixels, K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    return [make_transform(cv2.Rodrigues(r)[0], t.ravel()) for r, t in zip(rvecs[:n], tvecs[:n], strict=True)]


def detections_by_frame(
    frames: list[tuple[str, np.ndarray]], layout: TagLayout, refine: str = "combined"
) -> tuple[dict[str, list[TagDetection]], dict[str, str]]:
    """Detections of layout tags per frame, and the frames without any (name -> reason).

    Raises :class:`DetectionError` naming the frames when no frame shows a layout tag.
    """
    found: dict[str, list[TagDetection]] = {}
    missing: dict[str, str] = {}
    other_ids: set[int] = set()
    for name, image in frames:
        dets = detect_tags(image, layout.family, refine)
        known = [d for d in dets if d.id in layout.tags]
        other_ids.update(d.id for d in dets if d.id not in layout.tags)
        if known:
            found[name] = known
        else:
            missing[name] = "no layout tag detected" + (f" (saw ids {sorted(d.id for d in dets)})" if dets else "")
    if not found:
        hint = f"; detected only ids {sorted(other_ids)}, not in the layout {sorted(layout.tags)}" if other_ids else ""
        names = list(missing)
        listed = ", ".join(names[:10]) + (f" and {len(names) - 10} more" if len(names) > 10 else "")
        raise DetectionError(f"no {layout.family} tag from {layout.source} detected in any of {len(names)} frames "
                             f"({listed}){hint}")
    return found, missing


def world_from_tag_points(layout: TagLayout,
                          detections: list[TagDetection]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stacked image points ``(4N, 2)``, world corners ``(4N, 3)`` and ids ``(4N,)`` (id*4 + corner)."""
    uv = np.concatenate([d.corners for d in detections])
    xyz = np.concatenate([layout.tags[d.id].corners_world() for d in detections])
    ids = np.concatenate([d.id * 4 + np.arange(4) for d in detections])
    return uv, xyz, ids


def target_observations(
    frames: list[tuple[str, np.ndarray]], layout: TagLayout, refine: str = "combined"
) -> tuple[list[FrameObservation], dict[str, str]]:
    """Tag corners per frame in the hand-eye *target's* frame, and the frames without a layout tag.

    One tag: its own frame (``world_from_tag`` may be omitted). Several tags: a rigid multi-tag
    target, each tag's ``world_from_tag`` read as its pose in the target frame.
    """
    if len(layout.tags) == 1:
        (tag,) = layout.tags.values()
        if tag.world_from_tag is None:
            layout = TagLayout(layout.family, {tag.id: Tag(tag.id, tag.size, np.eye(4))}, layout.source)
    layout.require_poses("a hand-eye target of several tags (world_from_tag: each tag's pose in the target)")
    found, missing = detections_by_frame(frames, layout, refine)
    return [FrameObservation(name, *world_from_tag_points(layout, dets)) for name, dets in found.items()], missing


def cam_from_world_candidates(layout: TagLayout, detections: list[TagDetection], K: np.ndarray,
                              distortion: Distortion | None) -> list[np.ndarray]:
    """Every IPPE_SQUARE solution of every detected tag, as a ``cam_from_world`` guess."""
    out: list[np.ndarray] = []
    for d in detections:
        tag = layout.tags[d.id]
        assert tag.world_from_tag is not None
        tag_from_world = invert_transform(tag.world_from_tag)
        candidates = tag_pose_candidates(d.corners, tag.size, K, distortion)
        out.extend(cam_from_tag @ tag_from_world for cam_from_tag in candidates)
    return out
