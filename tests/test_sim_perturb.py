"""Camera perturbation geometry: exact angles and distances, look-at point kept on the optical axis."""

from __future__ import annotations

import click
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from raydata.geometry import CV_FROM_GL, invert_transform, project_points
from raydata.sim import Perturbation, PerturbRanges, SimError, orbit_camera, sample_perturbation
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
    from click.testing import CliRunner

    from raydata.cli.common import perturb_range_options, perturb_ranges

    @click.command()
    @perturb_range_options
    def show(azimuth: float, elevation: float, distance: float) -> None:
        assert perturb_ranges(azimuth, elevation, distance) == PerturbRanges()

    result = CliRunner().invoke(show, [])
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize("args", [["--azimuth", "-1"], ["--elevation", "95"], ["--distance", "1.5"],
                                  ["--azimuth", "inf"]])
def test_cli_perturbation_ranges_out_of_bounds_are_usage_errors(args: list[str]) -> None:
    from click.testing import CliRunner

    from raydata.cli.common import perturb_range_options

    @click.command()
    @perturb_range_options
    def show(azimuth: float, elevation: float, distance: float) -> None:
        pass

    result = CliRunner().invoke(show, args)
    assert result.exit_code == 2 and "Traceback" not in result.output


@pytest.mark.parametrize("bad", [{"azimuth_deg": float("nan")}, {"elevation_deg": -1.0}, {"distance_frac": 1.0}])
def test_perturb_ranges_reject_values_outside_their_domain(bad: dict[str, float]) -> None:
    with pytest.raises(SimError, match="half-range"):
        PerturbRanges(**bad)


def test_perturbation_settings_import_without_mujoco() -> None:
    import subprocess
    import sys

    # The CLI and ConvertOptions name these; a core install (no MuJoCo) must still import them.
    code = ("import sys; import converters.base, raydata.cli.common, raydata.sim.options; "
            "assert 'mujoco' not in sys.modules, 'mujoco imported'")
    subprocess.run([sys.executable, "-c", code], check=True)



@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-2, 2), min_size=3, max_size=3), st.lists(st.floats(-2, 2), min_size=3, max_size=3),
       st.floats(-3.1, 3.1))
def test_look_at_centres_the_target_and_keeps_world_up_up(eye, target, roll):
    """The one look-at (geometry.look_at) behind calibration views, synthetic stores and added sim cameras."""
    from hypothesis import assume

    from raydata.geometry import look_at

    eye, target = np.array(eye), np.array(target)
    offset = target - eye
    assume(np.linalg.norm(offset[:2]) > 1e-2 * max(1.0, np.linalg.norm(offset)))
    T = look_at(eye, target, roll_rad=roll)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(project_points(K, T, target[None])[0][0], K[:2, 2], atol=1e-6)
    ux, uy, _ = T[:3, :3] @ [0.0, 0.0, 1.0]  # world up in camera axes: image up (-y) turned by the roll
    assert np.arctan2(-ux, -uy) == pytest.approx(roll, abs=1e-6)
    # The MuJoCo-axes pose of an added simulator camera is the same camera.
    np.testing.assert_allclose(_cv(look_at_pose(eye, target)), look_at(eye, target), atol=1e-9)


@pytest.mark.parametrize("eye, target", [([0, 0, 1], [0, 0, 1]), ([0, 0, 2], [0, 0, 0]), ([0, 0, 0], [np.nan, 0, 0])])
def test_look_at_refuses_degenerate_views(eye, target):
    from raydata.geometry import GeometryError, look_at

    with pytest.raises(GeometryError, match="look_at"):
        look_at(eye, target)
    with pytest.raises(SimError):
        look_at_pose(np.array(eye, float), np.array(target, float))
