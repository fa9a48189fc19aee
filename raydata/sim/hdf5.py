"""Writing demos as robomimic-compatible HDF5 (what robomimic's dataset tools and training read).

Layout: ``data.attrs["env_args"]`` (JSON: env_name, type 1 = robosuite, env_kwargs), ``data.attrs
["total"]``; per demo ``data/demo_<i>/{states, actions, rewards, dones, obs/<key>}`` with
``attrs["num_samples"]`` and ``attrs["model_file"]`` (the MJCF XML, perturbed cameras included).
``data.attrs["env"]`` is set as robosuite's own collection files do, so either reader finds the task.
Image observations are ``obs/<camera>_image`` (T, H, W, 3) uint8, row 0 at the top.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np


class RobomimicWriter:
    def __init__(self, path: str | Path, env_args: dict[str, Any]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.file = h5py.File(self.path, "w")
        self.data = self.file.create_group("data")
        self.data.attrs["env_args"] = json.dumps(env_args)
        self.data.attrs["env"] = env_args["env_name"]
        self.count = 0
        self.total = 0

    def add_demo(self, states: np.ndarray, actions: np.ndarray, obs: dict[str, np.ndarray],
                 model_xml: str, rewards: np.ndarray) -> str:
        """Append one demo: ``states`` (T, 1 + nq + nv), ``actions`` (T, A), ``rewards`` (T,), ``obs``
        arrays with T rows (images uint8 (T, H, W, 3)); ``model_xml`` is the MJCF it was recorded with."""
        name = f"demo_{self.count}"
        g = self.data.create_group(name)
        T = len(states)
        g.create_dataset("states", data=np.asarray(states, dtype=np.float64))
        g.create_dataset("actions", data=np.asarray(actions, dtype=np.float64))
        g.create_dataset("rewards", data=np.asarray(rewards, dtype=np.float64))
        dones = np.zeros(T, dtype=np.int64)
        dones[-1] = 1
        g.create_dataset("dones", data=dones)
        og = g.create_group("obs")
        for key, value in obs.items():
            value = np.asarray(value)
            og.create_dataset(key, data=value, compression="lzf" if value.dtype == np.uint8 else None)
        g.attrs["num_samples"] = T
        g.attrs["model_file"] = model_xml
        self.count += 1
        self.total += T
        return name

    def close(self) -> None:
        if self.file:
            self.data.attrs["total"] = self.total
            self.file.close()
            self.file = None

    def __enter__(self) -> RobomimicWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
