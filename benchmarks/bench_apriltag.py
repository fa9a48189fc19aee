"""AprilTag detection: tags found and corner error, raydata's detector vs plain cv2.aruco (same run).

Detectors compared (``tag36h11``):

* ``cv2_default``: ``cv2.aruco.ArucoDetector`` with default parameters (the baseline);
* ``raydata_apriltag``: cv2's AprilTag quad fit + raydata's edge refit (raydata's default before);
* ``raydata_edges``: cv2's contour search with :func:`raydata.calib.apriltag.detector_parameters` + edge refit;
* ``raydata_combined``: both searches, quad-fit corners where it found the tag (raydata's default).

Synthetic: one tag per image at a random tilt, its black square ``--sizes`` pixels wide, blurred and
noisy; prints the share found and the median / 95th-percentile corner error against the true
projection. Real: ``--photos DIR`` (e.g. the AprilTag project's test photos) counts the tags each
detector finds per image; with no ground truth, "found by any detector" is the reference.
Prints one JSON line per (detector, size) and per (detector, photo set).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from raydata.calib.apriltag import aruco_dictionary, detect_tags, tag_corners
from raydata.calib.synthetic import render_planar, tag_texture
from raydata.geometry import make_transform, project_points

K = np.array([[600.0, 0, 319.5], [0, 600, 239.5], [0, 0, 1]])
SIZE = (480, 640)


def cv2_default(gray: np.ndarray) -> dict[int, np.ndarray]:
    det = cv2.aruco.ArucoDetector(aruco_dictionary("tag36h11"), cv2.aruco.DetectorParameters())
    corners, ids, _ = det.detectMarkers(gray)
    if ids is None:
        return {}
    return {int(i): c.reshape(4, 2).astype(np.float64) for c, i in zip(corners, ids.ravel(), strict=True)}


def raydata_detector(refine: str):
    def run(gray: np.ndarray) -> dict[int, np.ndarray]:
        return {d.id: d.corners for d in detect_tags(gray, "tag36h11", refine)}
    return run


DETECTORS = {"cv2_default": cv2_default, "raydata_apriltag": raydata_detector("apriltag"),
             "raydata_edges": raydata_detector("edges"), "raydata_combined": raydata_detector("combined")}


def synthetic(size_px: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, int]:
    """A grey image with one tag whose black square is about ``size_px`` wide, its true corners and id."""
    tag_id = int(rng.integers(0, 500))
    edge = 0.05
    depth = K[0, 0] * edge / size_px
    R = Rotation.from_rotvec(rng.normal(scale=0.35, size=3)).as_matrix() @ np.diag([1, -1, -1.0])
    t = np.array([rng.uniform(-0.25, 0.25) * depth, rng.uniform(-0.2, 0.2) * depth, depth])
    cam_from_tag = make_transform(R, t)
    image = render_planar(K, SIZE, [(tag_texture("tag36h11", tag_id)[0], cam_from_tag, edge)],
                          noise_std=3.0, blur_sigma=0.8, rng=rng)
    truth, _ = project_points(K, cam_from_tag, tag_corners(edge))
    return image, truth, tag_id


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10,12,14,16,18,22,28,40", help="Synthetic tag widths in pixels.")
    ap.add_argument("--trials", type=int, default=20, help="Synthetic images per size.")
    ap.add_argument("--photos", type=Path, help="Folder of real photos of tag36h11 tags (*.png, *.jpg).")
    args = ap.parse_args()

    for size_px in [float(s) for s in args.sizes.split(",")]:
        rng = np.random.default_rng(int(size_px * 10))
        views = [synthetic(size_px, rng) for _ in range(args.trials)]
        for name, detect in DETECTORS.items():
            start = time.perf_counter()
            errors, found = [], 0
            for image, truth, tag_id in views:
                got = detect(image)
                if tag_id in got:
                    found += 1
                    errors.extend(np.linalg.norm(got[tag_id] - truth, axis=1))
            err = np.asarray(errors)
            print(json.dumps({"bench": "apriltag_synthetic", "detector": name, "tag_px": size_px,
                              "found": found, "trials": args.trials,
                              "corner_err_px_median": round(float(np.median(err)), 3) if len(err) else None,
                              "corner_err_px_p95": round(float(np.percentile(err, 95)), 3) if len(err) else None,
                              "ms_per_image": round(1000 * (time.perf_counter() - start) / args.trials, 2)}))
    if args.photos:
        files = sorted(p for p in args.photos.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
        grays = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in files]
        found = {}
        for name, detect in DETECTORS.items():
            start = time.perf_counter()
            found[name] = [set(detect(g)) for g in grays]
            elapsed = time.perf_counter() - start
            found[name + "_ms"] = 1000 * elapsed / max(1, len(grays))
        union = [set().union(*(found[n][i] for n in DETECTORS)) for i in range(len(grays))]
        for name in DETECTORS:
            print(json.dumps({"bench": "apriltag_photos", "detector": name, "images": len(grays),
                              "tags_found": sum(len(s) for s in found[name]),
                              "tags_found_by_any": sum(len(s) for s in union),
                              "missed": {files[i].name: sorted(union[i] - found[name][i])
                                         for i in range(len(grays)) if union[i] - found[name][i]},
                              "ms_per_image": round(found[name + "_ms"], 1)}))


if __name__ == "__main__":
    main()
