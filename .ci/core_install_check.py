"""CI, in a virtual environment holding the core package alone: convert and validate MCAP files.

Writes the test suite's synthetic ROS 2 MCAP and adds the corpus MCAP recordings that have images
when ../shared/corpus is present; converts them with the installed ``raydata`` command and
validates the store. Fails if any extra's package is importable (then this is not a core install).
"""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EXTRAS = ("mujoco", "robosuite", "torch", "timm", "pycolmap", "matplotlib", "ray", "pyarrow", "av", "rerun", "s3fs")
CORPUS_MCAP = ["mcap/rerun-io_rerun/crates/store/re_data_loader/tests/assets/rosbag2_2025_09_10-13_03_56_0.mcap"]


def run(*args: str) -> None:
    print("+", " ".join(args), flush=True)
    subprocess.run(args, check=True, timeout=600)


def main() -> None:
    present = [m for m in EXTRAS if importlib.util.find_spec(m) is not None]
    if present:
        sys.exit(f"not a core install: {', '.join(present)} importable")
    sys.path.insert(0, str(REPO / "tests"))
    import ros_fixtures as F

    raydata = str(Path(sys.executable).with_name("raydata"))
    work = Path(tempfile.mkdtemp(prefix="raydata-core-"))
    try:
        recordings = [F.write_recording("ros2_mcap", work)]
        corpus = REPO.parent / "shared" / "corpus"
        recordings += [corpus / rel for rel in CORPUS_MCAP if (corpus / rel).is_file()]
        for i, rec in enumerate(recordings):
            out = str(work / f"store{i}.zarr")
            run(raydata, "convert", str(rec), "-o", out, "--size", "32x32")
            run(raydata, "validate", out)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
