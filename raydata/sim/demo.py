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

from raydata.sim.collect import Attempt, collect
from raydata.sim.env import DEFAULT_CAMERAS
from raydata.sim.options import collection_output
from raydata.store import StoreReader, validate_store
from raydata.store.output import StoreOutput


@dataclass
class DemoResult:
    store: Path
    hdf5: Path
    contact_sheet: Path
    summary: dict[str, Any]
    problems: list[str]
    seconds: float


def run_demo(out_dir: str | Path, episodes: int = 2, output: StoreOutput | None = None, seed: int = 0,
             on_attempt: Callable[[Attempt], None] | None = None) -> DemoResult:
    """Collect ``episodes`` scripted Lift demos into ``out_dir`` and check and draw what was stored.

    Args:
        out_dir: folder of ``demo.zarr``, ``demo.hdf5`` and ``contact_sheet.png`` (a store there is replaced).
        episodes: successful demos to collect.
        output: image size, patch size and codecs (default :class:`StoreOutput`'s, rendered at 128x128).
        seed: the collection seed.
        on_attempt: called after each scripted attempt.

    Returns:
        The paths written, the collection and store summary, validation problems and the run's seconds.
    """
    from raydata.viz import contact_sheet

    t0 = time.perf_counter()
    output = collection_output(output, DEFAULT_CAMERAS)  # checked before out_dir is made
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    store, hdf5, sheet = out / "demo.zarr", out / "demo.hdf5", out / "contact_sheet.png"
    if store.exists():
        import shutil

        shutil.rmtree(store)  # the demo always starts afresh (another --size would not resume)
    hdf5.unlink(missing_ok=True)
    collected = collect("Lift", episodes, store, cameras=DEFAULT_CAMERAS, seed=seed, hdf5=hdf5,
                        on_attempt=on_attempt, output=output)
    problems = [str(p) for p in validate_store(store)]
    reader = StoreReader(store)
    summary = {
        **collected.to_dict(),
        "store_episodes": reader.num_episodes, "store_frames": reader.num_frames,
        "cameras": {c: {k: v for k, v in info.to_attrs().items() if k in ("height", "width", "patch_size", "mount")}
                    for c, info in reader.cameras.items()},
        "stored_mb": round(reader.nbytes_stored() / 1e6, 2),
    }
    contact_sheet(store, sheet)
    return DemoResult(store, hdf5, sheet, summary, problems, time.perf_counter() - t0)
