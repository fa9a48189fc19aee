"""Camera perturbation geometry: exact angles and distances, look-at point kept on the optical axis."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from raydata.geometry import CV_FROM_GL, invert_transform, project_points
from raydata.sim import PerturbRanges, Perturbation, SimError, orbit_camera, sample_perturbation
from raydata.sim.perturb import aim_at, azimuth_elevation_distance, look_at_pose

K = np.array([[150.0, 0.0, 63.5], [0.0, 150.0, 63.5], [0.0, 0.0, 1.0]])


def _cv(world_from_cam_gl: np.ndarray) -> np.ndarray:
    return CV_FROM_GL @ invert_transform(world_from_cam_gl)


@settings(max_examples=60, deadline=None)
@given(
    az0=st.floats(-180, 180), el0=st.floats(5, 70), dist=st.floats(0.3, 3.0),
    daz=st.floats(-20, 20), delev=st.floats(-10, 10), scale=st.floats(0.9, 1.1),
    roll=st.floats(-0.3, 0.3),
)
def test_orbit_is_exact_and_keeps_the_look_at_point_centred(az0, el0, dist, daz, delev, scale, roll):
    look_at = np.array([0.1, -0.2, 0.8])
    a, e = np.radians(az0), np.radians(el0)
    pos = look_at + dist * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    base = look_at_pose(pos, look_at)
    # A roll about the optical axis must survive the orbit (the rotation is rigid).
    c, s = np.cos(roll), np.sin(roll)
    base[:3, :3] = base[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    new = orbit_camera(base, look_at, Perturbation(daz, delev, scale))
    az1, el1, d1 = azimuth_elevation_distance(new[:3, 3] - look_at)
    assert ((az1 - az0 - daz + 180) % 360 - 180) == pytest.approx(0, abs=1e-7)
    assert el1 == pytest.approx(el0 + delev, abs=1e-7)
    assert d1 == pytest.approx(dist * scale, rel=1e-9)
    uv, depth = project_points(K, _cv(new), look_at[None])
    np.testing.assert_allclose(uv[0], K[:2, 2], atol=1e-7)
    assert depth[0] == pytest.approx(dist * scale, rel=1e-9)
    # The roll relative to a level camera at the same place is unchanged.
    level_before, level_after = look_at_pose(pos, look_at), look_at_pose(new[:3, 3], look_at)
    np.testing.assert_allclose(level_after[:3, :3].T @ new[:3, :3], level_before[:3, :3].T @ base[:3, :3], atol=1e-7)


def test_aim_at_puts_an_off_axis_point_on_the_axis():
    base = look_at_pose(np.array([1.0, 0.0, 1.5]), np.array([0.0, 0.0, 0.8]))
    target = np.array([0.05, 0.1, 0.85])
    uv, _ = project_points(K, _cv(aim_at(base, target)), target[None])
    np.testing.assert_allclose(uv[0], K[:2, 2], atol=1e-7)


def test_sampling_is_seeded_and_bounded():
    ranges = PerturbRanges()
    draws = [sample_perturbation(np.random.default_rng([3, k]), ranges) for k in range(200)]
    again = [sample_perturbation(np.random.default_rng([3, k]), ranges) for k in range(200)]
    assert draws == again
    az = np.array([d.azimuth_deg for d in draws])
    el = np.array([d.elevation_deg for d in draws])
    sc = np.array([d.distance_scale for d in draws])
    assert np.abs(az).max() <= 20 and np.abs(el).max() <= 10 and np.abs(sc - 1).max() <= 0.1
    assert np.abs(az).max() > 15 and np.abs(el).max() > 7  # the ranges are used, not just their centre


def test_orbit_refuses_to_pass_over_the_pole():
    base = look_at_pose(np.array([0.1, 0.0, 2.0]), np.array([0.0, 0.0, 0.8]))
    with pytest.raises(SimError, match="elevation"):
        orbit_camera(base, np.array([0.0, 0.0, 0.8]), Perturbation(0.0, 10.0, 1.0))


def test_cli_perturbation_defaults_are_the_library_defaults() -> None:
    from raydata.cli.common import PERTURB_DEFAULTS
    from raydata.sim.perturb import PerturbRanges

    ranges = PerturbRanges()
    assert PERTURB_DEFAULTS == {"azimuth": ranges.azimuth_deg, "elevation": ranges.elevation_deg,
                                "distance": ranges.distance_frac}
