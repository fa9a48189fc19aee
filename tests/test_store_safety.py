"""The writer never touches what is not ours, never lets two writers in, leaves nothing after a failure,
and updates geometry atomically (issue 9's store items; issue 14's writer surface)."""

from __future__ import annotations

import hashlib
import multiprocessing
import os
import re
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import tomllib
import zarr
from click.testing import CliRunner
from packaging.requirements import Requirement
from store_fixtures import H, W, synthetic_episode

from raydata.cli import main
from raydata.errors import StoreError, StoreInputError
from raydata.store import Episode, Frames, StoreReader, StoreWriter, recompute_rays, set_camera_geometry, validate_store
from raydata.store import format as fmt
from raydata.store import update as update_module
from raydata.store.lock import LOCK_SUFFIX, StoreLock, lock_path
from raydata.store.target import previous_path
from raydata.store.zarr_compat import append_then_grow, grow_and_write

TESTS = Path(__file__).parent
REPO = TESTS.parent
ENV = {**os.environ, "PYTHONPATH": f"{TESTS}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", "OMP_NUM_THREADS": "1"}


def _write(url: str, n: int = 2, length: int | None = None) -> None:
    with StoreWriter(url, fps=20) as writer:
        for i in range(n):
            writer.append_episode(synthetic_episode(i, length=length))


