"""Cameras, rigid transforms and Plücker ray maps.

Conventions (docs/conventions.md, each one tested):

* Camera axes are OpenCV's: x right, y down, z forward.
* Every transform is a 4x4 matrix named ``a_from_b``: it maps points in frame ``b`` to frame ``a``.
  Extrinsics are ``cam_from_world`` (the paper's ``(R, t)``). Units are metres.
* Pixel ``(u, v)`` is column ``u``, row ``v``; its centre sits at continuous coordinate ``(u, v)``.
* A Plücker ray is ``r = [d, m]`` with ``o = -Rᵀt``, ``d = normalize(Rᵀ K⁻¹ [u, v, 1]ᵀ)`` (pixels are
  undistorted first when the camera has lens distortion) and ``m = o × d``.
* Patch pooling averages the per-pixel ``[d, m]`` over ``p x p`` patches without renormalising.

All functions take numpy arrays and broadcast over leading dimensions: ``K`` is ``(..., 3, 3)`` and a
pose ``(..., 4, 4)``. :func:`rays_from_camera_directions` also accepts torch tensors so that a policy
can rotate cached ray grids on the fly.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from raydata.errors import GeometryError as GeometryError

__all__ = [
    "CAMERA_ATOL",
    "CV_FROM_GL",
    "Distortion",
    "GeometryError",
    "bad_cameras",
    "camera_center",
    "center_crop_box",
    "crop_intrinsics",
    "crop_resize_intrinsics",
    "interpolate_transforms",
    "intrinsics_faults",
    "intrinsics_from_fovy",
    "invert_transform",
    "make_transform",
    "opencv_cam_from_opengl_cam",
    "patch_rays",
    "pixel_directions",
    "plucker_rays",
    "pooled_camera_directions",
    "project_points",
    "rays_from_camera_directions",
    "resize_intrinsics",
    "rotation_faults",
    "transform_faults",
    "transform_from_xyz_quat",
    "undistort_pixels",
    "validate_intrinsics",
    "validate_rotation",
    "validate_transform",
    "xyz_quat_from_transform",
]


# ---------------------------------------------------------------------------------------------------
# Lens distortion
# ---------------------------------------------------------------------------------------------------

_DISTORTION_ALIASES = {
    "plumb_bob": "plumb_bob",
    "radtan": "plumb_bob",
    "radial-tangential": "plumb_bob",
    "brown_conrady": "plumb_bob",
    "opencv": "plumb_bob",
    "rational_polynomial": "rational_polynomial",
    "equidistant": "equidistant",
    "equi": "equidistant",
    "fisheye": "equidistant",
    "kannala_brandt": "equidistant",
}
_NO_DISTORTION = {"", "none", "pinhole"}
_COEFF_COUNTS = {"plumb_bob": (4, 5, 8), "rational_polynomial": (8,), "equidistant": (4,)}


@dataclass(frozen=True)
class Distortion:
    """OpenCV lens distortion: ``model`` in ``plumb_bob | rational_polynomial | equidistant``.

    ``coeffs`` follow OpenCV's order: plumb_bob ``(k1, k2, p1, p2[, k3])``, rational_polynomial
    ``(k1, k2, p1, p2, k3, k4, k5, k6)``, equidistant ``(k1, k2, k3, k4)`` (``cv2.fisheye``).
    Distortion acts on normalised image coordinates, so it is unchanged by crops and resizes.
    """

    model: str
    coeffs: tuple[float, ...]

    def __post_init__(self) -> None:
        model = _DISTORTION_ALIASES.get(self.model.lower())
        if model is None:
            raise GeometryError(
                f"unknown distortion model {self.model!r}; expected one of {sorted(_DISTORTION_ALIASES)}"
            )
        coeffs = tuple(float(c) for c in np.asarray(self.coeffs, dtype=np.float64).ravel())
        if model == "plumb_bob" and len(coeffs) == 8:
            model = "rational_polynomial"
        if len(coeffs) not in _COEFF_COUNTS[model]:
            raise GeometryError(
                f"distortion model {model} takes {' or '.join(map(str, _COEFF_COUNTS[model]))} "
                f"coefficients, got {len(coeffs)}"
            )
        if not np.all(np.isfinite(coeffs)):
            raise GeometryError(f"distortion coefficients must be finite, got {coeffs}")
        object.__setattr__(self, "model", model)
        object.__setattr__(self, "coeffs", coeffs)

    @classmethod
    def parse(cls, model: str | None, coeffs: Any) -> Distortion | None:
        """Build from a ROS/Kalibr-style ``(model, coefficients)`` pair; all-zero or empty means none."""
        values = np.asarray([] if coeffs is None else coeffs, dtype=np.float64).ravel()
        if model is None or model.lower() in _NO_DISTORTION or values.size == 0 or not values.any():
            return None
        return cls(model, tuple(values))

    @property
    def array(self) -> np.ndarray:
        return np.asarray(self.coeffs, dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        return {"model": self.model, "coeffs": list(self.coeffs)}

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> Distortion | None:
        if not data:
            return None
        return cls.parse(data.get("model"), data.get("coeffs"))


# ---------------------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------------------


#: The one tolerance of "a valid camera", shared by the writer's checks and ``raydata validate`` (so
#: whatever the writer accepts validates): how far ``R Rᵀ`` may be from ``I``, a pose's last row from
#: ``[0, 0, 0, 1]`` and the fixed entries of K from ``[0, fy, cy] / [0, 0, 1]``. float32 round-off of a
#: real calibration is about 1e-7.
CAMERA_ATOL = 1e-5


def _first_bad(mask: np.ndarray) -> str:
    idx = np.argwhere(mask)
    return "" if idx.size == 0 or idx.shape[1] == 0 else f" at index {tuple(int(i) for i in idx[0])}"


def _matrices(value: np.ndarray, size: int, what: str) -> np.ndarray:
    M = np.asarray(value, dtype=np.float64)
    if M.ndim < 2 or M.shape[-2:] != (size, size):
        raise GeometryError(f"{what}: expected (..., {size}, {size}), got shape {M.shape}")
    return M


def rotation_faults(rotation: np.ndarray, atol: float = CAMERA_ATOL) -> dict[str, np.ndarray]:
    """Per matrix, each way a rotation can be invalid.

    Args:
        rotation: ``(..., 3, 3)``.
        atol: allowed ``max |R Rᵀ - I|``.

    Returns:
        ``{reason: mask}``, each mask a bool array of the leading shape ``(...)``; a matrix is valid
        when no mask is set. A non-finite matrix sets only the first mask.

    >>> faults = rotation_faults(np.stack([np.eye(3), np.diag([1.0, 1.0, -1.0]), 1.1 * np.eye(3)]))
    >>> for reason, mask in faults.items():
    ...     print(mask.tolist(), reason)
    [False, False, False] contains NaN or inf
    [False, False, True] not orthonormal (max |R Rᵀ - I| > 1e-05)
    [False, True, False] det < 0, a reflection, not a rotation
    """
    R = _matrices(rotation, 3, "rotation")
    finite = np.isfinite(R).all(axis=(-2, -1))
    R = np.where(finite[..., None, None], R, np.eye(3))
    err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(axis=(-2, -1))
    return {
        "contains NaN or inf": ~finite,
        f"not orthonormal (max |R Rᵀ - I| > {atol:g})": err > atol,
        "det < 0, a reflection, not a rotation": np.linalg.det(R) < 0,
    }


def transform_faults(transform: np.ndarray, atol: float = CAMERA_ATOL) -> dict[str, np.ndarray]:
    """Per matrix, each way a rigid transform ``(..., 4, 4)`` can be invalid.

    Args:
        transform: ``(..., 4, 4)`` ``a_from_b``.
        atol: the tolerance of the rotation and of the last row ``[0, 0, 0, 1]``.

    Returns:
        ``{reason: mask}`` with masks of the leading shape ``(...)``, as :func:`rotation_faults`.

    >>> T = np.stack([np.eye(4)] * 3)
    >>> T[1, 3, 3] = 1 + 5e-6  # float round-off: still valid
    >>> T[2, 3, 0] = 0.1
    >>> bad = np.logical_or.reduce(list(transform_faults(T).values()))
    >>> bad.tolist()
    [False, False, True]
    """
    T = _matrices(transform, 4, "transform")
    faults = rotation_faults(T[..., :3, :3], atol)
    finite = np.isfinite(T).all(axis=(-2, -1))
    bottom = np.abs(np.where(finite[..., None], T[..., 3, :], [0, 0, 0, 1]) - [0, 0, 0, 1]).max(axis=-1)
    return {"contains NaN or inf": ~finite, "last row must be [0, 0, 0, 1]": bottom > atol,
            **{reason: mask for reason, mask in faults.items() if reason != "contains NaN or inf"}}


def intrinsics_faults(K: np.ndarray, atol: float = CAMERA_ATOL) -> dict[str, np.ndarray]:
    """Per matrix, each way intrinsics can break the form ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.

    Args:
        K: ``(..., 3, 3)`` pixel intrinsics.
        atol: the tolerance of the fixed entries ``K[1, 0]`` and ``K[2]``.

    Returns:
        ``{reason: mask}`` with masks of the leading shape ``(...)``; focal lengths must be positive.

    >>> K = np.stack([intrinsics_from_fovy(60, 48, 64)] * 2)
    >>> K[1, 1, 1] = -K[1, 1, 1]
    >>> [reason for reason, mask in intrinsics_faults(K).items() if mask[1]]
    ['focal lengths must be positive']
    """
    K = _matrices(K, 3, "intrinsics")
    finite = np.isfinite(K).all(axis=(-2, -1))
    K = np.where(finite[..., None, None], K, np.eye(3))
    form = np.maximum(np.abs(K[..., 2, :] - [0, 0, 1]).max(axis=-1), np.abs(K[..., 1, 0]))
    return {
        "contains NaN or inf": ~finite,
        "focal lengths must be positive": (K[..., 0, 0] <= 0) | (K[..., 1, 1] <= 0),
        f"must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (within {atol:g})": form > atol,
    }


def bad_cameras(K: np.ndarray | None = None, cam_from_world: np.ndarray | None = None) -> np.ndarray:
    """Which frames have invalid intrinsics or an invalid pose (either may be left out).

    Args:
        K: ``(N, 3, 3)`` or None.
        cam_from_world: ``(N, 4, 4)`` or None.

    Returns:
        ``(N,)`` bool, True where :func:`intrinsics_faults` or :func:`transform_faults` finds a fault.

    >>> T = np.stack([np.eye(4), np.full((4, 4), np.nan)])
    >>> bad_cameras(cam_from_world=T).tolist()
    [False, True]
    """
    masks = [*(intrinsics_faults(K).values() if K is not None else ()),
             *(transform_faults(cam_from_world).values() if cam_from_world is not None else ())]
    if not masks:
        raise GeometryError("bad_cameras: give K, cam_from_world or both")
    return np.asarray(np.logical_or.reduce(masks), dtype=bool)


def _raise_first(faults: dict[str, np.ndarray], what: str) -> None:
    for reason, mask in faults.items():
        if mask.any():
            raise GeometryError(f"{what}: {reason}{_first_bad(mask)}")


def validate_rotation(rotation: np.ndarray, what: str = "rotation", atol: float = CAMERA_ATOL) -> None:
    """Raise :class:`GeometryError` naming the first bad index unless every rotation is valid.

    Args:
        rotation: ``(..., 3, 3)``: finite, orthonormal (``atol``) with det +1.
        what: the name used in the message.

    >>> validate_rotation(np.diag([1.0, -1.0, 1.0]), "R")
    Traceback (most recent call last):
    raydata.errors.GeometryError: R: det < 0, a reflection, not a rotation
    """
    _raise_first(rotation_faults(_matrices(rotation, 3, what), atol), what)


def validate_transform(transform: np.ndarray, what: str = "transform", atol: float = CAMERA_ATOL) -> None:
    """Raise :class:`GeometryError` unless every ``(..., 4, 4)`` is a finite rigid transform.

    Args:
        transform: ``(..., 4, 4)``; see :func:`transform_faults`.
        what: the name used in the message.

    >>> batch = np.stack([np.eye(4)] * 3)
    >>> batch[2, 0, 1] = 0.3
    >>> validate_transform(batch, "pose")
    Traceback (most recent call last):
    raydata.errors.GeometryError: pose: not orthonormal (max |R Rᵀ - I| > 1e-05) at index (2,)
    """
    _raise_first(transform_faults(_matrices(transform, 4, what), atol), what)


def validate_intrinsics(K: np.ndarray, what: str = "intrinsics") -> None:
    """Raise :class:`GeometryError` unless every ``(..., 3, 3)`` K is valid (see :func:`intrinsics_faults`).

    Args:
        K: ``(..., 3, 3)``.
        what: the name used in the message.

    >>> validate_intrinsics(intrinsics_from_fovy(60, 48, 64))
    >>> validate_intrinsics(np.diag([-1.0, 1.0, 1.0]), "K")
    Traceback (most recent call last):
    raydata.errors.GeometryError: K: focal lengths must be positive
    """
    _raise_first(intrinsics_faults(_matrices(K, 3, what)), what)


# ---------------------------------------------------------------------------------------------------
# Rigid transforms
# ---------------------------------------------------------------------------------------------------

#: ``cam_cv_from_cam_gl``: OpenGL/MuJoCo cameras look along -z with y up; OpenCV along +z with y down.
CV_FROM_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """``a_from_b`` from its rotation and translation.

    Args:
        rotation: ``(..., 3, 3)``.
        translation: ``(..., 3)`` metres; leading dimensions broadcast with ``rotation``'s.

    Returns:
        ``(..., 4, 4)`` float64 with last row ``[0, 0, 0, 1]``.

    >>> make_transform(np.eye(3), [1.0, 2.0, 3.0])[:3, 3].tolist()
    [1.0, 2.0, 3.0]
    >>> make_transform(np.eye(3), np.zeros((5, 3))).shape
    (5, 4, 4)
    """
    R = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(a_from_b: np.ndarray) -> np.ndarray:
    """``b_from_a`` of a rigid ``a_from_b`` (exact: Rᵀ and -Rᵀt, no general matrix inverse).

    Args:
        a_from_b: ``(..., 4, 4)`` rigid transforms.

    Returns:
        ``(..., 4, 4)`` float64 ``b_from_a``.

    >>> T = make_transform(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [1.0, 0.0, 0.0])
    >>> bool(np.allclose(invert_transform(T) @ T, np.eye(4)))
    True
    """
    T = np.asarray(a_from_b, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    """The camera centre in the world, ``o = -Rᵀt``.

    Args:
        cam_from_world: ``(..., 4, 4)``.

    Returns:
        ``(..., 3)`` float64 world points (metres).

    >>> (camera_center(make_transform(np.eye(3), [0.0, 0.0, -2.0])) + 0.0).tolist()  # + 0.0: no -0.0
    [0.0, 0.0, 2.0]
    """
    T = np.asarray(cam_from_world, dtype=np.float64)
    center: np.ndarray = -np.einsum("...ji,...j->...i", T[..., :3, :3], T[..., :3, 3])
    return center


def opencv_cam_from_opengl_cam(cam_gl_from_world: np.ndarray) -> np.ndarray:
    """``cam_from_world`` in OpenCV axes from one in OpenGL axes (the map is its own inverse).

    Args:
        cam_gl_from_world: ``(..., 4, 4)`` pose of a camera looking along -z with y up.

    Returns:
        ``(..., 4, 4)`` float64 pose of the same camera with OpenCV axes (+z forward, y down).

    >>> T = opencv_cam_from_opengl_cam(np.eye(4))
    >>> (T @ [0.0, 0.0, -1.0, 1.0]).tolist()  # a point ahead of the GL camera is at +z in OpenCV
    [0.0, 0.0, 1.0, 1.0]
    """
    return CV_FROM_GL @ np.asarray(cam_gl_from_world, dtype=np.float64)


def transform_from_xyz_quat(xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """``a_from_b`` from translation and a unit quaternion in ROS order ``(x, y, z, w)``.

    Args:
        xyz: ``(..., 3)`` metres.
        quat_xyzw: ``(..., 4)``, normalised here; must be finite and non-zero.

    Returns:
        ``(..., 4, 4)`` float64.

    >>> T = transform_from_xyz_quat([1.0, 2.0, 3.0], [0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    >>> np.round(T[:3, :3] @ [1.0, 0.0, 0.0], 6).tolist()  # 90 degrees about z
    [0.0, 1.0, 0.0]
    """
    quat = np.asarray(quat_xyzw, dtype=np.float64)
    norm = np.linalg.norm(quat, axis=-1, keepdims=True)
    if not np.all(np.isfinite(quat)) or np.any(norm < 1e-9):
        raise GeometryError(f"quaternion must be finite and non-zero, got {quat.tolist()}")
    R = Rotation.from_quat((quat / norm).reshape(-1, 4)).as_matrix().reshape(quat.shape[:-1] + (3, 3))
    return make_transform(R, xyz)


def xyz_quat_from_transform(a_from_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`transform_from_xyz_quat`.

    Args:
        a_from_b: ``(..., 4, 4)`` rigid transforms.

    Returns:
        ``(xyz, quat_xyzw)``: ``(..., 3)`` and ``(..., 4)`` unit quaternions in ROS order.

    >>> xyz, quat = xyz_quat_from_transform(make_transform(np.eye(3), [1.0, 2.0, 3.0]))
    >>> xyz.tolist(), quat.tolist()
    ([1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0])
    """
    T = np.asarray(a_from_b, dtype=np.float64)
    quat = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(T.shape[:-2] + (4,))
    return T[..., :3, 3].copy(), quat


def interpolate_transforms(times: np.ndarray, transforms: np.ndarray, query_times: np.ndarray) -> np.ndarray:
    """Rigid transforms at ``query_times``: linear in translation, slerp in rotation.

    Args:
        times: ``(N,)`` strictly increasing sample times.
        transforms: ``(N, 4, 4)`` rigid transforms at ``times``.
        query_times: any shape ``Q``; outside ``[times[0], times[-1]]`` they are clamped (a static
            transform published once is valid for the whole recording).

    Returns:
        ``Q + (4, 4)`` float64.

    >>> T = np.stack([np.eye(4), make_transform(np.eye(3), [2.0, 0.0, 0.0])])
    >>> interpolate_transforms([0.0, 1.0], T, [0.25, 5.0])[:, 0, 3].tolist()
    [0.5, 2.0]
    """
    times = np.asarray(times, dtype=np.float64)
    T = np.asarray(transforms, dtype=np.float64)
    q = np.clip(np.asarray(query_times, dtype=np.float64), times[0], times[-1])
    if len(times) == 1:
        return np.broadcast_to(T[0], q.shape + (4, 4)).copy()
    if np.any(np.diff(times) <= 0):
        raise GeometryError("interpolate_transforms: times must be strictly increasing")
    slerp = Slerp(times, Rotation.from_matrix(T[:, :3, :3]))
    xyz = np.stack([np.interp(q, times, T[:, i, 3]) for i in range(3)], axis=-1)
    return make_transform(slerp(q.ravel()).as_matrix().reshape(q.shape + (3, 3)), xyz)


# ---------------------------------------------------------------------------------------------------
# Intrinsics under resizes and crops
# ---------------------------------------------------------------------------------------------------


def intrinsics_from_fovy(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """K of a MuJoCo camera (vertical field of view, square pixels), in the pixel-centre convention.

    MuJoCo puts the principal point at the image centre ``(W/2, H/2)`` in a convention where pixel
    centres sit at half-integers, so under ours it is ``(W/2 - 0.5, H/2 - 0.5)``.

    Args:
        fovy_deg: vertical field of view in degrees.
        height, width: image size in pixels.

    Returns:
        ``(3, 3)`` float64 K.

    >>> intrinsics_from_fovy(90, 100, 200).tolist()
    [[50.00000000000001, 0.0, 99.5], [0.0, 50.00000000000001, 49.5], [0.0, 0.0, 1.0]]
    """
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0 - 0.5], [0.0, f, height / 2.0 - 0.5], [0.0, 0.0, 1.0]])


