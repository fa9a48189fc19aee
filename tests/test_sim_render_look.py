"""Rendered images show robosuite's visual meshes, not the collision hulls beneath them."""

from __future__ import annotations

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("robosuite")

from raydata.sim.cameras import CameraRig  # noqa: E402
from raydata.sim.env import default_model_xml  # noqa: E402
from raydata.sim.modelxml import compile_model  # noqa: E402


def test_collision_geoms_are_not_drawn() -> None:
    model = compile_model(default_model_xml("Lift"))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    rig = CameraRig(model, ["sideview"], 96, 96)
    try:
        img = rig.render(data, "sideview").astype(np.int32)
    finally:
        rig.close()
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    # robosuite colours collision geoms (0, 0.5, 0): a robot drawn by its hulls is mostly that green.
    green = (g > 60) & (g > 1.6 * r) & (g > 1.6 * b)
    assert green.mean() < 0.01, f"{green.mean():.1%} of pixels are collision-geom green"
