"""The TF buffer: static and dynamic transforms of one edge, in either order."""

from __future__ import annotations

import numpy as np
import pytest

from raydata.geometry import transform_from_xyz_quat
from raydata.tf_tree import TFBuffer


def _moving(t_s: float) -> np.ndarray:
    return transform_from_xyz_quat(np.array([t_s, 0.0, 0.5]), np.array([0.0, 0.0, np.sin(t_s / 2), np.cos(t_s / 2)]))


@pytest.mark.parametrize("static_first", [True, False])
def test_static_message_on_a_dynamic_edge_keeps_the_samples(static_first: bool) -> None:
    """/tf_static and /tf both publishing base->ee: the recorded motion wins whatever the order (a
    static message used to replace the samples, or add a sample at t=0 that the lookups interpolated from)."""
    times = np.arange(10) * 100_000_000 + 1_000_000_000
    tf = TFBuffer()
    if static_first:
        tf.add("base", "ee", 0, np.eye(4), static=True)
    for t in times:
        tf.add("base", "ee", int(t), _moving(t / 1e9))
    if not static_first:
        tf.add("base", "ee", 0, np.eye(4), static=True)
    query = times[:-1] + 50_000_000
    ee_from_base, ok = tf.lookup("ee", "base", query)
    assert ok.all()
    expected = np.linalg.inv(np.stack([_moving(t / 1e9) for t in query]))
    np.testing.assert_allclose(ee_from_base, expected, atol=1e-6)  # slerp of a z rotation is exact
    assert tf.tree()["ee"]["kind"] == "dynamic"
    before = tf.lookup("ee", "base", np.array([times[0] - 10_000_000]))[1]
    assert not before.any()  # outside the samples: not covered, as for any dynamic edge


def test_static_edge_holds_for_all_time() -> None:
    tf = TFBuffer()
    T = _moving(0.3)
    tf.add("base", "cam", 5, T, static=True)
    pose, ok = tf.lookup("base", "cam", np.array([0, 10**18]))
    assert ok.all()
    np.testing.assert_allclose(pose, [T, T])
    assert tf.tree()["cam"] == {"parent": "base", "kind": "static", "samples": 1}
