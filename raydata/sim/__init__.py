"""Simulation: robosuite rollouts with exact cameras, scripted experts, camera perturbation.

Modules: ``options`` (MuJoCo-free settings: perturbation ranges, render qualities), ``cameras``
(K, ``cam_from_world``, rendering), ``state`` (simulator state, proprio), ``modelxml`` (asset repair,
camera XML edits), ``perturb`` (orbit / add cameras), ``replay`` (consistency of a replayed state),
``experts`` and ``tasks`` (scripted experts), ``env`` (recording environment), ``collect`` and
``hdf5`` (demos), ``demo`` (``raydata demo``). Importing this package imports neither robosuite nor
MuJoCo, so a core install can name its settings.
"""

import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")  # mujoco picks its GL backend at import: headless EGL unless MUJOCO_GL is set

from raydata.sim.errors import SimError
from raydata.sim.options import Perturbation, PerturbRanges, PerturbRequest, sample_perturbation

__all__ = ["PerturbRanges", "PerturbRequest", "Perturbation", "SimError", "orbit_camera", "sample_perturbation"]


def __getattr__(name: str) -> Any:
    # orbit_camera lives beside the MuJoCo camera edits; load that module only when it is asked for.
    if name == "orbit_camera":
        from raydata.sim.perturb import orbit_camera

        return orbit_camera
    raise AttributeError(f"module 'raydata.sim' has no attribute {name!r}")
