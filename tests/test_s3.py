"""Stores on object storage, against a real S3 server (moto's server mode on 127.0.0.1; see s3_fixtures.py).

Covers: every store command on s3:// URLs with --storage-option or the AWS environment variables, the
writer lease (conditional PUTs), a writer SIGKILLed mid-run resuming with no lost committed episode,
training from an s3:// store, and one clear line for an unreachable endpoint, missing credentials and
a missing bucket.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import crash_writer
import numpy as np
import pytest
import ros_fixtures as F
from click.testing import CliRunner
from s3_fixtures import S3Server, free_port

from raydata.cli import main
from raydata.errors import StoreError
from raydata.store import StoreReader, StoreWriter, validate_store
from raydata.store import format as fmt
from raydata.store.group import walk_arrays
from raydata.store.objectlock import ObjectLock

TESTS = Path(__file__).parent
CLEAN_AWS = {"AWS_CONFIG_FILE": os.devnull, "AWS_SHARED_CREDENTIALS_FILE": os.devnull,
             "AWS_EC2_METADATA_DISABLED": "true"}


def run(*args: str, env: dict[str, str | None] | None = None):
    return CliRunner().invoke(main, list(args), env=env)


def one_error_line(result) -> str:
    """The CLI's error output: exactly one line, no traceback."""
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1, result.output
    return lines[0]


def _s3fs(server: S3Server):
    import s3fs

    return s3fs.S3FileSystem(**server.storage_options, skip_instance_cache=True)


# -- the server and the lease ---------------------------------------------------------------------


def test_server_honours_conditional_puts(s3_server: S3Server) -> None:
    """The lease rests on If-None-Match / If-Match being enforced; check this server does."""
    fs = _s3fs(s3_server)
    key = s3_server.url("probe").split("/", 3)[3]
    first = fs.call_s3("put_object", Bucket=s3_server.bucket, Key=key, Body=b"1", IfNoneMatch="*")
    with pytest.raises(OSError):
        fs.call_s3("put_object", Bucket=s3_server.bucket, Key=key, Body=b"2", IfNoneMatch="*")
    with pytest.raises(OSError):
        fs.call_s3("put_object", Bucket=s3_server.bucket, Key=key, Body=b"3", IfMatch='"not-the-etag"')
    fs.call_s3("put_object", Bucket=s3_server.bucket, Key=key, Body=b"4", IfMatch=first["ETag"])
    assert fs.cat_file(f"{s3_server.bucket}/{key}") == b"4"


def test_second_writer_on_s3_is_refused(s3_server: S3Server, s3_url: str) -> None:
    so = s3_server.storage_options
    with StoreWriter(s3_url, fps=10, storage_options=so) as writer:
        writer.append_episode(_episode(0))
        with pytest.raises(StoreError, match="another process is writing this store") as err:
            StoreWriter(s3_url, storage_options=so)
        assert "\n" not in str(err.value)
    lock = s3_url.rsplit("/", 1)[0] + "/." + s3_url.rsplit("/", 1)[1] + ".raydata-lock"
    fs = _s3fs(s3_server)
    assert not fs.exists(lock), "a released lease is deleted"
    with StoreWriter(s3_url, storage_options=so) as writer:  # and the next writer gets the store
        assert writer.num_episodes == 1


def test_expired_lease_is_taken_over_and_the_old_holder_stops(s3_server: S3Server, s3_url: str) -> None:
    so = s3_server.storage_options
    stalled = ObjectLock(s3_url, so, ttl=1, renew=False)  # a writer frozen past its lease
    with pytest.raises(StoreError, match="another process is writing"):
        ObjectLock(s3_url, so, ttl=30)
    time.sleep(2.5)  # server clock, 1 s resolution: well past the 1 s lease
    taker = ObjectLock(s3_url, so, ttl=30)
    stalled.renew()  # its If-Match renewal fails: the ETag changed
    with pytest.raises(StoreError, match="lost the write lease"):
        stalled.check()
    stalled.release()  # must not delete the new owner's lease
    with pytest.raises(StoreError, match="another process is writing"):
        ObjectLock(s3_url, so, ttl=30)
    taker.check()
    taker.release()
    ObjectLock(s3_url, so).release()


def test_lease_is_renewed_while_writing(s3_server: S3Server, s3_url: str) -> None:
    so = s3_server.storage_options
    lock = ObjectLock(s3_url, so, ttl=1.5)  # renewed every 0.5 s
    time.sleep(3.0)
    lock.check()
    with pytest.raises(StoreError, match="another process is writing"):
        ObjectLock(s3_url, so, ttl=30)
    lock.release()


