"""Simulator settings that the CLI and the converters name without importing MuJoCo.

Camera perturbation ranges, one drawn perturbation, the seeded request a Variant conversion carries,
and the render qualities. :mod:`raydata.sim.perturb` applies them to a model; this module holds
only plain frozen values, so they pickle into worker processes and a core install can import them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from raydata.sim.errors import SimError

#: ``CameraRig`` qualities: "fast" skips multisampling, shadows and reflections; "full" keeps the model's.
RENDER_QUALITIES = ("fast", "full")


@dataclass(frozen=True)
class PerturbRanges:
    """Half-widths of the uniform ranges: degrees, degrees, fraction of the distance.

    The defaults (azimuth ±20°, elevation ±10°, distance ±10 %) are the CLI defaults of
    ``--azimuth --elevation --distance`` everywhere.
    """

    azimuth_deg: float = 20.0
    elevation_deg: float = 10.0
    distance_frac: float = 0.10

    def __post_init__(self) -> None:
        # Checked here, not at use: a bad range would otherwise fail per episode deep inside a run.
        for name, value, top in (("azimuth", self.azimuth_deg, 180.0), ("elevation", self.elevation_deg, 89.0),
                                 ("distance", self.distance_frac, 0.99)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and 0.0 <= value <= top):
                raise SimError(f"perturbation {name} half-range must be a number in [0, {top:g}], got {value!r}")


@dataclass(frozen=True)
class PerturbRequest:
    """Re-render with perturbed static cameras: ``ranges``, and demo ``N`` draws from ``(seed, N)``."""

    ranges: PerturbRanges = PerturbRanges()
    seed: int = 0


@dataclass(frozen=True)
class Perturbation:
    """One drawn change: add ``azimuth_deg`` / ``elevation_deg``, multiply the distance by ``distance_scale``."""

    azimuth_deg: float = 0.0
    elevation_deg: float = 0.0
    distance_scale: float = 1.0


def sample_perturbation(rng: np.random.Generator, ranges: PerturbRanges = PerturbRanges()) -> Perturbation:
    return Perturbation(
        azimuth_deg=float(rng.uniform(-ranges.azimuth_deg, ranges.azimuth_deg)),
        elevation_deg=float(rng.uniform(-ranges.elevation_deg, ranges.elevation_deg)),
        distance_scale=float(1.0 + rng.uniform(-ranges.distance_frac, ranges.distance_frac)),
    )