def snapshot(root: Path) -> dict[str, str]:
    """Every path under ``root`` with a digest of its content (or its kind), to show nothing changed."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = "link:" + os.readlink(p)
            elif p.is_dir():
                out[rel] = "dir"
            else:
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def lock_files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob(f"*{LOCK_SUFFIX}"))


def one_line(exc: BaseException) -> str:
    text = str(exc)
    assert "\n" not in text and text, text
    return text


# -- 1. one writer per store, whatever path reaches it ---------------------------------------------------


@pytest.mark.parametrize("alias", ["link_to_store", "link_to_parent", "relative", "dotdot", "file_url"])
def test_second_writer_through_any_alias_is_refused(tmp_path: Path, alias: str,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    real = tmp_path / "real" / "s.zarr"
    _write(str(real), 1)
    (tmp_path / "elsewhere").mkdir()
    if alias == "link_to_store":
        (tmp_path / "elsewhere" / "link.zarr").symlink_to(real)
        other = str(tmp_path / "elsewhere" / "link.zarr")
    elif alias == "link_to_parent":
        (tmp_path / "elsewhere" / "dir").symlink_to(real.parent)
        other = str(tmp_path / "elsewhere" / "dir" / "s.zarr")
    elif alias == "relative":
        monkeypatch.chdir(tmp_path / "real")
        other = "s.zarr"
    elif alias == "dotdot":
        other = str(tmp_path / "elsewhere" / ".." / "real" / "s.zarr")
    else:
        other = f"file://{real}"
    assert lock_path(other) == lock_path(str(real))
    with StoreWriter(str(real)):
        with pytest.raises(StoreError, match="another process is writing this store") as info:
            StoreWriter(other)
        one_line(info.value)
    with StoreWriter(other) as writer:  # released: the alias works as a writer of the same store
        writer.append_episode(synthetic_episode(5))
    assert StoreReader(str(real)).episode_sources == ["synthetic-0", "synthetic-5"]


def test_writer_in_another_process_through_a_symlink_is_refused(tmp_path: Path) -> None:
    real = tmp_path / "s.zarr"
    link = tmp_path / "link.zarr"
    _write(str(real), 1)
    link.symlink_to(real)
    hold = ("import sys, time\nfrom raydata.store import StoreWriter\n"
            "w = StoreWriter(sys.argv[1])\nprint('opened', flush=True)\ntime.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", hold, str(link)], stdout=subprocess.PIPE, env=ENV)
    try:
        assert proc.stdout.readline().strip() == b"opened"
        with pytest.raises(StoreError, match="another process is writing"):
            StoreWriter(str(real))
    finally:
        proc.kill()
        proc.wait()
    with StoreWriter(str(real)):  # the dead holder's lock file is stale, not held
        pass
    assert lock_files(tmp_path) == []


def test_lock_files_are_removed_and_exclusion_survives_removal(tmp_path: Path) -> None:
    """Processes racing to take and release (and so unlink) one lock never hold it together."""
    url = str(tmp_path / "s.zarr")
    race = (
        "import os, sys, time\nfrom raydata.errors import StoreError\nfrom raydata.store.lock import StoreLock\n"
        "url, marker = sys.argv[1], sys.argv[2]\ntaken = 0\ndeadline = time.monotonic() + 1.5\n"
        "while time.monotonic() < deadline:\n"
        "    try:\n        lock = StoreLock.acquire(url)\n    except StoreError:\n        continue\n"
        "    fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)  # fails if another holder is inside\n"
        "    os.close(fd); os.unlink(marker); taken += 1\n    lock.release()\n"
        "print(taken)\n"
    )
    procs = [subprocess.Popen([sys.executable, "-c", race, url, str(tmp_path / "inside")], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, env=ENV) for _ in range(3)]
    outs = [p.communicate(timeout=60) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1].decode()[-500:] for o in outs]
    assert sum(int(o[0]) for o in outs) > 10
    assert lock_files(tmp_path) == []
    lock = StoreLock.acquire(url)
    assert lock.path.exists()
    lock.release()
    assert not lock.path.exists()


# -- 2. foreign data is never touched --------------------------------------------------------------------


def _foreign(tmp_path: Path, case: str) -> str:
    """A target that is not ours, built in ``tmp_path / "user"``; returns the URL to write to."""
    user = tmp_path / "user"
    user.mkdir()
    if case == "zarr_group":
        g = zarr.open_group(str(user / "g.zarr"), mode="w")
        g.create_group("data").create_array("x", data=np.arange(5))
        g.attrs["mine"] = True
        return str(user / "g.zarr")
    if case == "zarr_array":
        zarr.create_array(str(user / "a.zarr"), data=np.arange(4))
        return str(user / "a.zarr")
    if case == "other_format_attrs":
        zarr.open_group(str(user / "o.zarr"), mode="w").attrs["raydata"] = {"format": "other"}
        return str(user / "o.zarr")
    if case == "plain_dir":
        (user / "notes.txt").write_text("my thesis")
        (user / "photos").mkdir()
        return str(user)
    if case == "file":
        (user / "out.zarr").write_text("not a store")
        return str(user / "out.zarr")
    if case == "under_file":
        (user / "f").write_text("x")
        return str(user / "f" / "out.zarr")
    if case == "garbage_zarr_json":
        (user / "z.zarr").mkdir()
        (user / "z.zarr" / "zarr.json").write_bytes(b"\x00\xff not json")
        return str(user / "z.zarr")
    if case == "dangling_link":
        (user / "link.zarr").symlink_to(user / "nowhere" / "s.zarr")
        return str(user / "link.zarr")
    raise AssertionError(case)


FOREIGN = ["zarr_group", "zarr_array", "other_format_attrs", "plain_dir", "file", "under_file", "garbage_zarr_json",
           "dangling_link"]


@pytest.mark.parametrize("case", FOREIGN)
def test_foreign_targets_are_refused_before_anything_is_written(tmp_path: Path, case: str) -> None:
    url = _foreign(tmp_path, case)
    before = snapshot(tmp_path)
    with pytest.raises(StoreError) as info:
        StoreWriter(url, fps=10)
    assert url in one_line(info.value)
    assert snapshot(tmp_path) == before  # not a byte, not a lock file


@pytest.mark.parametrize("case", ["zarr_group", "plain_dir", "file", "under_file"])
def test_cli_convert_into_foreign_target_is_one_line_and_changes_nothing(tmp_path: Path, case: str) -> None:
    url = _foreign(tmp_path, case)
    rec = tmp_path / "in" / "bad.mcap"
    rec.parent.mkdir()
    rec.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)
    before = snapshot(tmp_path)
    result = CliRunner().invoke(main, ["convert", str(rec), "-o", url])
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output and "refusing" in result.output or "not a directory" in result.output
    assert snapshot(tmp_path) == before


def test_empty_output_path_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    for url in ("", " "):
        with pytest.raises(StoreError, match="output store path is empty"):
            StoreWriter(url)
    with pytest.raises(StoreError, match="filesystem root"):
        StoreWriter("/")
    assert list(tmp_path.iterdir()) == []


def test_unwritable_place_is_one_line(tmp_path: Path) -> None:
    if os.geteuid() == 0:
        target = "/sys/raydata-test-store.zarr"  # refused even to root
        if not Path("/sys").is_dir():
            pytest.skip("no /sys to stand for an unwritable place")
    else:
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        target = str(ro / "sub" / "s.zarr")
    with pytest.raises(StoreError, match="cannot create") as info:
        StoreWriter(target)
    one_line(info.value)


def test_empty_directory_and_raydata_store_are_accepted(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    _write(str(empty), 1)
    assert StoreReader(str(empty)).num_episodes == 1
    with StoreWriter(str(empty)) as writer:  # a raydata store: resumed
        writer.append_episode(synthetic_episode(1))
    assert StoreReader(str(empty)).episode_sources == ["synthetic-0", "synthetic-1"]


@pytest.mark.parametrize("name", [".", "..", "", "/", "a/b", "../x", "-x", "a b", "__x", "x" * 200, "ü"])
@pytest.mark.parametrize("where", ["camera", "state"])
def test_names_that_are_not_one_safe_path_component_are_refused(store_url: str, name: str, where: str) -> None:
    _write(store_url, 1)
    before = snapshot(Path(store_url).parent)
    ep = synthetic_episode(1)
    if where == "camera":
        ep.frames.cameras[name] = ep.frames.cameras.pop("raw")
        ep.cameras[name] = ep.cameras.pop("raw")
    else:
        ep.frames.state[name] = ep.frames.state.pop("eef")
    with StoreWriter(store_url) as writer, pytest.raises(StoreInputError, match="is not a valid name") as info:
        writer.append_episode(ep)
    one_line(info.value)
    assert snapshot(Path(store_url).parent) == before  # no array made at a path the name spelled
    assert validate_store(store_url) == []


def test_name_rule_accepts_converter_style_names() -> None:
    for name in ("agentview", "robot0_eye_in_hand", "cam-1", "qpos", "eef.pos", "0"):
        assert fmt.name_problem(name) is None


# -- 3. failed conversions leave nothing behind ----------------------------------------------------------


def _failing(index: int = 0) -> Episode:
    ep = synthetic_episode(index)
    return Episode(ep.source_id, Frames(ep.frames.timestamp[::-1].copy(), ep.frames.action, ep.frames.state,
                                        ep.frames.cameras), ep.cameras)


def test_writer_that_committed_nothing_removes_what_it_created(tmp_path: Path) -> None:
    url = tmp_path / "new" / "deeper" / "s.zarr"
    with StoreWriter(str(url)) as writer, pytest.raises(StoreInputError):
        writer.append_episode(_failing())
    assert list(tmp_path.iterdir()) == []  # the store, its lock file and the parents it made
    empty = tmp_path / "empty"
    empty.mkdir()
    with StoreWriter(str(empty)) as writer, pytest.raises(StoreInputError):
        writer.append_episode(_failing())
    assert empty.is_dir() and list(empty.iterdir()) == []  # the user's empty directory stays
    mem = f"memory://{uuid.uuid4().hex}/s.zarr"
    with StoreWriter(mem):
        pass
    with pytest.raises(StoreError, match="no zarr store here"):
        StoreReader(mem)


def test_what_the_writer_did_not_create_or_a_caller_recorded_stays(tmp_path: Path) -> None:
    kept = tmp_path / "kept.zarr"
    with StoreWriter(str(kept)) as writer:
        writer.info["source"]["attempts"] = {"a": {"success": False}}
        writer.write_attrs()  # provenance (e.g. failed simulator attempts) is worth keeping
    assert StoreReader(str(kept)).info["source"]["attempts"] == {"a": {"success": False}}
    with StoreWriter(str(kept)) as writer, pytest.raises(StoreInputError):
        writer.append_episode(_failing())  # a zero-episode store this writer did not create
    assert StoreReader(str(kept)).num_episodes == 0
    assert lock_files(tmp_path) == []


def test_failing_cli_conversion_leaves_no_store_and_no_lock_file(tmp_path: Path) -> None:
    recs = tmp_path / "in"
    recs.mkdir()
    for name in ("a.mcap", "b.mcap"):
        (recs / name).write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)
    out = tmp_path / "out" / "s.zarr"
    result = CliRunner().invoke(main, ["convert", str(recs / "a.mcap"), str(recs / "b.mcap"), "-o", str(out)])
    assert result.exit_code == 1, result.output
    assert not (tmp_path / "out").exists()
    assert lock_files(tmp_path) == []


def test_killed_creation_is_resumed_not_refused(tmp_path: Path) -> None:
    """A writer killed right after creating the group (before its meta arrays) left a raydata store."""
    url = tmp_path / "s.zarr"
    zarr.create_group(str(url),
                      attributes={"raydata": {"format": "raydata", "version": 1, "fps": 20, "world_frame": None,
                                                      "tasks": [], "cameras": {}, "action": {}, "state": {},
                                                      "conventions": {}, "stats": {}, "source": {}}})
    (url / "zarr.0123456789abcdef0123456789abcdef.partial").write_bytes(b"")  # zarr's temp file of a killed write
    _write(str(url), 1)
    assert validate_store(str(url)) == []


# -- 4. `raydata rays`: arguments checked first, the swap atomic -------------------------------------------


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"patch_size": -4}, "patch size must be a positive integer"),
    ({"patch_size": 0}, "patch size must be a positive integer"),
    ({"patch_size": True}, "patch size must be a positive integer"),
    ({"patch_size": 5}, "not divisible by patch size 5"),
    ({"patch_size": 32}, "not divisible by patch size 32"),
    ({"cameras": ["front", "nope"]}, "no camera 'nope'"),
    ({"cameras": ["raw"]}, "uncalibrated"),
])
def test_bad_rays_arguments_change_nothing(store_url: str, kwargs: dict, message: str) -> None:
    _write(store_url, 2)
    before = snapshot(Path(store_url))
    with pytest.raises(StoreInputError, match=message) as info:
        recompute_rays(store_url, **kwargs)
    one_line(info.value)
    assert snapshot(Path(store_url)) == before
    assert validate_store(store_url) == []


@pytest.mark.parametrize(("args", "code"), [(["--patch-size", "-4"], 2), (["--patch-size", "0"], 2),
                                            (["--patch-size", "5"], 1), (["--cameras", "nope"], 1)])
def test_cli_rays_bad_arguments_change_nothing(store_url: str, args: list[str], code: int) -> None:
    _write(store_url, 1)
    before = snapshot(Path(store_url))
    result = CliRunner().invoke(main, ["rays", store_url, *args])
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    assert snapshot(Path(store_url)) == before


def test_rays_on_a_missing_store_creates_nothing(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="no raydata store here"):
        recompute_rays(str(tmp_path / "missing" / "s.zarr"))
    assert list(tmp_path.iterdir()) == []


def _rays_patch(url: str) -> dict[str, int]:
    r = StoreReader(url)
    out = {}
    for cam in ("front", "wrist"):
        shape = r.array(fmt.camera_array(cam, "rays")).shape
        assert (H // shape[1], W // shape[2]) == (r.cameras[cam]["patch_size"],) * 2
        out[cam] = r.cameras[cam]["patch_size"]
    return out


def test_rays_survive_sigkill_at_any_moment(tmp_path: Path) -> None:
    """`raydata rays` killed at random moments leaves the old rays or the new ones, and a rerun completes."""
    url = str(tmp_path / "s.zarr")
    with StoreWriter(url, fps=20) as writer:
        for i in range(4):
            writer.append_episode(synthetic_episode(i, length=40))
    rgb = StoreReader(url).read(fmt.camera_array("front", "rgb"), 0, 160)
    # Children fork from a server that imported raydata once: a kill lands in the update, not in imports.
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["raydata.store"])

    def start(p: int) -> multiprocessing.Process:
        proc = ctx.Process(target=recompute_rays, args=(url,), kwargs={"patch_size": p})
        proc.start()
        return proc

    t0 = time.monotonic()
    first = start(2)
    first.join()
    duration = time.monotonic() - t0
    assert first.exitcode == 0 and _rays_patch(url) == {"front": 2, "wrist": 2}
    rng = np.random.default_rng(0)
    shadow = update_module.shadow_path(Path(url))
    mid_update = 0
    sizes = [4, 1, 8, 16, 4, 2, 8, 16]
    for p in sizes:
        before = _rays_patch(url)
        proc = start(p)
        time.sleep(float(rng.uniform(0, duration)))
        proc.kill()
        proc.join()
        mid_update += shadow.exists()
        assert [q for q in validate_store(url) if q.severity == "error"] == [], f"killed on the way to patch {p}"
        after = _rays_patch(url)
        assert after in (before, {"front": p, "wrist": p}), (before, after, p)
        np.testing.assert_array_equal(StoreReader(url).read(fmt.camera_array("front", "rgb"), 0, 160), rgb)
    assert mid_update >= 2, "kills should have landed inside updates"
    done = start(4)
    done.join()
    assert done.exitcode == 0
    assert _rays_patch(url) == {"front": 4, "wrist": 4} and not shadow.exists()
    assert validate_store(url) == []
    assert lock_files(tmp_path) == []


def test_calibration_survives_sigkill_at_any_moment(tmp_path: Path) -> None:
    """`set_camera_geometry` killed at random moments: the camera is uncalibrated or fully calibrated."""
    url = str(tmp_path / "s.zarr")
    _write(url, 2, length=40)
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["raydata.store"])
    K = np.array([[40.0, 0, 23.5], [0, 40.0, 15.5], [0, 0, 1]])
    kwargs = {"intrinsics": K, "cam_from_world": np.eye(4), "distortion": None, "calibration": {"method": "test"}}
    first = ctx.Process(target=set_camera_geometry, args=(str(tmp_path / "probe.zarr"), "raw"), kwargs=kwargs)
    _write(str(tmp_path / "probe.zarr"), 2, length=40)
    t0 = time.monotonic()
    first.start()
    first.join()
    duration = time.monotonic() - t0
    assert first.exitcode == 0
    rng = np.random.default_rng(1)
    for _ in range(5):
        proc = ctx.Process(target=set_camera_geometry, args=(url, "raw"), kwargs=kwargs)
        proc.start()
        time.sleep(float(rng.uniform(0, duration)))
        proc.kill()
        proc.join()
        assert [q for q in validate_store(url) if q.severity == "error"] == []
        r = StoreReader(url)
        if r.cameras["raw"]["calibrated"]:
            assert r.has_array(fmt.camera_array("raw", "rays"))
        else:
            assert not r.has_array(fmt.camera_array("raw", "intrinsics"))
    set_camera_geometry(url, "raw", **kwargs)
    assert StoreReader(url).cameras["raw"]["calibration"] == {"method": "test"} and validate_store(url) == []


def test_failed_geometry_update_leaves_the_store_as_it_was(store_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    _write(store_url, 2)
    before = snapshot(Path(store_url))

    def dies(*args: object) -> None:
        raise RuntimeError("disk full")

    monkeypatch.setattr(update_module, "_fill_rays", dies)
    K = np.array([[40.0, 0, 23.5], [0, 40.0, 15.5], [0, 0, 1]])
    with pytest.raises(RuntimeError):
        set_camera_geometry(store_url, "raw", intrinsics=K, cam_from_world=np.eye(4), distortion=None, calibration={})
    with pytest.raises(RuntimeError):
        recompute_rays(store_url, patch_size=4)
    assert snapshot(Path(store_url)) == before
    assert not update_module.shadow_path(Path(store_url)).exists()
    assert lock_files(Path(store_url).parent) == []


def test_swap_without_rename_exchange_and_its_recovery(store_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Where the kernel cannot exchange, two renames; a kill between them is undone by the next writer."""
    _write(store_url, 2)
    monkeypatch.setattr(update_module, "_exchange", lambda a, b: False)
    recompute_rays(store_url, patch_size=4)
    assert _rays_patch(store_url) == {"front": 4, "wrist": 4}
    assert sorted(p.name for p in Path(store_url).parent.iterdir()) == ["store.zarr"]
    os.rename(store_url, previous_path(Path(store_url)))  # killed after the first rename
    recompute_rays(store_url, patch_size=8)
    assert _rays_patch(store_url) == {"front": 8, "wrist": 8}
    assert validate_store(store_url) == []


