"""Packaging: declared dependencies are the ones the code uses, a core install converts bags, one cv2."""

from __future__ import annotations

import contextlib
import importlib.metadata as md
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import tomllib

REPO = Path(__file__).resolve().parents[1]

# Declared, but reached through another package rather than imported by name (why in each case).
INDIRECT = {
    "numcodecs": "zarr's codecs; the floor matters for zarr v3 shards",
    "fsspec": "zarr opens fsspec URLs (s3://, memory://) with it",
    "protobuf": "mcap_protobuf's decoder builds messages with it",
    "tensorboard": "torch.utils.tensorboard.SummaryWriter needs it",
    "pytest-timeout": "a pytest plugin (addopts --timeout)",
    "pytest-xdist": "a pytest plugin (addopts -n: the suite on every core)",
    "s3fs": "fsspec loads it for s3:// store URLs",
    "ruff": "the linter .ci/run runs (a command, never imported)",
    "mypy": "the type checker .ci/run runs (a command, never imported)",
    "types-pyyaml": "stubs mypy reads for yaml",
}


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _declared() -> dict[str, list[str]]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    groups = {"core": project["dependencies"], **project["optional-dependencies"]}
    return {extra: [_norm(re.match(r"[A-Za-z0-9_.-]+", r).group()) for r in reqs if not r.startswith("raydata")]
            for extra, reqs in groups.items()}


def _imported(dirs: tuple[str, ...]) -> set[str]:
    names = set()
    for d in dirs:
        for path in (REPO / d).rglob("*.py"):
            text = path.read_text()
            names |= set(re.findall(r"^\s*(?:import|from)\s+([A-Za-z_]\w*)", text, re.M))
            # Lazy imports: require_package("mujoco", ...), pytest.importorskip("moto.server"), import_module("x").
            names |= set(re.findall(r"(?:require_package|importorskip|import_module)\(\s*[\"']([A-Za-z_]\w*)", text))
    return names


def test_every_declared_dependency_is_used_where_it_is_declared() -> None:
    """A package the library never imports does not belong in its dependencies (tqdm did), and one
    only the tests import belongs in ``dev`` (foxglove-schemas-protobuf did)."""
    modules: dict[str, set[str]] = {}
    for module, dists in md.packages_distributions().items():
        for dist in dists:
            modules.setdefault(_norm(dist), set()).add(module)
    library, tests = _imported(("raydata", "converters")), _imported(("tests", "benchmarks"))
    wrong = []
    for extra, names in _declared().items():
        used = tests | library if extra == "dev" else library
        for name in names:
            if name in INDIRECT:
                continue
            if name not in modules:
                pytest.skip(f"{name} ({extra}) is not installed here")
            if not modules[name] & used:
                wrong.append(f"{name} ([{extra}]) is imported by "
                             f"{'nothing' if not modules[name] & tests else 'the tests only'}")
    assert not wrong, wrong


def test_opencv_wheels_agree() -> None:
    """robosuite pulls opencv-python beside raydata's opencv-python-headless; both write cv2/, so
    they must be the same version (docs/install.md says how to keep one)."""
    versions = {}
    for dist in ("opencv-python", "opencv-python-headless"):
        with contextlib.suppress(md.PackageNotFoundError):
            versions[dist] = md.version(dist)
    assert "opencv-python-headless" in versions or "opencv-python" in versions
    assert len(set(versions.values())) == 1, f"two cv2 wheels at different versions: {versions}"
    import cv2

    assert cv2.__version__.split("-")[0] == next(iter(versions.values())).rsplit(".", 1)[0]


# What a core install lacks: every extra's packages, made unimportable in a child interpreter.
EXTRAS_ONLY = ("mujoco", "robosuite", "torch", "timm", "xlstm", "open_clip", "pycolmap", "matplotlib", "ray",
               "safetensors", "foxglove_schemas_protobuf", "pyarrow", "av", "rerun", "s3fs")

_CORE_CHILD = textwrap.dedent("""
    import sys, importlib.abc
    blocked = set(sys.argv[1].split(","))

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in blocked:
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)

    sys.meta_path.insert(0, Block())
    from click.testing import CliRunner
    from raydata.cli import main

    for args in sys.argv[2:]:
        res = CliRunner().invoke(main, args.split("\\x1f"))
        print(f"EXIT {res.exit_code}", res.output.replace("\\n", " | ")[-900:])
        if res.exception and not isinstance(res.exception, SystemExit):
            print("EXCEPTION", type(res.exception).__name__, res.exception)
    print("LOADED", sorted(m for m in blocked if m in sys.modules))
""")


def test_core_install_converts_and_validates_an_mcap(tmp_path: Path) -> None:
    """No extras: the CLI loads every converter, converts an MCAP and validates it, and a robosuite
    HDF5 says which extra it needs (mujoco was imported by the registry before)."""
    import h5py
    import numpy as np
    import ros_fixtures as F

    rec = F.write_recording("ros2_mcap", tmp_path)
    demo = tmp_path / "demo.hdf5"
    with h5py.File(demo, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = '{"env_name": "Lift", "env_kwargs": {"robots": "Panda"}}'
        g = data.create_group("demo_0")
        g["states"], g["actions"] = np.zeros((3, 10)), np.zeros((3, 7))
    out = tmp_path / "o.zarr"
    sep = "\x1f"
    runs = [sep.join(["convert", str(rec), "-o", str(out), "--size", "32x32"]), sep.join(["validate", str(out)]),
            sep.join(["convert", str(demo), "-o", str(tmp_path / "sim.zarr"), "--json"]),
            sep.join(["inspect", str(rec)])]
    res = subprocess.run([sys.executable, "-c", _CORE_CHILD, ",".join(EXTRAS_ONLY), *runs], capture_output=True,
                         text=True, timeout=300, cwd=tmp_path)
    lines = res.stdout.splitlines()
    assert res.returncode == 0, res.stdout + res.stderr
    assert "EXCEPTION" not in res.stdout, res.stdout
    exits = [line for line in lines if line.startswith("EXIT")]
    assert exits[0].startswith("EXIT 0") and "1 converted" in exits[0], exits[0]
    assert exits[1].startswith("EXIT 0") and "valid" in exits[1], exits[1]
    assert exits[2].startswith("EXIT 1") and "needs package mujoco" in exits[2] and "raydata[sim]" in exits[2], exits[2]
    assert exits[3].startswith("EXIT 0"), exits[3]
    assert lines[-1] == "LOADED []", lines[-1]
