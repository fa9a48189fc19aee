"""Calibration boards (checkerboard, circle grid, ChArUco) and intrinsics by cv2.calibrateCamera.

Board frame: origin at the first point OpenCV reports (for the modified circle grid of
industrial_calibration: the big dot), x along a row, y along a column, z = x × y; units metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from raydata.calib.apriltag import aruco_dictionary
from raydata.calib.errors import CalibrationError, DetectionError
from raydata.calib.images import check_image_sizes, to_gray
from raydata.calib.pnp import rms_px
from raydata.calib.result import CalibrationResult, FrameObservation
from raydata.geometry import Distortion

__all__ = ["BoardSpec", "calibrate_intrinsics", "detect_board"]


@dataclass(frozen=True)
class BoardSpec:
    """``kind``: checkerboard | circles | acircles | charuco. ``cols x rows`` inner corners (checkerboard),
    dots (circles) or squares (charuco); ``spacing`` in metres between corners/dot centres/squares;
    ``marker`` the ChArUco marker edge (metres) and ``dictionary`` its family."""

    kind: str
    cols: int
    rows: int
    spacing: float
    marker: float | None = None
    dictionary: str = "DICT_5X5_100"

    def object_points(self) -> np.ndarray:
        """All board points ``(N, 3)`` in OpenCV's order (row-major from the first point)."""
        if self.kind == "charuco":
            grid = np.stack(np.meshgrid(np.arange(1, self.cols), np.arange(1, self.rows)), -1).reshape(-1, 2)
            return np.c_[grid * self.spacing, np.zeros(len(grid))]
        j, i = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        x = i * self.spacing
        if self.kind == "acircles":
            x = (2 * i + j % 2) * self.spacing
        return np.c_[x.ravel(), (j * self.spacing).ravel(), np.zeros(x.size)].astype(np.float64)