def test_geometry_update_through_a_symlinked_store(tmp_path: Path) -> None:
    real = tmp_path / "real.zarr"
    _write(str(real), 1)
    (tmp_path / "link.zarr").symlink_to(real)
    recompute_rays(str(tmp_path / "link.zarr"), patch_size=4)
    assert (tmp_path / "link.zarr").is_symlink() and _rays_patch(str(real)) == {"front": 4, "wrist": 4}
    assert validate_store(str(real)) == []


# -- 5. the writer's public surface and the one place zarr internals are used -------------------------------


def test_zarr_in_the_declared_range() -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    spec = next(Requirement(r) for r in project["dependencies"] if Requirement(r).name == "zarr")
    assert spec.specifier.contains(zarr.__version__), (zarr.__version__, str(spec))


def test_append_then_grow_publishes_the_entry_with_the_shape_write(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    array = zarr.create_array(str(tmp_path / "a.zarr"), shape=(0,), chunks=(8,), dtype="int64")
    append_then_grow(array, 0, 7)
    assert array.shape == (1,) and array[0] == 7

    def dies(self: zarr.Array, shape: tuple[int, ...]) -> None:
        raise RuntimeError("killed before the shape write")

    monkeypatch.setattr(zarr.Array, "resize", dies)
    with pytest.raises(RuntimeError):
        append_then_grow(array, 1, 9)
    reopened = zarr.open_array(str(tmp_path / "a.zarr"), mode="r")
    assert reopened.shape == (1,)  # the entry is not visible...
    monkeypatch.undo()
    reopened = zarr.open_array(str(tmp_path / "a.zarr"), mode="r+")
    reopened.resize((2,))
    assert reopened[1] == 9  # ...although its chunk was written


def test_grow_and_write_and_chunk_writes_replace_files(tmp_path: Path) -> None:
    """Updates link a shadow copy to the store's files: zarr must replace a chunk file, never write into it."""
    a = zarr.create_array(str(tmp_path / "a.zarr"), shape=(0, 2), chunks=(4, 2), dtype="float32")
    b = zarr.create_array(str(tmp_path / "b.zarr"), shape=(3, 1), chunks=(4, 1), dtype="int32")
    grow_and_write([(a, 0, np.ones((5, 2), np.float32)), (b, 3, np.full((2, 1), 4, np.int32))])
    assert a.shape == (5, 2) and b.shape == (5, 1) and b[4, 0] == 4
    chunk = tmp_path / "a.zarr" / "c" / "0" / "0"
    os.link(chunk, tmp_path / "linked")
    a[0:4] = np.full((4, 2), 2, np.float32)
    assert (tmp_path / "linked").read_bytes() != chunk.read_bytes()
    assert os.stat(tmp_path / "linked").st_nlink == 1


def test_zarr_array_internals_only_in_zarr_compat() -> None:
    internals = re.compile(r"_async_array|AsyncArray|update_shape")
    users = sorted(str(p.relative_to(REPO)) for d in ("raydata", "converters") for p in (REPO / d).rglob("*.py")
                   if internals.search(p.read_text()))
    assert users == ["raydata/store/zarr_compat.py"]


def test_public_writer_surface(store_url: str) -> None:
    _write(store_url, 2)
    with StoreWriter(store_url) as writer:
        assert writer.committed_sources() == ["synthetic-0", "synthetic-1"]
        array = writer.ensure_array("data/extra", (2,), np.float32, "lowdim")
        assert array.shape == (writer.num_frames, 2)
        assert writer.ensure_array("data/extra", (2,), np.float32, "lowdim").path == array.path
        with pytest.raises(StoreInputError, match="holds frames of shape"):
            writer.ensure_array("data/extra", (3,), np.float32, "lowdim")
        del writer.root["data/extra"]
    r = StoreReader(store_url)
    start, stop = r.episode_range(1)
    batch = r.frames(start + 2, stop)
    want = synthetic_episode(1).frames
    np.testing.assert_array_equal(batch.action, want.action[2:])
    np.testing.assert_array_equal(batch.cameras["front"].rgb, want.cameras["front"].rgb[2:])
    assert batch.cameras["raw"].intrinsics is None
    np.testing.assert_array_equal(r.load_episode(1).frames.timestamp, want.timestamp)
