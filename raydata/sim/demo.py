"""``raydata demo``: the whole pipeline on robosuite's own assets, no user data needed.

Collects scripted Lift demos with two static cameras and the eye-in-hand camera (rendered and
stored with K, per-frame poses and patch-pooled rays), writes them as robomimic HDF5 too,
validates the store and draws a contact sheet.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from raydata.imageops import size_problem
from raydata.sim.collect import Attempt, collect
from raydata.sim.env import DEFAULT_CAMERAS
from raydata.sim.errors import SimError
from raydata.store import StoreReader, validate_store


@dataclass
class DemoResult:
    store: Path
    hdf5: Path
    contact_sheet: Path
    summary: dict[str, Any]
    problems: list[str]
    seconds: float


def run_demo(out_dir: str | Path, episodes: int = 2, size: tuple[int, int] = (128, 128), seed: int = 0,
             on_attempt: Callable[[Attempt], None] | None = None, image_codec: str = "jpeg",
             jpeg_quality: int = 90, avif_quality: int = 60) -> DemoResult:
    from raydata.viz import contact_sheet

    t0 = time.perf_counter()
    problem = size_problem(size, 16)  # collect()'s default patch size; checked before out_dir is made
    if problem:
        raise SimError(problem)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    store, hdf5, sheet = out / "demo.zarr", out / "demo.hdf5", out / "contact_sheet.png"
    if store.exists():
        import shutil

        shutil.rmtree(store)  # the demo always starts afresh (another --size would not resume)
    hdf5.unlink(missing_ok=True)
    collected = collect("Lift", episodes, store, cameras=DEFAULT_CAMERAS, size=size, seed=seed, hdf5=hdf5,
                        on_attempt=on_attempt, image_codec=image_codec, jpeg_quality=jpeg_quality,
                        avif_quality=avif_quality)
    problems = [str(p) for p in validate_store(store)]
    reader = StoreReader(store)
    summary = {
        **collected.to_dict(),
        "store_episodes": reader.num_episodes, "store_frames": reader.num_frames,
        "cameras": {c: {k: v for k, v in info.items() if k in ("height", "width", "patch_size", "mount")}
                    for c, info in reader.cameras.items()},
        "stored_mb": round(reader.nbytes_stored() / 1e6, 2),
    }
    contact_sheet(store, sheet)
    return DemoResult(store, hdf5, sheet, summary, problems, time.perf_counter() - t0)