def test_other_fsspec_stores_get_the_lease_too() -> None:
    """memory:// has exclusive create but no compare-and-swap: the same lease, best effort."""
    import fsspec

    url = f"memory://lease-test/{time.monotonic_ns()}.zarr"
    with StoreWriter(url, fps=10) as writer:
        writer.append_episode(_episode(0))
        with pytest.raises(StoreError, match="another process is writing this store"):
            StoreWriter(url)
        fs = fsspec.filesystem("memory")
        assert not any("raydata-lock" in p for p in fs.find(url)), "the lease lives beside the store, not in it"
    with StoreWriter(url) as writer:
        assert writer.num_episodes == 1


def test_a_bucket_root_cannot_be_written(s3_server: S3Server) -> None:
    _s3fs(s3_server).mkdir("empty-bucket")
    with pytest.raises(StoreError, match="bucket's root"):
        StoreWriter("s3://empty-bucket", storage_options=s3_server.storage_options)
    assert _s3fs(s3_server).ls("empty-bucket") == []


# -- the commit order on S3 --------------------------------------------------------------------------


class _AccessLog(logging.Handler):
    """The server's own access log (werkzeug): one line per HTTP request, in the order answered."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.requests: list[tuple[str, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        m = re.search(r'"([A-Z]+) (\S+) HTTP', record.getMessage())
        if m:
            self.requests.append((m.group(1), m.group(2)))


def test_an_episode_is_committed_by_its_last_put(s3_server: S3Server, s3_url: str) -> None:
    """Every object is one PutObject (no multipart), and `meta/episode_ends/zarr.json` is the last
    write of an episode: before it lands, no reader sees the episode; after it, all of its data is there."""
    so = s3_server.storage_options
    log, werkzeug = _AccessLog(), logging.getLogger("werkzeug")
    with StoreWriter(s3_url, fps=10, storage_options=so) as writer:
        writer.append_episode(_episode(0))
        werkzeug.addHandler(log)
        werkzeug.setLevel(logging.INFO)
        try:
            writer.append_episode(_episode(1))
        finally:
            werkzeug.setLevel(logging.ERROR)
            werkzeug.removeHandler(log)
    prefix = "/" + s3_url.removeprefix("s3://")
    writes = [(method, path.split("?")[0]) for method, path in log.requests
              if method in ("PUT", "POST", "DELETE") and path.startswith(prefix + "/")]
    assert writes, log.requests
    assert all(method == "PUT" for method, _ in writes), writes  # one request per object, never multipart
    assert writes[-1][1] == prefix + "/meta/episode_ends/zarr.json", writes[-3:]
    assert sum(path == prefix + "/meta/episode_ends/zarr.json" for _, path in writes) == 1
    data = [i for i, (_, path) in enumerate(writes) if path.startswith(prefix + "/data/")]
    assert data and max(data) < len(writes) - 1
    assert StoreReader(s3_url, so).num_episodes == 2


# -- commands on s3:// stores ------------------------------------------------------------------------


def _episode(i: int):
    from store_fixtures import synthetic_episode

    return synthetic_episode(i, length=12)


def _assert_same_store(a: StoreReader, b: StoreReader) -> None:
    assert a.num_episodes == b.num_episodes and a.episode_sources == b.episode_sources
    paths = sorted(x.path for x in walk_arrays(a.root))
    assert paths == sorted(x.path for x in walk_arrays(b.root))
    for path in paths:
        if path.startswith("data/"):
            np.testing.assert_array_equal(a.read(path, 0, a.num_frames), b.read(path, 0, b.num_frames), err_msg=path)


def test_convert_info_validate_rays_on_s3(s3_server: S3Server, s3_url: str, tmp_path: Path) -> None:
    recs = [F.write_recording("ros2_mcap", tmp_path, "a"), F.write_recording("ros1_bag", tmp_path, "b")]
    so = s3_server.cli_options
    res = run("convert", *map(str, recs), "-o", s3_url, "--size", "32x32", *so, "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout[res.stdout.index("{"):])["converted"] == 2
    local = str(tmp_path / "local.zarr")
    assert run("convert", *map(str, recs), "-o", local, "--size", "32x32").exit_code == 0
    remote = StoreReader(s3_url, s3_server.storage_options)
    _assert_same_store(remote, StoreReader(local))

    res = run("convert", *map(str, recs), "-o", s3_url, "--size", "32x32", *so, "--json")  # resume: nothing to do
    assert res.exit_code == 0 and json.loads(res.stdout[res.stdout.index("{"):])["skipped"] == 2

    res = run("info", s3_url, *so, "--json")
    assert res.exit_code == 0, res.output
    described = json.loads(res.stdout)
    assert described["episodes"] == 2 and described["bytes_stored"] > 0
    res = run("validate", s3_url, *so)
    assert res.exit_code == 0 and "valid" in res.output, res.output

    rays_before = remote.read(fmt.camera_array("wrist", "rays"), 0, remote.num_frames)
    res = run("rays", s3_url, "--patch-size", "8", *so, "--json")
    assert res.exit_code == 0, res.output
    after = StoreReader(s3_url, s3_server.storage_options)
    assert after.cameras["wrist"]["patch_size"] == 8
    assert after.read(fmt.camera_array("wrist", "rays"), 0, after.num_frames).shape[1:3] == (4, 4)
    assert rays_before.shape[1:3] == (2, 2)
    assert run("validate", s3_url, *so).exit_code == 0


def test_a_failed_conversion_leaves_nothing_in_the_bucket(s3_server: S3Server, s3_url: str, tmp_path: Path) -> None:
    rec = F.write_recording("ros2_mcap", tmp_path)  # lists fine; converting it fails: no such camera
    res = run("convert", str(rec), "-o", s3_url, "--cameras", "nope", *s3_server.cli_options, "--json")
    assert res.exit_code == 1 and "Traceback" not in res.output, res.output
    assert json.loads(res.stdout[res.stdout.index("{"):])["failed"] == 1
    prefix = s3_url.removeprefix("s3://").rsplit("/", 1)[0]
    fs = _s3fs(s3_server)
    assert fs.find(prefix) == [], "neither the empty store nor the lease object may stay behind"


def test_aws_environment_variables_reach_the_store(s3_server: S3Server, s3_url: str) -> None:
    with StoreWriter(s3_url, fps=10, storage_options=s3_server.storage_options) as writer:
        writer.append_episode(_episode(0))
    env = {k: None for k in os.environ if k.startswith("AWS_")}
    env.update({k: v for k, v in s3_server.env.items() if k.startswith("AWS_")})
    res = run("info", s3_url, "--json", env=env)  # no --storage-option at all
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["episodes"] == 1


def test_train_a_few_steps_from_an_s3_store(s3_server: S3Server, s3_url: str, tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from raydata.train.synthetic import make_store

    local = make_store(tmp_path / "train.zarr", episodes=2, frames=24, size=32)
    fs = _s3fs(s3_server)
    fs.put(str(local), s3_url.removeprefix("s3://"), recursive=True)
    out = tmp_path / "run"
    # Streaming (no decoded cache), in two DataLoader worker processes that each reopen the store on S3.
    res = run("train", "rayvit", "--store", s3_url, "--preset", "tiny", "--steps", "3", "--batch-size", "8",
              "--workers", "2", "--cache", "off", "--device", "cpu", "--out", str(out), *s3_server.cli_options,
              "--json",
              env={"OMP_NUM_THREADS": "1"})
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout[res.stdout.index("{"):])
    assert summary["step"] == 3 and np.isfinite(summary["final_loss"])
    saved = (out / "config.json").read_text()
    assert "testing-secret" not in saved and "testing-key" not in saved, "credentials must not be written to disk"
    assert json.loads(saved)["data"]["storage_options"]["endpoint_url"] == s3_server.endpoint


@pytest.mark.slow
def test_killed_writer_on_s3_resumes_without_losing_committed_episodes(s3_server: S3Server, s3_url: str) -> None:
    """A writer process SIGKILLed at random moments; each rerun takes the dead writer's lease at once
    (same machine, process gone), drops the uncommitted tail and carries on."""
    from store_fixtures import synthetic_episode

    env = {**s3_server.env, "PYTHONPATH": f"{TESTS}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "OMP_NUM_THREADS": "1"}
    rng = np.random.default_rng(1)
    so = s3_server.storage_options
    previous = 0
    total = 200
    for _ in range(3):
        proc = crash_writer.ForkedWriter(s3_url, total, env)  # forked from a server that imported raydata once
        line = proc.readline().strip()
        assert line == b"opened"
        # Kill within the next episode or two after a commit: seconds per episode vary with the load.
        for _ in range(int(rng.integers(1, 3))):
            assert proc.readline().startswith(b"committed")
        time.sleep(float(rng.uniform(0.0, 1.5)))
        proc.kill()
        problems = [p for p in validate_store(s3_url, so) if p.severity == "error"]
        assert problems == [], problems
        reader = StoreReader(s3_url, so)
        assert reader.num_episodes >= previous
        assert reader.episode_sources == [f"synthetic-{i}" for i in range(reader.num_episodes)]
        if reader.num_episodes:
            last = reader.num_episodes - 1
            np.testing.assert_array_equal(reader.load_episode(last).frames.cameras["front"].rgb,
                                          synthetic_episode(last, length=40).frames.cameras["front"].rgb)
        previous = reader.num_episodes
    assert 0 < previous < total, "kills should have landed mid-run"
    done = subprocess.run([sys.executable, str(TESTS / "crash_writer.py"), s3_url, str(previous + 2)], env=env,
                          capture_output=True, timeout=300)
    assert done.returncode == 0, done.stderr.decode()
    reader = StoreReader(s3_url, so)
    assert reader.episode_sources == [f"synthetic-{i}" for i in range(previous + 2)]  # none lost, none twice
    assert validate_store(s3_url, so) == []


@pytest.mark.slow
def test_killed_convert_into_s3_resumes_to_the_uninterrupted_result(s3_server: S3Server, s3_url: str,
                                                                    tmp_path: Path) -> None:
    """`raydata convert` SIGKILLed once an episode is committed; the rerun gives the same store as a
    conversion that was never interrupted."""
    recs = [str(F.write_recording("ros2_mcap", tmp_path, f"rec{i}")) for i in range(6)]
    args = [*recs, "--size", "32x32"]
    so = s3_server.storage_options
    env = {**s3_server.env, "OMP_NUM_THREADS": "1"}  # endpoint and credentials from the AWS variables
    proc = subprocess.Popen([sys.executable, "-m", "raydata", "convert", *args, "-o", s3_url], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    committed = 0
    while committed < 1 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
        with contextlib.suppress(StoreError):  # not created yet
            committed = StoreReader(s3_url, so).num_episodes
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed = StoreReader(s3_url, so)
    assert 1 <= killed.num_episodes < len(recs), "the kill should land mid-run"
    assert [p for p in validate_store(s3_url, so) if p.severity == "error"] == []
    done = subprocess.run([sys.executable, "-m", "raydata", "convert", *args, "-o", s3_url, "--json"], env=env,
                          capture_output=True, timeout=300)
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    report = json.loads(done.stdout[done.stdout.index(b"{"):])
    assert report["skipped"] == killed.num_episodes and report["converted"] == len(recs) - killed.num_episodes
    local = str(tmp_path / "local.zarr")
    assert run("convert", *args, "-o", local).exit_code == 0
    _assert_same_store(StoreReader(s3_url, so), StoreReader(local))
    assert validate_store(s3_url, so) == []


# -- bad input: one line, quickly ----------------------------------------------------------------------


def test_unreachable_endpoint_is_one_line_and_quick(s3_server: S3Server, s3_url: str, tmp_path: Path) -> None:
    closed = f"http://127.0.0.1:{free_port()}"
    opts = ["--storage-option", f"endpoint_url={closed}", "--storage-option", "key=k", "--storage-option", "secret=s"]
    for args in (["info", s3_url], ["validate", s3_url], ["rays", s3_url],
                 ["convert", str(F.write_recording("ros2_mcap", tmp_path)), "-o", s3_url]):
        start = time.monotonic()
        res = run(*args, *opts)
        if args[0] == "validate":  # one line per problem, then its count
            assert res.exit_code == 1 and "Traceback" not in res.output, res.output
            line = next(line for line in res.output.splitlines() if line.strip())
        else:
            line = one_error_line(res)
        assert time.monotonic() - start < 20, args
        assert "cannot reach the object store" in line and closed in line, line


def test_missing_credentials_is_one_line(s3_server: S3Server, s3_url: str) -> None:
    env = {k: None for k in os.environ if k.startswith("AWS_")}
    env.update(CLEAN_AWS)
    line = one_error_line(run("info", s3_url, "--storage-option", f"endpoint_url={s3_server.endpoint}", env=env))
    assert "no credentials" in line and "AWS_ACCESS_KEY_ID" in line, line


def test_missing_bucket_is_one_line(s3_server: S3Server, tmp_path: Path) -> None:
    url = "s3://no-such-bucket-here/x.zarr"
    for args in (["info", url], ["convert", str(F.write_recording("ros2_mcap", tmp_path)), "-o", url],
                 ["sim", "collect", "Lift", "--episodes", "1", "-o", url]):  # before the simulator loads
        line = one_error_line(run(*args, *s3_server.cli_options))
        assert "bucket 'no-such-bucket-here' does not exist" in line, line


def test_without_s3fs_the_line_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "s3fs", None)  # as if not installed: importing it fails
    line = one_error_line(run("info", "s3://some-bucket/never-checked.zarr"))
    assert "pip install '.[s3]'" in line, line


def test_bad_storage_option_is_a_usage_error() -> None:
    res = run("info", "s3://b/x.zarr", "--storage-option", "endpoint_url")
    assert res.exit_code == 2 and "expected KEY=VALUE" in res.output