def crop_intrinsics(K: np.ndarray, x0: float, y0: float) -> np.ndarray:
    """K after cropping the image at column ``x0``, row ``y0`` (``cx -= x0``, ``cy -= y0``).

    Args:
        K: ``(..., 3, 3)``.
        x0, y0: the crop's top-left pixel in the source image.

    Returns:
        ``(..., 3, 3)`` float64 copy.

    >>> crop_intrinsics(intrinsics_from_fovy(90, 100, 200), 50, 0)[:2, 2].tolist()
    [49.5, 49.5]
    """
    K = np.array(K, dtype=np.float64)
    K[..., 0, 2] -= x0
    K[..., 1, 2] -= y0
    return K


def resize_intrinsics(K: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """K after resizing an image from ``src_hw`` to ``dst_hw`` (``f *= s``, ``c = (c + 0.5) s - 0.5``).

    This matches ``cv2.resize``, which maps destination pixel centres to ``(x + 0.5) / s - 0.5``.

    Args:
        K: ``(..., 3, 3)``.
        src_hw, dst_hw: ``(height, width)`` before and after.

    Returns:
        ``(..., 3, 3)`` float64 copy.

    >>> resize_intrinsics(intrinsics_from_fovy(90, 100, 200), (100, 200), (50, 100))[:2, 2].tolist()
    [49.5, 24.5]
    """
    K = np.array(K, dtype=np.float64)
    sy, sx = dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1]
    K[..., 0, :] *= sx  # fx, skew, cx
    K[..., 1, 1:] *= sy  # fy, cy
    K[..., 0, 2] += 0.5 * sx - 0.5
    K[..., 1, 2] += 0.5 * sy - 0.5
    return K


