"""Writing demos as robomimic-compatible HDF5 (what robomimic's dataset tools and training read).

Layout: ``data.attrs["env_args"]`` (JSON: env_name, type 1 = robosuite, env_kwargs), ``data.attrs
["total"]``; per demo ``data/demo_<i>/{states, actions, rewards, dones, obs/<key>}`` with
``attrs["num_samples"]``, ``attrs["model_file"]`` (the MJCF XML, perturbed cameras included) and
``attrs["source_id"]`` (the store episode it mirrors). ``data.attrs["env"]`` is set as robosuite's
own collection files do, so either reader finds the task. Image observations are
``obs/<camera>_image`` (T, H, W, 3) uint8, row 0 at the top.

Resumable and kill-tolerant: an existing file is opened in append mode. Each demo is written into
``/_partial/<name>`` (outside ``data``, so robomimic readers never list it) and moved to
``data/<name>`` as its last step, then the file is flushed. On open, leftovers under ``_partial``
and demos whose ``source_id`` the caller does not keep (not committed to the store) are deleted.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from raydata.sim.errors import SimError

PARTIAL = "_partial"


class RobomimicWriter:
    """Appends demos to ``path``; ``keep(source_id)`` says which demos already in it stay."""

    def __init__(self, path: str | Path, env_args: dict[str, Any],
                 keep: Callable[[str], bool] = lambda _: False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.file: h5py.File | None = h5py.File(self.path, "a")
        except OSError as exc:
            raise SimError(f"{self.path}: cannot open as HDF5 to append demos ({exc}); move it away to start a new "
                           "file") from exc
        if "data" in self.file:
            self.data = self.file["data"]
            stored = json.loads(self.data.attrs.get("env_args", "{}"))
            if stored != json.loads(json.dumps(env_args)):
                self.file.close()
                raise SimError(f"{self.path}: holds demos of env_args {stored}, this collection has {env_args}; "
                               "use another --hdf5 path")
        else:
            self.data = self.file.create_group("data")
            self.data.attrs["env_args"] = json.dumps(env_args)
            self.data.attrs["env"] = env_args["env_name"]
        self.dropped = self._drop_uncommitted(keep)
        self.sources = {str(g.attrs["source_id"]): name for name, g in self.data.items()}
        self.total = sum(int(g.attrs["num_samples"]) for g in self.data.values())
        self.data.attrs["total"] = self.total
        self.file.flush()

    def _drop_uncommitted(self, keep: Callable[[str], bool]) -> list[str]:
        assert self.file is not None
        if PARTIAL in self.file:
            del self.file[PARTIAL]  # a write that was interrupted before its move into data/
        dropped = []
        for name in list(self.data):
            source_id = self.data[name].attrs.get("source_id")
            if source_id is None:
                self.file.close()
                raise SimError(f"{self.path}: data/{name} has no source_id attribute (not written by `raydata sim "
                               "collect`), so it cannot be matched to the store; use another --hdf5 path")
            if not keep(str(source_id)):
                del self.data[name]
                dropped.append(name)
        return dropped

    def _next_name(self) -> str:
        numbers = [int(m.group(1)) for k in self.data if (m := re.fullmatch(r"demo_(\d+)", k))]
        return f"demo_{max(numbers, default=-1) + 1}"

    def add_demo(self, states: np.ndarray, actions: np.ndarray, obs: dict[str, np.ndarray],
                 model_xml: str, rewards: np.ndarray, source_id: str) -> str:
        """Append one demo: ``states`` (T, 1 + nq + nv), ``actions`` (T, A), ``rewards`` (T,), ``obs``
        arrays with T rows (images uint8 (T, H, W, 3)); ``model_xml`` is the MJCF it was recorded with,
        ``source_id`` the store episode it mirrors. Returns the demo's name."""
        assert self.file is not None, "writer is closed"
        name = self._next_name()
        g = self.file.require_group(PARTIAL).create_group(name)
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
        g.attrs["source_id"] = source_id
        self.file.move(f"{PARTIAL}/{name}", f"data/{name}")  # the demo appears whole or not at all
        self.total += T
        self.data.attrs["total"] = self.total
        self.sources[source_id] = name
        self.file.flush()
        return name

    def close(self) -> None:
        if self.file:
            if PARTIAL in self.file:
                del self.file[PARTIAL]
            self.file.close()
            self.file = None

    def __enter__(self) -> RobomimicWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