def _dot_area(gray: np.ndarray, centre: np.ndarray, radius: int) -> int:
    """Dark pixels (Otsu threshold) within ``radius`` of a dot centre: the dot's area in pixels."""
    x, y = int(round(centre[0])), int(round(centre[1]))
    # The threshold comes from a window twice the disc, so that it always holds paper as well as ink.
    x0, y0 = max(0, x - 2 * radius), max(0, y - 2 * radius)
    patch = gray[y0:y + 2 * radius + 1, x0:x + 2 * radius + 1]
    if patch.size == 0:
        return 0
    _, dark = cv2.threshold(patch, 0, 1, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    yy, xx = np.mgrid[y0:y0 + patch.shape[0], x0:x0 + patch.shape[1]]
    return int(dark[(xx - x) ** 2 + (yy - y) ** 2 <= radius**2].sum())


def _orient_by_big_dot(gray: np.ndarray, centres: np.ndarray, cols: int, rows: int) -> np.ndarray:
    """Reorder a symmetric grid so that its largest corner dot (a modified circle grid's origin) is first."""
    grid = centres.reshape(rows, cols, 2)
    pitch = float(np.median(np.linalg.norm(np.diff(grid, axis=1), axis=-1)))
    corners = {(0, 0): grid[0, 0], (0, 1): grid[0, -1], (1, 0): grid[-1, 0], (1, 1): grid[-1, -1]}
    areas = {k: _dot_area(gray, c, int(0.45 * pitch)) for k, c in corners.items()}
    big = max(areas, key=lambda k: areas[k])
    if sorted(areas.values())[-1] < 1.5 * sorted(areas.values())[-2]:
        return centres  # no big dot: keep OpenCV's order
    if big[0]:
        grid = grid[::-1]
    if big[1]:
        grid = grid[:, ::-1]
    if rows == cols:
        # The big dot is the origin; the row direction must keep x × y pointing out of the board
        # (OpenCV's order does for a board seen from the front): flip to a transpose if needed.
        a, b = grid[0, 1] - grid[0, 0], grid[1, 0] - grid[0, 0]
        if a[0] * b[1] - a[1] * b[0] < 0:
            grid = grid.transpose(1, 0, 2)
    return grid.reshape(-1, 2)


def detect_board(image: np.ndarray, spec: BoardSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(image_points (N, 2), object_points (N, 3), ids (N,))`` of a board in ``image``, or ``None``."""
    gray = to_gray(image)
    all_points = spec.object_points()
    if spec.kind == "checkerboard":
        ok, c = cv2.findChessboardCornersSB(gray, (spec.cols, spec.rows), flags=cv2.CALIB_CB_ACCURACY)
        if not ok:
            return None
        uv = c.reshape(-1, 2).astype(np.float64)
    elif spec.kind in ("circles", "acircles"):
        flags = cv2.CALIB_CB_SYMMETRIC_GRID if spec.kind == "circles" else cv2.CALIB_CB_ASYMMETRIC_GRID
        ok, c = cv2.findCirclesGrid(gray, (spec.cols, spec.rows), flags=flags)
        if not ok:
            return None
        uv = c.reshape(-1, 2).astype(np.float64)
        if spec.kind == "circles":
            uv = _orient_by_big_dot(gray, uv, spec.cols, spec.rows)
    elif spec.kind == "charuco":
        if spec.marker is None:
            raise CalibrationError("a ChArUco board needs --marker (marker edge in metres)")
        board = cv2.aruco.CharucoBoard((spec.cols, spec.rows), spec.spacing, spec.marker,
                                       aruco_dictionary(spec.dictionary))
        corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
        if ids is None or len(ids) < 6:
            return None
        ids = ids.ravel().astype(np.int64)
        return corners.reshape(-1, 2).astype(np.float64), all_points[ids], ids
    else:
        raise CalibrationError(f"unknown board {spec.kind!r}; expected checkerboard, circles, acircles or charuco")
    return uv, all_points, np.arange(len(uv))


def board_observations(frames: list[tuple[str, np.ndarray]],
                       spec: BoardSpec) -> tuple[list[FrameObservation], dict[str, str]]:
    """Board detections per frame, and the frames without one; error naming frames if none has one."""
    found, missing = [], {}
    for name, image in frames:
        det = detect_board(image, spec)
        if det is None:
            missing[name] = f"no {spec.cols}x{spec.rows} {spec.kind} board detected"
        else:
            found.append(FrameObservation(name, det[0], det[1], det[2]))
    if not found:
        names = ", ".join(list(missing)[:10])
        hint = diagnose_board(frames, spec)
        raise DetectionError(f"no {spec.cols}x{spec.rows} {spec.kind} board detected in any of {len(frames)} frames "
                             f"({names})" + (f"; {hint}" if hint else ""))
    return found, missing


#: Dictionaries tried when a ChArUco board's markers are not found with the one given.
_CHARUCO_DICTIONARIES = [f"DICT_{b}X{b}_{n}" for b in (4, 5, 6, 7) for n in (50, 100, 250, 1000)] + [
    "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_36h11"]


def _markers(gray: np.ndarray, dictionary: str) -> list[int]:
    _, ids, _ = cv2.aruco.ArucoDetector(aruco_dictionary(dictionary),
                                        cv2.aruco.DetectorParameters()).detectMarkers(gray)
    return [] if ids is None else sorted(int(i) for i in ids.ravel())


def diagnose_board(frames: list[tuple[str, np.ndarray]], spec: BoardSpec, max_frames: int = 3) -> str:
    """Why no frame shows ``spec``, found by trying what users get wrong: rows and columns swapped,
    another ChArUco dictionary, OpenCV's pre-4.6 ChArUco layout. ``""`` when none of those helps.

    Looks at the first ``max_frames`` frames only: the search runs the detectors a few dozen times.
    """
    for name, image in frames[:max_frames]:
        gray = to_gray(image)
        swapped = BoardSpec(spec.kind, spec.rows, spec.cols, spec.spacing, spec.marker, spec.dictionary)
        if spec.rows != spec.cols and detect_board(gray, swapped) is not None:
            return (f"{name} shows a {spec.rows}x{spec.cols} {spec.kind} board: swap --cols {spec.cols} "
                    f"and --rows {spec.rows}")
        if spec.kind != "charuco" or spec.marker is None:
            continue
        given = _markers(gray, spec.dictionary)
        if given:
            if _charuco_legacy_found(gray, spec):
                return (f"{name} shows a {spec.cols}x{spec.rows} ChArUco board in OpenCV's pre-4.6 layout "
                        "(even rows), which this OpenCV reads only as a legacy board; regenerate the board")
            return (f"{name} shows {len(given)} {spec.dictionary} markers (ids {given[:8]}"
                    f"{'...' if len(given) > 8 else ''}) but no {spec.cols}x{spec.rows} board: check --cols/--rows "
                    "(squares, not inner corners) and --spacing/--marker")
        counts = {d: len(_markers(gray, d)) for d in _CHARUCO_DICTIONARIES if d != spec.dictionary}
        most = max(counts.values())
        if most >= 4:
            # DICT_5X5_50 is the start of DICT_5X5_100 and so on: every size of one family reads the markers.
            best = [d for d, n in counts.items() if n == most]
            also = f" (also read as {', '.join(best[1:])})" if len(best) > 1 else ""
            return (f"{name} shows {most} {best[0]} markers{also} and none of {spec.dictionary}: "
                    f"try --dictionary {best[0]}")
    return ""


def _charuco_legacy_found(gray: np.ndarray, spec: BoardSpec) -> bool:
    assert spec.marker is not None
    board = cv2.aruco.CharucoBoard((spec.cols, spec.rows), spec.spacing, spec.marker, aruco_dictionary(spec.dictionary))
    board.setLegacyPattern(True)
    _, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    return ids is not None and len(ids) >= 6


def calibrate_intrinsics(
    frames: list[tuple[str, np.ndarray]],
    spec: BoardSpec,
    *,
    model: str = "plumb_bob",
    camera: str = "camera",
    max_rms_px: float = 2.0,
    fix_k3: bool = True,
) -> CalibrationResult:
    """K and distortion from board views by cv2.calibrateCamera (cv2.fisheye.calibrate for equidistant).

    Frames whose own rms exceeds ``max_rms_px`` after a first solve are dropped and the solve repeated.
    """
    height, width = check_image_sizes(frames)
    obs, rejected = board_observations(frames, spec)
    if len(obs) < 3:
        raise CalibrationError(f"intrinsics need at least 3 board views, found {len(obs)} ({[o.name for o in obs]}); "
                               f"frames without a board: {list(rejected)}")
    n_coeffs = {"equidistant": 4, "rational_polynomial": 8}.get(model, 5)
    for attempt in range(2):
        objp = [o.object_points.astype(np.float32).reshape(-1, 1, 3) for o in obs]
        imgp = [o.image_points.astype(np.float32).reshape(-1, 1, 2) for o in obs]
        if model == "equidistant":
            flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
            rms, K, dist, rvecs, tvecs = cv2.fisheye.calibrate(objp, imgp, (width, height), None, None, flags=flags)
            project = cv2.fisheye.projectPoints
        else:
            flags = cv2.CALIB_RATIONAL_MODEL if model == "rational_polynomial" else (cv2.CALIB_FIX_K3 if fix_k3 else 0)
            rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(objp, imgp, (width, height), None, None, flags=flags)
            project = cv2.projectPoints
        reprojected = {o.name: project(p, r, t, K, dist)[0].reshape(-1, 2).astype(np.float64)
                       for o, p, r, t in zip(obs, objp, rvecs, tvecs, strict=True)}
        bad = [o for o in obs if rms_px(reprojected[o.name], o.image_points) > max_rms_px]
        # The last pass keeps its frames: rejecting one there would report K that it still shaped.
        if not bad or len(obs) - len(bad) < 3 or attempt == 1:
            break
        for o in bad:
            rejected[o.name] = f"rms {rms_px(reprojected[o.name], o.image_points):.2f} px > {max_rms_px} px"
        obs = [o for o in obs if o not in bad]
    return CalibrationResult(
        camera=camera, method=f"board-{spec.kind}", height=height, width=width, K=np.asarray(K, np.float64),
        distortion=Distortion(model, tuple(np.asarray(dist, np.float64).ravel()[:n_coeffs].tolist())),
        reprojection_rms_px=float(rms),
        observations=obs, reprojected_px=reprojected, frames_rejected=rejected,
        refinement="cv2.calibrateCamera (LM over all views)",
        extra={"board": f"{spec.cols}x{spec.rows} {spec.kind} @ {spec.spacing} m"},
    )