def center_crop_box(src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> tuple[int, int, int, int]:
    """The largest centred crop of ``src_hw`` with the aspect of ``dst_hw``.

    Args:
        src_hw, dst_hw: ``(height, width)`` of the source image and of the wanted output.

    Returns:
        ``(x0, y0, width, height)`` of the crop in source pixels.

    >>> center_crop_box((480, 640), (256, 256))
    (80, 0, 480, 480)
    """
    H, W = src_hw
    h_dst, w_dst = dst_hw
    if W * h_dst > H * w_dst:  # source is wider: crop columns
        crop_w, crop_h = round(H * w_dst / h_dst), H
    else:
        crop_w, crop_h = W, round(W * h_dst / w_dst)
    return (W - crop_w) // 2, (H - crop_h) // 2, crop_w, crop_h


def crop_resize_intrinsics(
    K: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]
) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """K after the usual centre crop to ``dst_hw``'s aspect then resize to ``dst_hw``; and the crop box.

    Args:
        K: ``(..., 3, 3)`` of the source image.
        src_hw, dst_hw: ``(height, width)`` before and after.

    Returns:
        ``(K, (x0, y0, width, height))``: the new ``(..., 3, 3)`` K and the crop of :func:`center_crop_box`.

    >>> K, box = crop_resize_intrinsics(intrinsics_from_fovy(90, 480, 640), (480, 640), (240, 240))
    >>> box, K[:2, 2].tolist()  # the principal point stays at the centre
    ((80, 0, 480, 480), [119.5, 119.5])
    """
    box = center_crop_box(src_hw, dst_hw)
    x0, y0, w, h = box
    return resize_intrinsics(crop_intrinsics(K, x0, y0), (h, w), dst_hw), box


