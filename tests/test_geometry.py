"""Property tests of the camera conventions and ray maps (docs/conventions.md)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from raydata.geometry import (
    CV_FROM_GL,
    Distortion,
    GeometryError,
    camera_center,
    center_crop_box,
    crop_resize_intrinsics,
    interpolate_transforms,
    intrinsics_from_fovy,
    invert_transform,
    make_transform,
    opencv_cam_from_opengl_cam,
    patch_rays,
    pixel_directions,
    plucker_rays,
    project_points,
    rays_from_camera_directions,
    transform_from_xyz_quat,
    validate_intrinsics,
    validate_rotation,
    validate_transform,
    xyz_quat_from_transform,
)

unit = st.floats(-1.0, 1.0, allow_nan=False)


@st.composite
def cameras(draw: st.DrawFn, distorted: bool = False) -> tuple:
    p = 8
    H = p * draw(st.integers(2, 8))
    W = p * draw(st.integers(2, 8))
    # Distorted lenses keep the field of view where OpenCV's polynomial models are invertible.
    f = draw(st.floats(1.2 if distorted else 0.6, 3.0)) * max(H, W)
    skew = 0.0 if distorted else draw(st.floats(-0.5, 0.5))  # OpenCV's distortion models have no skew
    K = np.array([[f * draw(st.floats(0.9, 1.1)), skew, W / 2 + draw(st.floats(-5, 5))],
                  [0.0, f, H / 2 + draw(st.floats(-5, 5))], [0.0, 0.0, 1.0]])
    quat = np.array([draw(unit), draw(unit), draw(unit), draw(st.floats(0.1, 1.0))])
    T = make_transform(Rotation.from_quat(quat / np.linalg.norm(quat)).as_matrix(),
                       [draw(st.floats(-3, 3)) for _ in range(3)])
    distortion = None
    if distorted:
        model = draw(st.sampled_from(["plumb_bob", "rational_polynomial", "equidistant"]))
        small = st.floats(-0.05, 0.05)
        if model == "plumb_bob":
            coeffs = [draw(st.floats(-0.2, 0.1)), draw(small), draw(st.floats(-0.005, 0.005)),
                      draw(st.floats(-0.005, 0.005)), draw(small)]
        elif model == "rational_polynomial":
            coeffs = [draw(st.floats(-0.2, 0.1)), draw(small), 0.001, -0.001, draw(small), draw(small), 0.0, 0.0]
        else:
            coeffs = [draw(st.floats(-0.05, 0.05)), draw(small), draw(small), draw(small)]
        distortion = Distortion(model, tuple(coeffs))
    return K, T, H, W, distortion


def _normalised_from_pixel(uv: np.ndarray, K: np.ndarray, distortion: Distortion | None) -> np.ndarray:
    """Invert OpenCV's forward projection independently (least squares), not via undistortPoints."""
    guess = np.linalg.solve(K, [uv[0], uv[1], 1.0])[:2]
    if distortion is None:
        return guess

    def residual(xy: np.ndarray) -> np.ndarray:
        point = np.array([[xy[0], xy[1], 1.0]])
        uv_hat, _ = project_points(K, np.eye(4), point, distortion)
        return uv_hat[0] - uv

    return least_squares(residual, guess, xtol=1e-15, ftol=1e-15, gtol=1e-15).x


def _check_point_on_ray(camera: tuple, data: st.DataObject) -> None:
    K, T, H, W, distortion = camera
    u = data.draw(st.integers(0, W - 1))
    v = data.draw(st.integers(0, H - 1))
    depth = data.draw(st.floats(0.2, 5.0))
    xy = _normalised_from_pixel(np.array([u, v], float), K, distortion)
    X = (invert_transform(T) @ np.array([*(depth * np.array([xy[0], xy[1], 1.0])), 1.0]))[:3]
    uv, z = project_points(K, T, X[None], distortion)
    assert z[0] > 0
    np.testing.assert_allclose(uv[0], [u, v], atol=1e-6)  # X really projects to integer pixel (u, v)
    ray = plucker_rays(K, T, H, W, distortion)[v, u]
    d, m = ray[:3], ray[3:]
    assert np.linalg.norm(np.cross(X, d) - m) < 1e-5
    assert np.dot(X - camera_center(T), d) > 0  # in front, along the ray's direction


@settings(max_examples=60, deadline=None)
@given(cameras(), st.data())
def test_point_projected_to_pixel_lies_on_its_ray(camera: tuple, data: st.DataObject) -> None:
    _check_point_on_ray(camera, data)


@settings(max_examples=60, deadline=None)
@given(cameras(distorted=True), st.data())
def test_point_lies_on_its_ray_with_distortion(camera: tuple, data: st.DataObject) -> None:
    _check_point_on_ray(camera, data)


