"""Store format v1: chunked Zarr v3 with images, K, poses and patch-pooled Plücker rays."""

from raydata.store.episode import CameraFrames, CameraInfo, Episode, Frames
from raydata.store.format import StoreLayout
from raydata.store.reader import StoreReader
from raydata.store.stats import RunningStats
from raydata.store.update import recompute_rays, set_camera_geometry
from raydata.store.validate import Problem, validate_store
from raydata.store.writer import EpisodeWriter, StoreWriter

__all__ = [
    "CameraFrames",
    "CameraInfo",
    "Episode",
    "EpisodeWriter",
    "Frames",
    "Problem",
    "RunningStats",
    "StoreLayout",
    "StoreReader",
    "StoreWriter",
    "recompute_rays",
    "set_camera_geometry",
    "validate_store",
]
