"""Store format v1: array paths, chunking, codecs and the conventions recorded in the attrs.

The layout is documented for readers without raydata in docs/format.md; keep both in step.
"""

from __future__ import annotations

from dataclasses import dataclass

from zarr.codecs import BloscCodec

FORMAT_NAME = "raydata"
FORMAT_VERSION = 1
ATTRS_KEY = "raydata"

TIMESTAMP = "data/timestamp"
ACTION = "data/action"
STATE_GROUP = "data/state"
CAMERAS_GROUP = "data/cameras"
EPISODE_ENDS = "meta/episode_ends"
EPISODE_TASK = "meta/episode_task"
EPISODE_SOURCE = "meta/episode_source"
TASK_EMBEDDING = "meta/task_embedding"

CAMERA_ARRAYS = ("rgb", "intrinsics", "cam_from_world", "rays")

CONVENTIONS = {
    "camera_axes": "opencv: x right, y down, z forward",
    "extrinsics": "cam_from_world: 4x4, maps world points (metres) to camera coordinates",
    "transform_names": "a_from_b maps points in frame b to frame a",
    "pixel_centres": "pixel (u, v) = column u, row v, centred at continuous (u, v)",
    "intrinsics": "K of the stored image (after any crop/resize)",
    "rays": "Plücker [d, m], d = normalize(R^T K^-1 [u, v, 1]) after undistortion, m = o x d, "
    "o = -R^T t; mean over p x p patches, not renormalised",
    "units": "metres, seconds; timestamps in integer nanoseconds",
    "rgb": "uint8, row 0 is the top of the image",
}


def camera_array(camera: str, name: str) -> str:
    return f"{CAMERAS_GROUP}/{camera}/{name}"


def state_array(key: str) -> str:
    return f"{STATE_GROUP}/{key}"


@dataclass(frozen=True)
class StoreLayout:
    """Chunking and compression. Chosen so that one training sample reads one chunk per camera array.

    Images and rays are chunked one frame at a time (a random frame decodes one chunk) and grouped
    into shards of ``frames_per_shard`` so a large store is not millions of files. Low-dimensional
    arrays are small enough to live in one large chunk each; readers keep them in memory.
    """

    frames_per_shard: int = 64
    lowdim_chunk_frames: int = 65536
    meta_chunk: int = 4096
    image_codec: str = "lz4"
    image_clevel: int = 5

    def image_compressor(self) -> BloscCodec:
        return BloscCodec(cname=self.image_codec, clevel=self.image_clevel, shuffle="noshuffle")

    def float_compressor(self) -> BloscCodec:
        return BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")
