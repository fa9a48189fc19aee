"""Simulation: robosuite rollouts with exact cameras, scripted experts, camera perturbation.

Modules: ``cameras`` (K, ``cam_from_world``, rendering), ``state`` (simulator state, proprio),
``modelxml`` (asset repair, camera XML edits), ``perturb`` (orbit / add cameras), ``experts`` and
``tasks`` (scripted experts), ``env`` (recording environment), ``collect`` and ``hdf5`` (demos),
``demo`` (``raydata demo``). Importing this package does not import robosuite.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # mujoco picks its GL backend at import: headless EGL unless MUJOCO_GL is set

from raydata.sim.errors import SimError
from raydata.sim.perturb import PerturbRanges, Perturbation, orbit_camera, sample_perturbation

__all__ = ["PerturbRanges", "Perturbation", "SimError", "orbit_camera", "sample_perturbation"]
