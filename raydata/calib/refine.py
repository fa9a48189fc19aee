"""Joint refinement by pycolmap bundle adjustment (Ceres), shared by every calibration mode.

All three modes are one problem: a camera rigidly mounted on a *rig* whose pose in a *world* is
known (or is the unknown), looking at target points fixed in that world::

    pixel = project(K, dist, cam_from_rig @ rig_from_world[i] @ X_world)

* static camera, tags with known poses: one frame, ``cam_from_rig = I``, ``rig_from_world`` is the
  unknown ``cam_from_world``, the tag corners are constant.
* eye-in-hand: rig = end effector, world = robot base, ``rig_from_world[i] = ee_from_base`` from the
  robot (constant), the unknown ``cam_from_ee`` is pycolmap's ``sensor_from_rig``; the fixed target's
  corners in the base frame are refined too.
* eye-to-hand: the roles swap: rig = robot base, world = the end-effector frame (in which the tag
  on the gripper is fixed), ``rig_from_world[i] = base_from_ee``; the unknown is ``cam_from_base``.

pycolmap (COLMAP) puts pixel centres at half-integers; observations and the principal point are
shifted by +0.5 on the way in and back on the way out.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from raydata.calib.errors import CalibrationError
from raydata.calib.pnp import rms_px
from raydata.calib.result import FrameObservation
from raydata.geometry import Distortion, invert_transform, make_transform, project_points
from raydata.optional import require_package

if TYPE_CHECKING:
    import pycolmap

__all__ = ["BundleAdjustOptions", "Observations", "RefineResult", "bundle_adjust", "reproject", "stack_observations"]


@dataclass
class Observations:
    """Pixels ``uv (M, 2)`` of target points ``point_index (M,)`` seen in frame ``frame_index (M,)``."""

    uv: np.ndarray
    point_index: np.ndarray
    frame_index: np.ndarray

    def __post_init__(self) -> None:
        self.uv = np.asarray(self.uv, dtype=np.float64).reshape(-1, 2)
        self.point_index = np.asarray(self.point_index, dtype=np.int64).ravel()
        self.frame_index = np.asarray(self.frame_index, dtype=np.int64).ravel()


def stack_observations(frames: list[FrameObservation]) -> tuple[Observations, np.ndarray]:
    """The frames' observations as one :class:`Observations` indexed by distinct point id, and the
    points ``(P, 3)`` (each frame's ``object_points``, in the frame the mode solves in)."""
    ids = np.concatenate([o.ids for o in frames])
    uniq, index = np.unique(ids, return_inverse=True)
    points = np.zeros((len(uniq), 3))
    for o in frames:
        points[np.searchsorted(uniq, o.ids)] = o.object_points
    frame_index = np.concatenate([np.full(len(o.ids), i) for i, o in enumerate(frames)])
    return Observations(np.concatenate([o.image_points for o in frames]), index, frame_index), points


@dataclass(frozen=True)
class BundleAdjustOptions:
    """What :func:`bundle_adjust` refines besides ``cam_from_rig``: the target points, the focal
    lengths and principal point; ``loss_scale_px`` sets a Cauchy robust loss (``None``: plain least squares)."""

    refine_points: bool
    refine_intrinsics: bool = False
    loss_scale_px: float | None = 1.0


@dataclass
class RefineResult:
    """Refined unknowns and the rms reprojection error (pixels) before and after."""

    K: np.ndarray
    distortion: Distortion | None
    cam_from_rig: np.ndarray
    points_world: np.ndarray  # (P, 3)
    rms_before_px: float
    rms_after_px: float
    reprojected_px: np.ndarray  # (M, 2) every observation's point projected after refinement, in the input order
    backend: str = "pycolmap"


def reproject(
    K: np.ndarray, distortion: Distortion | None, cam_from_rig: np.ndarray, rig_from_world: np.ndarray,
    points_world: np.ndarray, obs: Observations,
) -> np.ndarray:
    """Pixels ``(M, 2)`` where the model puts each observation's point (compare with ``obs.uv``)."""
    uv = np.empty_like(obs.uv)
    for f in np.unique(obs.frame_index):
        sel = obs.frame_index == f
        uv[sel] = project_points(K, cam_from_rig @ rig_from_world[f], points_world[obs.point_index[sel]], distortion)[0]
    return uv


def _pycolmap() -> ModuleType:
    # Only bundle adjustment needs COLMAP: board intrinsics and every file format work without the extra.
    return require_package("pycolmap", "calib", "bundle adjustment (raydata calibrate --apriltag, hand-eye)")


def _colmap_camera(K: np.ndarray, distortion: Distortion | None, width: int, height: int) -> pycolmap.Camera:
    pycolmap = _pycolmap()
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
    if distortion is None:
        model, extra = "PINHOLE", []
    elif distortion.model == "equidistant":
        model, extra = "OPENCV_FISHEYE", list(distortion.coeffs)
    elif distortion.model == "plumb_bob" and len(distortion.coeffs) == 4:
        model, extra = "OPENCV", list(distortion.coeffs)
    else:  # k1 k2 p1 p2 k3 [k4 k5 k6]: FULL_OPENCV is OpenCV's rational model
        model, extra = "FULL_OPENCV", (list(distortion.coeffs) + [0.0] * 8)[:8]
    return pycolmap.Camera(camera_id=1, model=model, width=int(width), height=int(height),
                           params=[fx, fy, cx, cy, *extra])


def _from_colmap_camera(camera: pycolmap.Camera, distortion: Distortion | None) -> tuple[np.ndarray, Distortion | None]:
    p = np.asarray(camera.params, dtype=np.float64)
    K = np.array([[p[0], 0.0, p[2] - 0.5], [0.0, p[1], p[3] - 0.5], [0.0, 0.0, 1.0]])
    if distortion is None:
        return K, None
    n = len(distortion.coeffs)
    return K, Distortion(distortion.model, tuple(p[4:4 + n]))


def _rigid(T: np.ndarray) -> pycolmap.Rigid3d:
    return _pycolmap().Rigid3d(np.asarray(T, dtype=np.float64)[:3, :4])


def _matrix(r: pycolmap.Rigid3d) -> np.ndarray:
    m = np.asarray(r.matrix(), dtype=np.float64)
    return make_transform(m[:3, :3], m[:3, 3])


def _colmap_options(options: BundleAdjustOptions) -> Any:
    """pycolmap's BundleAdjustmentOptions for ``options`` (a tight, single-threaded, deterministic solve)."""
    pycolmap = _pycolmap()
    out = pycolmap.BundleAdjustmentOptions()
    out.refine_focal_length = options.refine_intrinsics
    out.refine_principal_point = options.refine_intrinsics
    out.refine_extra_params = False
    out.refine_rig_from_world = True  # frames are held constant in the config
    out.refine_sensor_from_rig = True
    out.refine_points3D = options.refine_points
    out.print_summary = False
    if options.loss_scale_px is not None:
        out.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
        out.ceres.loss_function_scale = float(options.loss_scale_px)
    solver = out.ceres.solver_options
    solver.max_num_iterations = 200
    solver.function_tolerance = solver.parameter_tolerance = 1e-12
    solver.gradient_tolerance = 1e-12
    solver.num_threads = 1
    return out


def bundle_adjust(
    K: np.ndarray,
    distortion: Distortion | None,
    image_size: tuple[int, int],
    obs: Observations,
    points_world: np.ndarray,
    rig_from_world: np.ndarray,
    cam_from_rig: np.ndarray,
    options: BundleAdjustOptions,
) -> RefineResult:
    """Refine ``cam_from_rig`` (and optionally the points and K) by pycolmap bundle adjustment.

    ``rig_from_world (F, 4, 4)`` are the known, constant rig poses of the ``F`` frames (identity for
    a static camera, whose ``cam_from_rig`` is then its ``cam_from_world``). ``image_size`` is
    ``(height, width)``. ``options`` say what else is refined, and the robust loss.
    """
    refine_points, refine_intrinsics = options.refine_points, options.refine_intrinsics
    pycolmap = _pycolmap()
    height, width = image_size
    points_world = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    rig_from_world = np.asarray(rig_from_world, dtype=np.float64).reshape(-1, 4, 4)
    cam_from_rig = np.asarray(cam_from_rig, dtype=np.float64)
    before = rms_px(reproject(K, distortion, cam_from_rig, rig_from_world, points_world, obs), obs.uv)
    n_frames = len(rig_from_world)
    # COLMAP needs every point observed at least twice. A free point seen once can always absorb its
    # residual, so those observations carry no information and are left out; with constant points
    # every frame is entered twice instead, which doubles the cost and leaves its minimiser unchanged.
    all_obs = obs
    if refine_points:
        seen = np.bincount(obs.point_index, minlength=len(points_world))
        keep = seen[obs.point_index] >= 2
        obs = Observations(obs.uv[keep], obs.point_index[keep], obs.frame_index[keep])
    repeat = 1 if refine_points else 2
    frame_of = np.tile(np.arange(n_frames), repeat)

    rec = pycolmap.Reconstruction()
    camera = _colmap_camera(np.asarray(K, dtype=np.float64), distortion, width, height)
    # COLMAP never refines the reference sensor's pose in its rig, and freezes every sensor_from_rig
    # of a rig whose reference sensor has no residuals. So the reference sensor is a placeholder
    # camera at the rig origin that sees one constant anchor point per frame exactly (a zero,
    # constant residual), and our camera is a non-reference sensor whose sensor_from_rig is refined.
    ref = pycolmap.Camera(camera_id=2, model="PINHOLE", width=int(width), height=int(height),
                          params=[1.0, 1.0, 0.5 * width, 0.5 * height])
    rec.add_camera(camera)
    rec.add_camera(ref)
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(ref.sensor_id)
    rig.add_sensor(camera.sensor_id, _rigid(cam_from_rig))
    rec.add_rig(rig)
    config = pycolmap.BundleAdjustmentConfig()
    anchor_uv = np.array([[0.5 * width, 0.5 * height]] * 2)  # where the ref camera sees (0, 0, 1)
    for k, f in enumerate(frame_of):
        sel = np.flatnonzero(obs.frame_index == f)
        frame = pycolmap.Frame(frame_id=k + 1, rig_id=1)
        images = [
            pycolmap.Image(name=f"frame{k}", keypoints=obs.uv[sel] + 0.5, camera_id=1, image_id=2 * k + 1),
            pycolmap.Image(name=f"ref{k}", keypoints=anchor_uv, camera_id=2, image_id=2 * k + 2),
        ]
        for image in images:
            image.frame_id = k + 1
            frame.add_data_id(image.data_id)
        frame.rig_from_world = _rigid(rig_from_world[f])
        rec.add_frame(frame)
        for image in images:
            rec.add_image(image)
            config.add_image(image.image_id)
        rec.register_frame(k + 1)
        config.set_constant_rig_from_world_pose(k + 1)
        anchor = invert_transform(rig_from_world[f]) @ np.array([0.0, 0.0, 1.0, 1.0])
        track = pycolmap.Track()
        track.add_element(2 * k + 2, 0)
        track.add_element(2 * k + 2, 1)
        config.add_constant_point(rec.add_point3D(anchor[:3], track))
    tracks: dict[int, Any] = {}  # pycolmap.Track values (pycolmap's stubs do not export the name)
    for k, f in enumerate(frame_of):
        sel = np.flatnonzero(obs.frame_index == f)
        for j, m in enumerate(sel):
            tracks.setdefault(int(obs.point_index[m]), pycolmap.Track()).add_element(2 * k + 1, j)
    point_ids = {p: rec.add_point3D(points_world[p], track) for p, track in tracks.items()}
    for pid in point_ids.values():
        (config.add_variable_point if refine_points else config.add_constant_point)(pid)
    if not refine_intrinsics:
        config.set_constant_cam_intrinsics(1)
    config.set_constant_cam_intrinsics(2)

    summary = pycolmap.create_default_bundle_adjuster(_colmap_options(options), config, rec).solve()
    if not summary.is_solution_usable():
        raise CalibrationError(f"bundle adjustment failed: {summary.brief_report()}")

    K_out, dist_out = _from_colmap_camera(rec.camera(1), distortion)
    cam_from_rig_out = _matrix(rec.rig(1).sensor_from_rig(camera.sensor_id))
    pts_out = points_world.copy()
    for p, pid in point_ids.items():
        pts_out[p] = rec.point3D(pid).xyz
    after = reproject(K_out, dist_out, cam_from_rig_out, rig_from_world, pts_out, all_obs)
    return RefineResult(K_out, dist_out, cam_from_rig_out, pts_out, before, rms_px(after, all_obs.uv), after)
