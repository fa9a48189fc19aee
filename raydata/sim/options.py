"""Simulator settings that the CLI and the converters name without importing MuJoCo.

Camera perturbation ranges, one drawn perturbation, the seeded request a Variant conversion carries,
the render qualities and size, and the store output of a collection. :mod:`raydata.sim.perturb`
applies them to a model; this module holds only plain frozen values, so they pickle into worker
processes and a core install can import them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from raydata.sim.errors import SimError

if TYPE_CHECKING:
    from raydata.store.output import StoreOutput

#: ``CameraRig`` qualities: "fast" skips multisampling, shadows and reflections; "full" keeps the model's.
RENDER_QUALITIES = ("fast", "full")
#: ``(height, width)`` a simulator renders at when no size is asked for (collection, demo, HDF5 replay).
DEFAULT_RENDER_SIZE = (128, 128)


def collection_output(output: StoreOutput | None, cameras: Sequence[str], *,
                      size: tuple[int, int] = DEFAULT_RENDER_SIZE, patch_size: int | None = None,
                      image_codec: str | None = None, jpeg_quality: int | None = None,
                      avif_quality: int | None = None) -> StoreOutput:
    """The store output of a simulator collection, checked before the simulator loads.

    Args:
        output: the spec; without a size it renders at :data:`DEFAULT_RENDER_SIZE`.
        cameras: the cameras rendered: a codec override for another one is refused (a typo would
            silently keep the default codec).
        size, patch_size, image_codec, jpeg_quality, avif_quality: the keywords older callers
            give instead of ``output`` (``None`` or :data:`DEFAULT_RENDER_SIZE`: the spec's default).

    Returns:
        The :class:`raydata.store.output.StoreOutput`, with a size.

    Raises:
        SimError: an image size the patches do not tile, both forms given, a codec for a camera not rendered.
        StoreInputError: an unknown codec or a quality out of range.
    """
    from raydata.imageops import size_problem
    from raydata.store.output import DEFAULT_PATCH_SIZE, StoreOutput

    size = tuple(size) if isinstance(size, list) else size  # JSON-ish callers
    spelled: dict[str, Any] = {k: v for k, v in (("patch_size", patch_size), ("image_codec", image_codec),
                                 ("jpeg_quality", jpeg_quality), ("avif_quality", avif_quality)) if v is not None}
    if output is not None and (spelled or size != DEFAULT_RENDER_SIZE):
        raise SimError("give the store output as output= or as size/patch_size/codec keywords, not both")
    if output is not None:
        size = output.size or DEFAULT_RENDER_SIZE
    patch = output.patch_size if output is not None else DEFAULT_PATCH_SIZE if patch_size is None else patch_size
    # (a patch size that is no positive integer is StoreOutput's to refuse)
    problem = size_problem(size, patch if isinstance(patch, int) and patch > 0 else None)
    if problem:  # a SimError, as collections always raised: before the codec is checked
        raise SimError(problem)
    output = StoreOutput(size=size, **spelled) if output is None else replace(output, size=size)
    unknown = output.unknown_cameras(tuple(cameras))
    if unknown:
        raise SimError(f"--camera-codec {unknown[0]}: not one of the cameras rendered ({', '.join(cameras)})")
    return output


@dataclass(frozen=True)
class PerturbRanges:
    """Half-widths of the uniform ranges: degrees, degrees, fraction of the distance.

    The defaults (azimuth ±20°, elevation ±10°, distance ±10 %) are the CLI defaults of
    ``--azimuth --elevation --distance`` everywhere. ``azimuth_min_deg`` > 0 makes the azimuth a
    held-out ring: ``|azimuth|`` uniform in ``[azimuth_min_deg, azimuth_deg]``, either sign (e.g.
    train within ±20°, test on 20-30°).
    """

    azimuth_deg: float = 20.0
    elevation_deg: float = 10.0
    distance_frac: float = 0.10
    azimuth_min_deg: float = 0.0

    def __post_init__(self) -> None:
        # Checked here, not at use: a bad range would otherwise fail per episode deep inside a run.
        for name, value, top in (("azimuth", self.azimuth_deg, 180.0), ("elevation", self.elevation_deg, 89.0),
                                 ("distance", self.distance_frac, 0.99)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and 0.0 <= value <= top):
                raise SimError(f"perturbation {name} half-range must be a number in [0, {top:g}], got {value!r}")
        lo = self.azimuth_min_deg
        if not (isinstance(lo, (int, float)) and math.isfinite(lo) and 0.0 <= lo <= self.azimuth_deg):
            raise SimError(f"perturbation azimuth ring inner edge must be a number in [0, azimuth "
                           f"{self.azimuth_deg:g}], got {lo!r}")

    def config(self) -> dict[str, float]:
        """The ranges as recorded with a collection; the ring's inner edge only where set, so series
        recorded before it existed compare equal."""
        d = dict(vars(self))
        if not d["azimuth_min_deg"]:
            del d["azimuth_min_deg"]
        return d


#: Largest accepted ``SceneVariation`` half-ranges (metres): beyond them the Panda leaves its reach or the table.
MAX_BASE_JITTER_M = 0.3
MAX_PLACEMENT_RANGE_M = 0.3


@dataclass(frozen=True)
class SceneVariation:
    """Per-episode scene geometry changes, RoboCasa-style (``raydata sim collect --base-jitter --placement-range``).

    ``base_jitter_m``: half-widths (x, y, metres) of a uniform offset of the robot base, drawn per
    episode; the static cameras move rigidly with the base (RoboCasa mounts them on its mobile base).
    ``placement_range_m``: half-width (metres) of the objects' uniform x/y placement on the table
    (``None``: the task's own, ±3 cm for Lift). With base jitter, poses are stored in a scene-fixed
    frame (:func:`raydata.sim.frames.scene_frame`), so the static cameras' rays differ per episode.
    """

    base_jitter_m: tuple[float, float] = (0.0, 0.0)
    placement_range_m: float | None = None

    def __post_init__(self) -> None:
        jitter = tuple(self.base_jitter_m)
        if len(jitter) != 2 or not all(_in_range(v, MAX_BASE_JITTER_M) for v in jitter):
            raise SimError(f"base jitter must be two half-ranges x,y in [0, {MAX_BASE_JITTER_M:g}] m, got "
                           f"{self.base_jitter_m!r}")
        object.__setattr__(self, "base_jitter_m", (float(jitter[0]), float(jitter[1])))
        if self.placement_range_m is not None and not (_in_range(self.placement_range_m, MAX_PLACEMENT_RANGE_M)
                                                       and self.placement_range_m > 0):
            raise SimError(f"placement range must be a half-width in (0, {MAX_PLACEMENT_RANGE_M:g}] m, got "
                           f"{self.placement_range_m!r}")

    @property
    def moves_base(self) -> bool:
        """Whether the base (and with it the static cameras) moves between episodes."""
        return any(v > 0 for v in self.base_jitter_m)

    def draw_base_offset(self, rng: np.random.Generator) -> np.ndarray:
        """One episode's base offset (x, y, 0), metres, uniform within the half-ranges."""
        x, y = self.base_jitter_m
        return np.array([rng.uniform(-x, x), rng.uniform(-y, y), 0.0])


def _in_range(value: object, top: float) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) \
        and 0.0 <= value <= top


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
    if ranges.azimuth_min_deg > 0:
        magnitude = rng.uniform(ranges.azimuth_min_deg, ranges.azimuth_deg)
        azimuth = float(magnitude if rng.uniform() < 0.5 else -magnitude)
    else:  # the draw of every store collected before rings existed: keep it bit for bit
        azimuth = float(rng.uniform(-ranges.azimuth_deg, ranges.azimuth_deg))
    return Perturbation(
        azimuth_deg=azimuth,
        elevation_deg=float(rng.uniform(-ranges.elevation_deg, ranges.elevation_deg)),
        distance_scale=float(1.0 + rng.uniform(-ranges.distance_frac, ranges.distance_frac)),
    )
