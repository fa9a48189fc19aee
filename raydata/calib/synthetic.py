"""Synthetic calibration images: tags and boards warped into views with known K and pose.

Used by the tests and the docs' worked examples. Rendering is supersampled (``oversample`` x
oversample) and area-averaged down, so edges are anti-aliased like a real lens would blur them.
"""

from __future__ import annotations

import cv2
import numpy as np

from raydata.calib.apriltag import TagLayout, aruco_dictionary
from raydata.calib.boards import BoardSpec
from raydata.geometry import look_at, resize_intrinsics

__all__ = ["board_texture", "look_at", "render_planar", "render_tags", "tag_texture"]


def tag_texture(family: str, tag_id: int, pixels_per_bit: int = 16) -> tuple[np.ndarray, float]:
    """A tag's black square as a grey image and the fraction of it that the tag's ``size`` spans (1)."""
    d = aruco_dictionary(family)
    bits = d.markerSize + 2
    return cv2.aruco.generateImageMarker(d, tag_id, bits * pixels_per_bit, borderBits=1), 1.0


def board_texture(spec: BoardSpec, pixels_per_square: int = 40) -> tuple[np.ndarray, float]:
    """A calibration board as a square grey texture (white padding) and that square's edge in metres.

    The board is centred in the texture. ``checkerboard``: ``cols x rows`` inner corners;
    ``circles``: ``cols x rows`` dark dots of diameter 0.6 spacing; ``charuco``: ``cols x rows``
    squares drawn by cv2.aruco.
    """
    p = pixels_per_square
    if spec.kind == "checkerboard":
        board = (np.add.outer(np.arange((spec.rows + 1) * p) // p, np.arange((spec.cols + 1) * p) // p) % 2 * 255)
        board = board.astype(np.uint8)
    elif spec.kind == "circles":
        board = np.full(((spec.rows + 1) * p, (spec.cols + 1) * p), 255, np.uint8)
        for j in range(spec.rows):
            for i in range(spec.cols):
                # Drawn at 16x sub-pixel precision so that dot centres sit exactly on the grid.
                cv2.circle(board, ((i + 1) * p * 16 - 8, (j + 1) * p * 16 - 8), int(0.3 * p * 16), 0, -1, cv2.LINE_AA,
                           4)
    elif spec.kind == "charuco":
        assert spec.marker is not None
        charuco = cv2.aruco.CharucoBoard((spec.cols, spec.rows), spec.spacing, spec.marker,
                                         aruco_dictionary(spec.dictionary))
        board = charuco.generateImage((spec.cols * p, spec.rows * p), marginSize=0, borderBits=1)
    else:
        raise ValueError(f"no synthetic texture for board {spec.kind!r}")
    n = max(board.shape)
    top, left = (n - board.shape[0]) // 2, (n - board.shape[1]) // 2
    square = cv2.copyMakeBorder(board, top, n - board.shape[0] - top, left, n - board.shape[1] - left,
                                cv2.BORDER_CONSTANT, value=255)
    return square, n / p * spec.spacing


def render_tags(K: np.ndarray, image_size: tuple[int, int], layout: TagLayout, cam_from_world: np.ndarray,
                **kwargs: object) -> np.ndarray:
    """Every tag of ``layout`` (all need ``world_from_tag``) seen by a camera at ``cam_from_world``."""
    planes = [(tag_texture(layout.family, i)[0], cam_from_world @ t.world_from_tag,
               t.size) for i, t in layout.tags.items()]
    return render_planar(K, image_size, planes, **kwargs)  # type: ignore[arg-type]


def render_planar(
    K: np.ndarray,
    image_size: tuple[int, int],
    planes: list[tuple[np.ndarray, np.ndarray, float]],
    *,
    background: int = 128,
    oversample: int = 3,
    noise_std: float = 0.0,
    blur_sigma: float = 0.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Render textured squares into a grey ``uint8`` image of ``image_size = (H, W)``.

    Each plane is ``(texture, cam_from_plane, size)``: a square texture of edge ``size`` metres
    centred at the plane origin, x right, y up (texture row 0 at +y), z out of the face. A white
    quiet zone of a quarter edge surrounds each texture, as on a printed tag.
    """
    H, W = image_size
    s = oversample
    K_hi = resize_intrinsics(K, (H, W), (H * s, W * s))
    canvas = np.full((H * s, W * s), float(background), dtype=np.float32)
    for texture, cam_from_plane, size in planes:
        n = texture.shape[0]
        margin = n // 4
        padded = cv2.copyMakeBorder(texture, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
        # Texture pixel (x, y) (centre at integer coordinates, edges at -0.5 and n - 0.5) -> plane (X, Y).
        a = size / n
        plane_from_tex = np.array([[a, 0.0, (0.5 - margin) * a - 0.5 * size],
                                   [0.0, -a, 0.5 * size - (0.5 - margin) * a],
                                   [0.0, 0.0, 1.0]])
        R, t = cam_from_plane[:3, :3], cam_from_plane[:3, 3]
        H_img = K_hi @ np.column_stack([R[:, 0], R[:, 1], t]) @ plane_from_tex
        size_hi = (W * s, H * s)
        warped = cv2.warpPerspective(padded.astype(np.float32), H_img, size_hi, flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.ones_like(padded, dtype=np.float32), H_img, size_hi, flags=cv2.INTER_LINEAR)
        canvas = canvas * (1.0 - mask) + warped
    image = cv2.resize(canvas, (W, H), interpolation=cv2.INTER_AREA)
    if blur_sigma > 0:
        image = cv2.GaussianBlur(image, (0, 0), blur_sigma)
    if noise_std > 0:
        image = image + (rng or np.random.default_rng(0)).normal(scale=noise_std, size=image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)