# ---------------------------------------------------------------------------------------------------
# Projection and unprojection
# ---------------------------------------------------------------------------------------------------

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)


def undistort_pixels(pixels: np.ndarray, K: np.ndarray, distortion: Distortion | None) -> np.ndarray:
    """Normalised image coordinates ``(x, y)`` (on the plane z = 1) of pixels of one camera.

    Args:
        pixels: ``(..., 2)`` ``(u, v)`` pixel coordinates.
        K: ``(3, 3)``.
        distortion: the lens model, or None for a pinhole.

    Returns:
        ``(..., 2)`` float64.

    >>> K = intrinsics_from_fovy(90, 100, 100)
    >>> np.round(undistort_pixels(np.array([[49.5, 49.5], [99.5, 49.5]]), K, None), 9).tolist()  # centre, edge
    [[0.0, 0.0], [1.0, 0.0]]
    """
    pts = np.asarray(pixels, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    flat = pts.reshape(-1, 1, 2)
    if distortion is None:
        xy = (flat[:, 0, :] - K[:2, 2]) @ np.linalg.inv(K[:2, :2]).T
        return np.asarray(xy).reshape(pts.shape)
    if abs(K[0, 1]) > 1e-12:
        # OpenCV's distortion models ignore skew; silently dropping it would bend every ray.
        raise GeometryError("intrinsics with skew are not supported together with lens distortion")
    if distortion.model == "equidistant":
        xy = cv2.fisheye.undistortPoints(flat, K, distortion.array, criteria=_UNDISTORT_CRITERIA)
    elif hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
        xy = cv2.undistortPointsIter(flat, K, distortion.array, None, None, _UNDISTORT_CRITERIA)
    else:  # OpenCV 5 folded the iterative variant into undistortPoints
        xy = cv2.undistortPoints(flat, K, distortion.array, criteria=_UNDISTORT_CRITERIA)
    return np.asarray(xy).reshape(pts.shape)


def project_points(
    K: np.ndarray, cam_from_world: np.ndarray, points_world: np.ndarray, distortion: Distortion | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Where world points land in one camera.

    Args:
        K: ``(3, 3)``.
        cam_from_world: ``(4, 4)``.
        points_world: ``(N, 3)`` metres.
        distortion: the lens model, or None for a pinhole.

    Returns:
        ``(uv, depth)``: pixel coordinates ``(N, 2)`` and depths along +z ``(N,)``.

    >>> K = intrinsics_from_fovy(90, 100, 100)
    >>> uv, depth = project_points(K, np.eye(4), np.array([[0.0, 0.0, 2.0], [2.0, 0.0, 2.0]]))
    >>> uv.tolist(), depth.tolist()
    ([[49.5, 49.5], [99.5, 49.5]], [2.0, 2.0])
    """
    X = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(cam_from_world, dtype=np.float64)
    X_cam = X @ T[:3, :3].T + T[:3, 3]
    depth = X_cam[:, 2]
    if distortion is None:
        uvw = X_cam @ np.asarray(K, dtype=np.float64).T
        return uvw[:, :2] / uvw[:, 2:3], depth
    rvec, tvec = np.zeros(3), np.zeros(3)
    if distortion.model == "equidistant":
        uv, _ = cv2.fisheye.projectPoints(X_cam.reshape(-1, 1, 3), rvec, tvec, K, distortion.array)
    else:
        uv, _ = cv2.projectPoints(X_cam, rvec, tvec, K, distortion.array)
    return uv.reshape(-1, 2), depth


def pixel_directions(
    K: np.ndarray, height: int, width: int, distortion: Distortion | None = None
) -> np.ndarray:
    """Unit camera-frame viewing directions of every pixel centre.

    Args:
        K: ``(3, 3)``.
        height, width: image size in pixels.
        distortion: the lens model, or None for a pinhole.

    Returns:
        ``(H, W, 3)`` float64 unit vectors.

    >>> d = pixel_directions(intrinsics_from_fovy(90, 3, 3), 3, 3)
    >>> d.shape, d[1, 1].tolist()  # the centre pixel looks straight ahead
    ((3, 3, 3), [0.0, 0.0, 1.0])
    """
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    xy = undistort_pixels(np.stack([u, v], axis=-1), K, distortion)
    d = np.concatenate([xy, np.ones((height, width, 1))], axis=-1)
    unit: np.ndarray = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return unit


@functools.lru_cache(maxsize=64)
def _pooled_directions_cached(
    K_bytes: bytes, height: int, width: int, patch_size: int, distortion: Distortion | None
) -> np.ndarray:
    K = np.frombuffer(K_bytes, dtype=np.float64).reshape(3, 3)
    d = pixel_directions(K, height, width, distortion)
    p = patch_size
    pooled: np.ndarray = d.reshape(height // p, p, width // p, p, 3).mean(axis=(1, 3))
    pooled.setflags(write=False)
    return pooled


def pooled_camera_directions(
    K: np.ndarray, height: int, width: int, patch_size: int, distortion: Distortion | None = None
) -> np.ndarray:
    """Mean of the unit camera-frame directions over each ``p x p`` patch.

    Not renormalised (the paper pools raw ``[d, m]``). Cached per intrinsics: for a fixed K this grid
    is a constant that each frame's pose only rotates.

    Args:
        K: ``(3, 3)``.
        height, width: image size, both divisible by ``patch_size``.
        patch_size: ``p``.
        distortion: the lens model, or None for a pinhole.

    Returns:
        ``(H/p, W/p, 3)`` float64, read-only (shared by the cache).

    >>> grid = pooled_camera_directions(intrinsics_from_fovy(60, 32, 48), 32, 48, 16)
    >>> grid.shape, bool((np.linalg.norm(grid, axis=-1) < 1).all())  # means of unit vectors are shorter
    ((2, 3, 3), True)
    """
    _check_patch(height, width, patch_size)
    K = np.ascontiguousarray(K, dtype=np.float64)
    validate_intrinsics(K)
    return _pooled_directions_cached(K.tobytes(), int(height), int(width), int(patch_size), distortion)


def _check_patch(height: int, width: int, patch_size: int) -> None:
    if patch_size < 1 or height % patch_size or width % patch_size:
        raise GeometryError(
            f"image size {height}x{width} is not divisible by patch size {patch_size}"
        )


def _torch_rays_from_camera_directions(directions_cam: Any, cam_from_world: Any) -> Any:
    """The torch path of :func:`rays_from_camera_directions` (differentiable, on the poses' device)."""
    import torch

    R = cam_from_world[..., :3, :3]
    t = cam_from_world[..., :3, 3]
    origin = -torch.einsum("...ji,...j->...i", R, t)
    d = torch.einsum("...ji,...hwj->...hwi", R, directions_cam.to(R.dtype))
    o = origin[..., None, None, :].expand_as(d)
    return torch.cat([d, torch.cross(o, d, dim=-1)], dim=-1)


def rays_from_camera_directions(directions_cam: Any, cam_from_world: Any) -> Any:
    """Plücker rays ``[d, m]`` from camera-frame directions and ``cam_from_world``.

    Because ``d_world = Rᵀ d_cam`` is linear and the camera centre ``o`` is the same for every pixel,
    rotating the mean of ``d_cam`` and crossing with ``o`` gives exactly the mean of the per-pixel
    rays. Works for numpy arrays and torch tensors.

    Args:
        directions_cam: a grid ``(h, w, 3)``, or batched ``(N, h, w, 3)`` matching the poses.
        cam_from_world: ``(4, 4)`` or ``(N, 4, 4)``.

    Returns:
        ``(h, w, 6)`` or ``(N, h, w, 6)``: ``d`` then the moment ``m = o × d``.

    >>> T = make_transform(np.eye(3), [0.0, 0.0, -1.0])  # camera at z = 1 world, looking along +z
    >>> (rays_from_camera_directions(np.array([[[1.0, 0.0, 0.0]]]), T) + 0.0).tolist()  # + 0.0: no -0.0
    [[[1.0, 0.0, 0.0, 0.0, 1.0, 0.0]]]
    """
    if type(cam_from_world).__module__.startswith("torch"):
        return _torch_rays_from_camera_directions(directions_cam, cam_from_world)
    T = np.asarray(cam_from_world, dtype=np.float64)
    dirs = np.asarray(directions_cam, dtype=np.float64)
    grid = dirs.shape[-3:-1]
    # Row vectors: d_worldᵀ = d_camᵀ R, one BLAS matmul for all patches of all frames.
    d = np.matmul(dirs.reshape(dirs.shape[:-3] + (-1, 3)), np.ascontiguousarray(T[..., :3, :3]))
    o = camera_center(T)[..., None, :]
    m = np.stack([o[..., 1] * d[..., 2] - o[..., 2] * d[..., 1],
                  o[..., 2] * d[..., 0] - o[..., 0] * d[..., 2],
                  o[..., 0] * d[..., 1] - o[..., 1] * d[..., 0]], axis=-1)
    rays = np.concatenate([d, m], axis=-1)
    return rays.reshape(rays.shape[:-2] + grid + (6,))


def _per_camera(K: np.ndarray, cam_from_world: np.ndarray, grid_fn: Any) -> np.ndarray:
    """Rays of every pose, with the direction grid ``grid_fn(K)`` computed once per distinct K."""
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(cam_from_world, dtype=np.float64)
    validate_transform(T, "cam_from_world")
    batch = np.broadcast_shapes(K.shape[:-2], T.shape[:-2])
    Ks = np.broadcast_to(K, batch + (3, 3)).reshape(-1, 3, 3)
    Ts = np.broadcast_to(T, batch + (4, 4)).reshape(-1, 4, 4)
    unique, inverse = np.unique(Ks.reshape(-1, 9), axis=0, return_inverse=True)
    inverse = inverse.ravel()
    out: np.ndarray | None = None
    for j, k in enumerate(unique):
        grid = grid_fn(k.reshape(3, 3))
        if out is None:
            out = np.empty((len(Ts),) + grid.shape[:2] + (6,))
        selected = inverse == j
        out[selected] = rays_from_camera_directions(grid, Ts[selected])
    assert out is not None
    return out.reshape(batch + out.shape[1:])


def plucker_rays(
    K: np.ndarray,
    cam_from_world: np.ndarray,
    height: int,
    width: int,
    distortion: Distortion | None = None,
) -> np.ndarray:
    """Full-resolution Plücker rays of every pixel centre.

    Args:
        K: ``(..., 3, 3)``, broadcasting with the poses.
        cam_from_world: ``(..., 4, 4)``, validated (:func:`validate_transform`).
        height, width: image size in pixels.
        distortion: the lens model, or None for a pinhole.

    Returns:
        ``(..., H, W, 6)`` float64 ``[d, m]``.

    >>> rays = plucker_rays(intrinsics_from_fovy(90, 3, 3), np.eye(4), 3, 3)
    >>> rays.shape, rays[1, 1].tolist()  # a camera at the origin: every moment is zero
    ((3, 3, 6), [0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    """
    return _per_camera(K, cam_from_world, lambda k: pixel_directions(k, height, width, distortion))


#: Side of the square image patches rays are pooled over, unless a store or run says otherwise.
DEFAULT_PATCH_SIZE = 16


def patch_rays(
    K: np.ndarray,
    cam_from_world: np.ndarray,
    height: int,
    width: int,
    patch_size: int,
    distortion: Distortion | None = None,
    dtype: Any = np.float32,
) -> np.ndarray:
    """Patch-pooled Plücker rays, equal to average-pooling :func:`plucker_rays` over ``p x p`` patches.

    The full per-pixel map is never built per frame: the pooled camera-frame directions are computed
    once per distinct K (cached) and each pose rotates them; the moment is ``o × mean(d)``.

    Args:
        K: ``(..., 3, 3)``, broadcasting with the poses.
        cam_from_world: ``(..., 4, 4)``, validated (:func:`validate_transform`).
        height, width: image size, both divisible by ``patch_size``.
        patch_size: ``p``.
        distortion: the lens model, or None for a pinhole.
        dtype: of the result (float32, as stored).

    Returns:
        ``(..., H/p, W/p, 6)``.

    >>> K, T = intrinsics_from_fovy(60, 32, 48), np.stack([np.eye(4)] * 5)
    >>> pooled = patch_rays(K, T, 32, 48, 16)
    >>> pooled.shape, pooled.dtype.name
    ((5, 2, 3, 6), 'float32')
    >>> full = plucker_rays(K, T[0], 32, 48).reshape(2, 16, 3, 16, 6).mean(axis=(1, 3))
    >>> bool(np.allclose(pooled[0], full, atol=1e-6))
    True
    """
    _check_patch(height, width, patch_size)
    rays = _per_camera(
        K, cam_from_world, lambda k: pooled_camera_directions(k, height, width, patch_size, distortion)
    )
    return rays.astype(dtype, copy=False)


def look_at(eye: Any, target: Any, up: Any = (0.0, 0.0, 1.0), roll_rad: float = 0.0) -> np.ndarray:
    """``cam_from_world`` (4, 4) of an OpenCV camera at ``eye`` looking at ``target`` (metres).

    Args:
        eye, target: ``(3,)`` world points, the camera centre and a point on its optical axis.
        up: ``(3,)`` world direction that appears up in the image (image x is perpendicular to it).
        roll_rad: then turns the camera about its optical axis.

    Returns:
        ``(4, 4)`` float64 rigid ``cam_from_world``. Raises :class:`GeometryError` when ``eye`` equals
        ``target`` or the view direction is parallel to ``up`` (the roll is undefined).

    >>> T = look_at([1.0, 0.0, 0.5], [0.0, 0.0, 0.5])
    >>> bool(np.allclose(T @ [0.0, 0.0, 0.5, 1.0], [0.0, 0.0, 1.0, 1.0]))  # the target, 1 m ahead on +z
    True
    >>> bool(np.allclose(T[:3, :3] @ [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]))  # world up is image up (-y)
    True
    """
    eye_ = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye_
    norm = np.linalg.norm(forward)
    if not np.isfinite(norm) or norm < 1e-12:
        raise GeometryError(f"look_at: eye {eye_.tolist()} and target must be distinct finite points")
    z = forward / norm
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise GeometryError("look_at: the view direction is parallel to the up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    x, y = cr * x + sr * y, -sr * x + cr * y
    R = np.column_stack([x, y, z])  # world_from_cam rotation
    return make_transform(R.T, -R.T @ eye_)
