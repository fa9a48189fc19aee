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

from raydata.errors import RaydataError

__all__ = [
    "CV_FROM_GL",
    "Distortion",
    "GeometryError",
    "camera_center",
    "center_crop_box",
    "crop_intrinsics",
    "crop_resize_intrinsics",
    "interpolate_transforms",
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
    "transform_from_xyz_quat",
    "undistort_pixels",
    "validate_intrinsics",
    "validate_rotation",
    "validate_transform",
    "xyz_quat_from_transform",
]


class GeometryError(RaydataError, ValueError):
    """A camera or transform that violates the conventions (bad rotation, bad K, bad shape)."""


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


def _first_bad(mask: np.ndarray) -> str:
    idx = np.argwhere(mask)
    return "" if idx.size == 0 or idx.shape[1] == 0 else f" at index {tuple(int(i) for i in idx[0])}"


def _finite_matrices(value: np.ndarray, size: int, what: str) -> np.ndarray:
    """``value`` as float64 ``(..., size, size)``, or :class:`GeometryError` on another shape or NaN/inf."""
    M = np.asarray(value, dtype=np.float64)
    if M.shape[-2:] != (size, size):
        raise GeometryError(f"{what}: expected (..., {size}, {size}), got shape {M.shape}")
    finite = np.isfinite(M).all(axis=(-2, -1))
    if not finite.all():
        raise GeometryError(f"{what}: contains NaN or inf{_first_bad(~finite)}")
    return M


def validate_rotation(rotation: np.ndarray, what: str = "rotation", atol: float = 1e-5) -> None:
    """Raise :class:`GeometryError` unless every ``(..., 3, 3)`` matrix is orthonormal with det +1."""
    R = _finite_matrices(rotation, 3, what)
    err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(axis=(-2, -1))
    if (err > atol).any():
        raise GeometryError(
            f"{what}: not orthonormal (max |R Rᵀ - I| = {err.max():.3g} > {atol:g}){_first_bad(err > atol)}"
        )
    det = np.linalg.det(R)
    if (det < 0).any():
        raise GeometryError(f"{what}: det = {det.min():.3g}, a reflection, not a rotation{_first_bad(det < 0)}")


def validate_transform(transform: np.ndarray, what: str = "transform", atol: float = 1e-5) -> None:
    """Raise :class:`GeometryError` unless ``(..., 4, 4)`` is a finite rigid transform."""
    T = _finite_matrices(transform, 4, what)
    bottom = np.abs(T[..., 3, :] - [0, 0, 0, 1]).max(axis=-1)
    if (bottom > atol).any():
        raise GeometryError(f"{what}: last row must be [0, 0, 0, 1]{_first_bad(bottom > atol)}")
    validate_rotation(T[..., :3, :3], what=f"{what} rotation", atol=atol)


def validate_intrinsics(K: np.ndarray, what: str = "intrinsics") -> None:
    """Raise :class:`GeometryError` unless ``(..., 3, 3)`` is an upper-triangular K with f > 0."""
    K = _finite_matrices(K, 3, what)
    bad_f = (K[..., 0, 0] <= 0) | (K[..., 1, 1] <= 0)
    if bad_f.any():
        raise GeometryError(f"{what}: focal lengths must be positive{_first_bad(bad_f)}")
    bad_rows = (np.abs(K[..., 2, :] - [0, 0, 1]).max(axis=-1) > 1e-9) | (np.abs(K[..., 1, 0]) > 1e-9)
    if bad_rows.any():
        raise GeometryError(f"{what}: must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]{_first_bad(bad_rows)}")


# ---------------------------------------------------------------------------------------------------
# Rigid transforms
# ---------------------------------------------------------------------------------------------------

