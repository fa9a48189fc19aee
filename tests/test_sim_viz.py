"""Pictures: frustum geometry, an equal-scale 3D plot with a legend, and the saved PNGs."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from raydata.geometry import make_transform, project_points  # noqa: E402
from raydata.viz import FRUSTUM_FRACTION, frustum_corners, new_figure, plot_frustums, ray_map_rgb, save_figure  # noqa: E402

K = np.array([[60.0, 0.0, 31.5], [0.0, 55.0, 23.5], [0.0, 0.0, 1.0]])
H, W = 48, 64


def _cam_from_world(yaw: float, position) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    world_from_cam = make_transform(np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]), np.asarray(position, float))
    return np.linalg.inv(world_from_cam)


def test_frustum_corners_project_to_the_image_corners_at_the_depth():
    pose = _cam_from_world(0.4, [0.3, -0.2, 1.1])
    corners = frustum_corners(K, pose, H, W, depth=0.7)
    uv, z = project_points(K, pose, corners)
    np.testing.assert_allclose(uv, [[0, 0], [W - 1, 0], [W - 1, H - 1], [0, H - 1]], atol=1e-9)
    np.testing.assert_allclose(z, 0.7, atol=1e-12)


def test_ray_map_colours_unit_directions():
    rays = np.zeros((2, 2, 6))
    rays[..., 2] = 2.0  # +z, not normalised
    rays[0, 0, :3] = [-1.0, 0.0, 0.0]
    rgb = ray_map_rgb(rays, (8, 8))
    assert rgb.shape == (8, 8, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[0, 0], [0, 127, 127])
    np.testing.assert_array_equal(rgb[7, 7], [127, 127, 255])


def test_frustum_plot_has_one_scale_a_legend_and_a_visible_path(tmp_path):
    cams = {"far": (K, _cam_from_world(0.0, [2.0, 0.0, 1.0]), H, W),
            "hand": (K, _cam_from_world(0.3, [0.2, 0.1, 0.3]), H, W)}
    trail = {"hand": np.stack([_cam_from_world(0.3, [0.2, 0.1, 0.3 + 0.01 * t]) for t in range(20)])}
    fig = new_figure((5, 5))
    ax = fig.add_subplot(projection="3d")
    plot_frustums(ax, cams, trail=trail, styles={"far": {"ls": "--"}}, world_name="robot0_base")
    spans = [np.ptp(lim) for lim in (ax.get_xlim(), ax.get_ylim(), ax.get_zlim())]
    np.testing.assert_allclose(spans, spans[0])  # equal limits ...
    np.testing.assert_allclose(ax.get_box_aspect(), ax.get_box_aspect()[0])  # ... in a cubic box
    assert spans[0] >= 2.0  # the scene (origin to the far camera) fits
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[:2] == ["far", "hand"] and any("hand path (20 frames" in t for t in labels)
    assert any("robot0_base axes" in t for t in labels)
    # The frustums are a sizeable fraction of the scene: the far camera's depth is FRUSTUM_FRACTION of it.
    far_loop = next(line for line in ax.get_lines() if line.get_label() == "far")
    assert far_loop.get_linestyle() == "--"
    _, _, zs = far_loop.get_data_3d()  # this camera looks along world +z from z = 1
    assert np.mean(zs[:4]) - 1.0 == pytest.approx(FRUSTUM_FRACTION * 2.0, rel=1e-6)  # scene extent: 2 m in x
    out = save_figure(fig, tmp_path / "sub" / "f.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