@settings(max_examples=40, deadline=None)
@given(cameras(distorted=True), st.sampled_from([None, "keep"]))
def test_patch_rays_equal_average_pooled_full_rays(camera: tuple, keep: str | None) -> None:
    K, T, H, W, distortion = camera
    distortion = distortion if keep else None
    p = 8
    poses = np.stack([T, T @ make_transform(Rotation.from_euler("xyz", [0.3, -0.2, 0.1]).as_matrix(), [0.1, 0, 0.2])])
    full = plucker_rays(K, poses, H, W, distortion)
    assert np.allclose(np.linalg.norm(full[..., :3], axis=-1), 1.0, atol=1e-12)  # unit d before pooling
    pooled = full.reshape(2, H // p, p, W // p, p, 6).mean(axis=(2, 4))
    fast = patch_rays(K, poses, H, W, p, distortion, dtype=np.float64)
    np.testing.assert_allclose(fast, pooled, atol=1e-6, rtol=0)
    assert fast.shape == (2, H // p, W // p, 6)


def test_patch_rays_batch_of_intrinsics_and_poses() -> None:
    K1, K2 = intrinsics_from_fovy(45, 64, 64), intrinsics_from_fovy(60, 64, 64)
    T = np.stack([make_transform(Rotation.random(random_state=i).as_matrix(), [i, 0, 1]) for i in range(4)])
    Ks = np.stack([K1, K2, K1, K2])
    batched = patch_rays(Ks, T, 64, 64, 16, dtype=np.float64)
    for i in range(4):
        np.testing.assert_allclose(batched[i], patch_rays(Ks[i], T[i], 64, 64, 16, dtype=np.float64), atol=1e-12)
    assert not np.allclose(batched[0], batched[1])


def test_patch_size_must_divide_image() -> None:
    with pytest.raises(GeometryError, match="not divisible by patch size 16"):
        patch_rays(intrinsics_from_fovy(45, 100, 100), np.eye(4), 100, 100, 16)


@settings(max_examples=50, deadline=None)
@given(cameras(), st.integers(8, 40), st.integers(8, 40), st.data())
def test_crop_resize_keeps_rays_through_the_same_points(camera: tuple, h: int, w: int, data: st.DataObject) -> None:
    K, T, H, W, _ = camera
    K_new, (x0, y0, cw, ch) = crop_resize_intrinsics(K, (H, W), (h, w))
    u_new = data.draw(st.integers(0, w - 1))
    v_new = data.draw(st.integers(0, h - 1))
    # The source pixel that cv2.resize samples for destination pixel (u', v') after the crop:
    u_src = (u_new + 0.5) * cw / w - 0.5 + x0
    v_src = (v_new + 0.5) * ch / h - 0.5 + y0
    ray_new = plucker_rays(K_new, T, h, w)[v_new, u_new]
    X = camera_center(T) + 2.5 * ray_new[:3]
    uv, _ = project_points(K, T, X[None])
    np.testing.assert_allclose(uv[0], [u_src, v_src], atol=1e-7)


def test_cv2_resize_follows_the_pixel_centre_convention() -> None:
    """A blob's centroid moves exactly as resize_intrinsics moves the principal point."""
    H, W = 96, 128
    v, u = np.mgrid[0:H, 0:W]
    centre = (50.3, 40.7)
    img = np.exp(-((u - centre[0]) ** 2 + (v - centre[1]) ** 2) / (2 * 4.0**2))
    small = cv2.resize(img, (32, 24), interpolation=cv2.INTER_AREA)
    vs, us = np.mgrid[0:24, 0:32]
    got = np.array([(small * us).sum(), (small * vs).sum()]) / small.sum()
    K = np.array([[100.0, 0, centre[0]], [0, 100.0, centre[1]], [0, 0, 1]])
    K_small, _ = crop_resize_intrinsics(K, (H, W), (24, 32))
    np.testing.assert_allclose(got, K_small[:2, 2], atol=0.02)


def test_center_crop_box() -> None:
    assert center_crop_box((480, 640), (256, 256)) == (80, 0, 480, 480)
    assert center_crop_box((640, 480), (256, 256)) == (0, 80, 480, 480)
    assert center_crop_box((480, 640), (240, 320)) == (0, 0, 640, 480)


def test_mujoco_fovy_intrinsics_half_pixel() -> None:
    K = intrinsics_from_fovy(90.0, 128, 256)
    np.testing.assert_allclose(K[0, 0], 64.0)
    np.testing.assert_allclose(K[:2, 2], [127.5, 63.5])


def test_opengl_to_opencv_axes() -> None:
    # An OpenGL camera at the origin looks along -z with y up; the point 1 m in front is z_gl = -1.
    cam_gl_from_world = np.eye(4)
    cam_from_world = opencv_cam_from_opengl_cam(cam_gl_from_world)
    p = cam_from_world @ np.array([0.0, 0.5, -1.0, 1.0])  # in front and above
    np.testing.assert_allclose(p[:3], [0.0, -0.5, 1.0])  # z forward, y down
    # R_cv = R_gl diag(1, -1, -1) for world_from_cam rotations (DESIGN.md)
    R_gl = Rotation.random(random_state=3).as_matrix()
    world_from_cam_cv = invert_transform(opencv_cam_from_opengl_cam(invert_transform(make_transform(R_gl, [1, 2, 3]))))
    np.testing.assert_allclose(world_from_cam_cv[:3, :3], R_gl @ np.diag([1, -1, -1]), atol=1e-12)
    np.testing.assert_allclose(CV_FROM_GL @ CV_FROM_GL, np.eye(4))


def test_validation_rejects_bad_rotations_and_intrinsics() -> None:
    R = np.eye(3)
    validate_rotation(R)
    with pytest.raises(GeometryError, match="not orthonormal"):
        validate_rotation(R * 1.01)
    with pytest.raises(GeometryError, match="reflection"):
        validate_rotation(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(GeometryError, match="NaN"):
        validate_transform(np.full((4, 4), np.nan), "pose")
    batch = np.stack([np.eye(4)] * 3)
    batch[2, 0, 1] = 0.3
    with pytest.raises(GeometryError, match=r"at index \(2,\)"):
        validate_transform(batch, "pose")
    with pytest.raises(GeometryError, match="focal lengths must be positive"):
        validate_intrinsics(np.diag([-1.0, 1.0, 1.0]))
    with pytest.raises(GeometryError, match="last row"):
        validate_transform(np.ones((4, 4)))


def test_distortion_models_and_aliases() -> None:
    assert Distortion("radtan", (0.1, 0, 0, 0)).model == "plumb_bob"
    assert Distortion("plumb_bob", (0.1,) + (0,) * 7).model == "rational_polynomial"
    assert Distortion("fisheye", (0.1, 0, 0, 0)).model == "equidistant"
    assert Distortion.parse("plumb_bob", [0, 0, 0, 0, 0]) is None
    assert Distortion.parse("", []) is None
    with pytest.raises(GeometryError, match="takes 4 coefficients, got 5"):
        Distortion("equidistant", (0.1, 0, 0, 0, 0))
    with pytest.raises(GeometryError, match="unknown distortion model"):
        Distortion("division", (0.1,))


def test_xyz_quat_round_trip_and_interpolation() -> None:
    T = make_transform(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [1.0, 2.0, 3.0])
    xyz, q = xyz_quat_from_transform(T)
    np.testing.assert_allclose(transform_from_xyz_quat(xyz, q), T, atol=1e-12)
    T0 = np.eye(4)
    mid = interpolate_transforms(np.array([0.0, 1.0]), np.stack([T0, T]), np.array([0.5, 2.0]))
    np.testing.assert_allclose(Rotation.from_matrix(mid[0, :3, :3]).as_euler("xyz", degrees=True), [0, 0, 45],
                               atol=1e-9)
    np.testing.assert_allclose(mid[0, :3, 3], [0.5, 1.0, 1.5])
    np.testing.assert_allclose(mid[1], T)  # clamped past the end
    with pytest.raises(GeometryError, match="non-zero"):
        transform_from_xyz_quat([0, 0, 0], [0, 0, 0, 0])


def test_torch_rays_match_numpy() -> None:
    torch = pytest.importorskip("torch")
    K = intrinsics_from_fovy(50, 64, 64)
    T = np.stack([make_transform(Rotation.random(random_state=i).as_matrix(), [0.2 * i, -0.1, 1.0]) for i in range(3)])
    dirs = pixel_directions(K, 64, 64).reshape(8, 8, 8, 8, 3).mean(axis=(1, 3))
    expected = rays_from_camera_directions(dirs, T)
    got = rays_from_camera_directions(torch.from_numpy(dirs), torch.from_numpy(T))
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-12)
    np.testing.assert_allclose(expected, patch_rays(K, T, 64, 64, 8, dtype=np.float64), atol=1e-12)


def test_geometry_doctests_run_and_every_public_function_has_one() -> None:
    """The docstring examples of raydata.geometry run here (pytest collects no module's doctests)."""
    import doctest
    import inspect

    import raydata.geometry as geometry

    result = doctest.testmod(geometry, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0 and result.attempted > 0
    for name in geometry.__all__:
        obj = getattr(geometry, name)
        if inspect.isfunction(obj):
            assert ">>>" in (obj.__doc__ or "") and "Args:" in (obj.__doc__ or ""), f"{name}: no Args/doctest"