#: ``cam_cv_from_cam_gl``: OpenGL/MuJoCo cameras look along -z with y up; OpenCV along +z with y down.
CV_FROM_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """``a_from_b`` from its rotation ``(..., 3, 3)`` and translation ``(..., 3)`` (metres)."""
    R = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(a_from_b: np.ndarray) -> np.ndarray:
    """``b_from_a`` of a rigid ``a_from_b`` (exact: Rᵀ and -Rᵀt, no general matrix inverse)."""
    T = np.asarray(a_from_b, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    """The camera centre in the world, ``o = -Rᵀt``, shape ``(..., 3)``."""
    T = np.asarray(cam_from_world, dtype=np.float64)
    return -np.einsum("...ji,...j->...i", T[..., :3, :3], T[..., :3, 3])


def opencv_cam_from_opengl_cam(cam_gl_from_world: np.ndarray) -> np.ndarray:
    """``cam_from_world`` in OpenCV axes from one in OpenGL axes (the map is its own inverse)."""
    return CV_FROM_GL @ np.asarray(cam_gl_from_world, dtype=np.float64)


def transform_from_xyz_quat(xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """``a_from_b`` from translation and a unit quaternion in ROS order ``(x, y, z, w)``."""
    quat = np.asarray(quat_xyzw, dtype=np.float64)
    norm = np.linalg.norm(quat, axis=-1, keepdims=True)
    if not np.all(np.isfinite(quat)) or np.any(norm < 1e-9):
        raise GeometryError(f"quaternion must be finite and non-zero, got {quat.tolist()}")
    R = Rotation.from_quat((quat / norm).reshape(-1, 4)).as_matrix().reshape(quat.shape[:-1] + (3, 3))
    return make_transform(R, xyz)


def xyz_quat_from_transform(a_from_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`transform_from_xyz_quat`: ``(xyz, quat_xyzw)``."""
    T = np.asarray(a_from_b, dtype=np.float64)
    quat = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(T.shape[:-2] + (4,))
    return T[..., :3, 3].copy(), quat


def interpolate_transforms(times: np.ndarray, transforms: np.ndarray, query_times: np.ndarray) -> np.ndarray:
    """Rigid transforms at ``query_times``: linear in translation, slerp in rotation.

    ``times`` must be strictly increasing; queries outside ``[times[0], times[-1]]`` are clamped
    (a static transform published once is valid for the whole recording).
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
    """
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0 - 0.5], [0.0, f, height / 2.0 - 0.5], [0.0, 0.0, 1.0]])


def crop_intrinsics(K: np.ndarray, x0: float, y0: float) -> np.ndarray:
    """K after cropping the image at column ``x0``, row ``y0`` (``cx -= x0``, ``cy -= y0``)."""
    K = np.array(K, dtype=np.float64)
    K[..., 0, 2] -= x0
    K[..., 1, 2] -= y0
    return K


def resize_intrinsics(K: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """K after resizing an image from ``src_hw`` to ``dst_hw`` (``f *= s``, ``c = (c + 0.5) s - 0.5``).

    This matches ``cv2.resize``, which maps destination pixel centres to ``(x + 0.5) / s - 0.5``.
    """
    K = np.array(K, dtype=np.float64)
    sy, sx = dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1]
    K[..., 0, :] *= sx  # fx, skew, cx
    K[..., 1, 1:] *= sy  # fy, cy
    K[..., 0, 2] += 0.5 * sx - 0.5
    K[..., 1, 2] += 0.5 * sy - 0.5
    return K


def center_crop_box(src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> tuple[int, int, int, int]:
    """The largest centred ``(x0, y0, width, height)`` crop of ``src_hw`` with the aspect of ``dst_hw``."""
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
    """K after the usual centre crop to ``dst_hw``'s aspect then resize to ``dst_hw``; and the crop box."""
    box = center_crop_box(src_hw, dst_hw)
    x0, y0, w, h = box
    return resize_intrinsics(crop_intrinsics(K, x0, y0), (h, w), dst_hw), box


# ---------------------------------------------------------------------------------------------------
# Projection and unprojection
# ---------------------------------------------------------------------------------------------------

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)


def undistort_pixels(pixels: np.ndarray, K: np.ndarray, distortion: Distortion | None) -> np.ndarray:
    """Normalised image coordinates ``(x, y)`` (z = 1) of pixels ``(..., 2)`` of one camera."""
    pts = np.asarray(pixels, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    flat = pts.reshape(-1, 1, 2)
    if distortion is None:
        xy = (flat[:, 0, :] - K[:2, 2]) @ np.linalg.inv(K[:2, :2]).T
        return xy.reshape(pts.shape)
    if abs(K[0, 1]) > 1e-12:
        # OpenCV's distortion models ignore skew; silently dropping it would bend every ray.
        raise GeometryError("intrinsics with skew are not supported together with lens distortion")
    if distortion.model == "equidistant":
        xy = cv2.fisheye.undistortPoints(flat, K, distortion.array, criteria=_UNDISTORT_CRITERIA)
    elif hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
        xy = cv2.undistortPointsIter(flat, K, distortion.array, None, None, _UNDISTORT_CRITERIA)
    else:  # OpenCV 5 folded the iterative variant into undistortPoints
        xy = cv2.undistortPoints(flat, K, distortion.array, criteria=_UNDISTORT_CRITERIA)
    return xy.reshape(pts.shape)


def project_points(
    K: np.ndarray, cam_from_world: np.ndarray, points_world: np.ndarray, distortion: Distortion | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(N, 2)`` and depths ``(N,)`` of world points ``(N, 3)`` in one camera."""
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
    """Unit camera-frame viewing directions of every pixel centre, ``(H, W, 3)`` float64."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    xy = undistort_pixels(np.stack([u, v], axis=-1), K, distortion)
    d = np.concatenate([xy, np.ones((height, width, 1))], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


@functools.lru_cache(maxsize=64)
def _pooled_directions_cached(
    K_bytes: bytes, height: int, width: int, patch_size: int, distortion: Distortion | None
) -> np.ndarray:
    K = np.frombuffer(K_bytes, dtype=np.float64).reshape(3, 3)
    d = pixel_directions(K, height, width, distortion)
    p = patch_size
    pooled = d.reshape(height // p, p, width // p, p, 3).mean(axis=(1, 3))
    pooled.setflags(write=False)
    return pooled


def pooled_camera_directions(
    K: np.ndarray, height: int, width: int, patch_size: int, distortion: Distortion | None = None
) -> np.ndarray:
    """Mean of the unit camera-frame directions over each ``p x p`` patch, ``(H/p, W/p, 3)``.

    Not renormalised (the paper pools raw ``[d, m]``). Cached per intrinsics: for a fixed K this grid
    is a constant that each frame's pose only rotates.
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


def rays_from_camera_directions(directions_cam: Any, cam_from_world: Any) -> Any:
    """Plücker rays ``[d, m]`` (..., 6) from camera-frame directions (..., 3) and ``cam_from_world``.

    ``directions_cam`` is a grid ``(h, w, 3)``, or batched ``(N, h, w, 3)`` matching the pose batch
    ``(N, 4, 4)``; the result is ``(N, h, w, 6)``. Because ``d_world = Rᵀ d_cam`` is linear and the
    camera centre ``o`` is the same for every pixel, rotating the mean of ``d_cam`` and crossing with
    ``o`` gives exactly the mean of the per-pixel rays. Works for numpy arrays and torch tensors.
    """
    is_torch = type(cam_from_world).__module__.startswith("torch")
    if is_torch:
        import torch

        R = cam_from_world[..., :3, :3]
        t = cam_from_world[..., :3, 3]
        origin = -torch.einsum("...ji,...j->...i", R, t)
        d = torch.einsum("...ji,...hwj->...hwi", R, directions_cam.to(R.dtype))
        o = origin[..., None, None, :].expand_as(d)
        return torch.cat([d, torch.cross(o, d, dim=-1)], dim=-1)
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
    """Full-resolution Plücker rays ``(..., H, W, 6)`` float64 of every pixel centre."""
    return _per_camera(K, cam_from_world, lambda k: pixel_directions(k, height, width, distortion))


def patch_rays(
    K: np.ndarray,
    cam_from_world: np.ndarray,
    height: int,
    width: int,
    patch_size: int,
    distortion: Distortion | None = None,
    dtype: Any = np.float32,
) -> np.ndarray:
    """Patch-pooled Plücker rays ``(..., H/p, W/p, 6)``, equal to average-pooling :func:`plucker_rays`.

    The full per-pixel map is never built per frame: the pooled camera-frame directions are computed
    once per distinct K (cached) and each pose rotates them; the moment is ``o × mean(d)``.
    """
    _check_patch(height, width, patch_size)
    rays = _per_camera(
        K, cam_from_world, lambda k: pooled_camera_directions(k, height, width, patch_size, distortion)
    )
    return rays.astype(dtype, copy=False)
