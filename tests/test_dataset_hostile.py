"""Hostile dataset manifests: a ``dataset.json`` never makes raydata write (or, without the opt-in,
read) outside its dataset, its schema is checked once when read, and a failed edit leaves no output."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from click.testing import CliRunner, Result

from raydata.cli import main
from raydata.dataset import (
    ALLOW_EXTERNAL_ENV,
    DatasetError,
    build_manifest,
    filter_episodes,
    merge,
    open_store,
    outside_dataset,
    read_manifest,
    shard_entry,
)
from raydata.store import StoreReader
from raydata.train.synthetic import make_store


@pytest.fixture(autouse=True)
def no_opt_in(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """No test inherits the opt-in (``--allow-external-shards`` sets it in this process's environment)."""
    monkeypatch.delenv(ALLOW_EXTERNAL_ENV, raising=False)
    yield
    os.environ.pop(ALLOW_EXTERNAL_ENV, None)


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One small calibrated store (3 episodes), copied by each test into its own layout."""
    return Path(make_store(tmp_path_factory.mktemp("base") / "s.zarr", episodes=3, frames=4, size=16, patch_size=8,
                           cameras=("agentview",)))


def snapshot(root: Path) -> dict[str, tuple[str, int]]:
    """Every file under ``root`` (symlinks not followed): content hash and mtime, to prove nothing changed."""
    out = {}
    for dirpath, _, files in os.walk(root):
        for name in files:
            p = Path(dirpath) / name
            out[str(p.relative_to(root))] = (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
    return out


def error_lines(result: Result) -> list[str]:
    return [line for line in result.output.splitlines() if line.strip()]


def run(*args: str) -> Result:
    return CliRunner().invoke(main, list(args))


def hostile_dataset(tmp_path: Path, base: Path, form: str) -> tuple[Path, Path, str]:
    """A dataset ``ds/`` whose own shard is fine and whose second entry, in path form ``form``,
    resolves to ``victim.zarr`` beside it; returns (dataset, victim, the hostile entry's path)."""
    ds, victim = tmp_path / "ds", tmp_path / "victim.zarr"
    shutil.copytree(base, ds / "shards" / "own.zarr")
    shutil.copytree(base, victim)
    path = {"dotdot": "../victim.zarr", "absolute": str(victim), "symlink": "shards/link.zarr"}[form]
    if form == "symlink":
        (ds / "shards" / "link.zarr").symlink_to(victim, target_is_directory=True)
    own, other = StoreReader(str(ds / "shards" / "own.zarr")), StoreReader(str(victim))
    manifest = build_manifest([shard_entry(own, "shards/own.zarr"), shard_entry(other, path)])
    (ds / "dataset.json").write_text(json.dumps(manifest))
    return ds, victim, path


FORMS = ["dotdot", "absolute", "symlink"]
COMMANDS = {
    "rays": lambda ds, out: ["rays", ds, "--patch-size", "4"],
    "rays-opted-in": lambda ds, out: ["--allow-external-shards", "rays", ds, "--patch-size", "4"],
    "merge": lambda ds, out: ["merge", ds, "-o", out],
    "split": lambda ds, out: ["split", ds, "--val", "0.5"],
    "filter": lambda ds, out: ["filter", ds, "--episodes", "0", "-o", out],
    "info": lambda ds, out: ["info", ds],
    "validate": lambda ds, out: ["validate", ds],
}


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("command", list(COMMANDS))
def test_a_manifest_entry_outside_the_dataset_is_refused(base: Path, tmp_path: Path, form: str, command: str) -> None:
    ds, victim, path = hostile_dataset(tmp_path, base, form)
    out = tmp_path / "out"
    before, before_ds = snapshot(victim), snapshot(ds)
    result = run(*COMMANDS[command](str(ds), str(out)))
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    lines = error_lines(result)
    if command == "validate":
        lines = [line for line in lines if line.startswith("error")]  # then the count of errors
    assert len(lines) == 1, result.output
    assert repr(path) in lines[0] or path in lines[0]
    want = "refusing to write shard" if command.startswith("rays") else "resolves outside the dataset"
    assert want in lines[0], lines[0]
    assert snapshot(victim) == before and snapshot(ds) == before_ds
    assert not out.exists()


def test_opt_in_reads_outside_shards_and_never_writes_them(base: Path, tmp_path: Path) -> None:
    ds, victim, _ = hostile_dataset(tmp_path, base, "dotdot")
    before = snapshot(victim)
    assert open_store(str(ds), allow_external=True).num_episodes == 6
    info = run("--allow-external-shards", "info", str(ds), "--json")
    assert info.exit_code == 0 and json.loads(info.output)["episodes"] == 6, info.output
    assert snapshot(victim) == before


def test_a_merged_dataset_never_writes_through_to_its_inputs(base: Path, tmp_path: Path) -> None:
    """Merge and filter reference their inputs read-only: reading needs the opt-in where the inputs
    lie outside; `rays` refuses them even then (inside the dataset too) and leaves them unchanged."""
    a = tmp_path / "a.zarr"
    shutil.copytree(base, a)
    merge([str(a)], str(tmp_path / "m"))
    filter_episodes(str(a), str(tmp_path / "f"), episodes=[0, 2])
    before = snapshot(a)
    for ds in ("m", "f"):
        assert read_manifest(str(tmp_path / ds))["shards"][0]["reference"] is True
        with pytest.raises(DatasetError, match="resolves outside the dataset"):
            open_store(str(tmp_path / ds))
        for args in (["rays", str(tmp_path / ds)], ["--allow-external-shards", "rays", str(tmp_path / ds)]):
            result = run(*args)
            assert result.exit_code == 1 and "refusing to write shard '../a.zarr'" in result.output, result.output
            os.environ.pop(ALLOW_EXTERNAL_ENV, None)
    split = run("--allow-external-shards", "split", str(tmp_path / "m"), "--val", "0.5")
    assert split.exit_code == 0, split.output
    assert snapshot(a) == before
    # A reference inside the dataset folder is just as read-only.
    nested = tmp_path / "n"
    shutil.copytree(base, nested / "in.zarr")
    entry = {**shard_entry(StoreReader(str(nested / "in.zarr")), "in.zarr"), "reference": True}
    (nested / "dataset.json").write_text(json.dumps(build_manifest([entry])))
    inner = snapshot(nested / "in.zarr")
    assert open_store(str(nested)).num_episodes == 3
    result = run("rays", str(nested), "--patch-size", "4")
    assert result.exit_code == 1 and "read-only reference" in result.output
    assert snapshot(nested / "in.zarr") == inner


def test_object_store_entries_stay_under_the_dataset_prefix() -> None:
    root = "s3://bucket/data/ds"
    assert outside_dataset(root, "shards/a.zarr") is None
    assert outside_dataset(root + "/", "shards/../shards/a.zarr") is None
    assert outside_dataset(root, "s3://bucket/data/ds/shards/a.zarr") is None
    for path in ("../other.zarr", "shards/../../ds2/x.zarr", "s3://bucket/data/ds2/a.zarr", "s3://other/ds/a.zarr",
                 "/etc/x.zarr", ".", "shards/.."):
        assert outside_dataset(root, path) is not None, path


BAD_MANIFESTS = {
    "shard listed twice": (lambda e: [e, dict(e)], "shards[1].path: 'shards/own.zarr' is the same store as shards[0]"),
    "same shard spelt twice": (lambda e: [e, {**e, "path": "shards/./own.zarr"}], "shards[1].path"),
    "episode selected twice": (lambda e: [{**e, "select": [0, 1, 0]}], "shards[0].select[2]: episode 0 is listed"),
    "negative selection": (lambda e: [{**e, "select": [-1, 0]}], "shards[0].select[0]: -1 is not an episode number"),
    "selection past the shard": (lambda e: [{**e, "select": [3]}], "shards[0].select[0]: 3 is not an episode number"),
    "non-integer selection": (lambda e: [{**e, "select": ["a"]}], "shards[0].select[0]: 'a' is not an episode number"),
    "fractional selection": (lambda e: [{**e, "select": [1.5]}], "shards[0].select[0]: 1.5"),
    "selection not a list": (lambda e: [{**e, "select": 3}], "shards[0].select: must be a list"),
    "val twice": (lambda e: [{**e, "val": [1, 1]}], "shards[0].val[1]: episode 1 is listed twice"),
    "no shards": (lambda e: [], "shards: is empty"),
    "episodes not a count": (lambda e: [{**e, "episodes": "3"}], "shards[0].episodes: must be a non-negative integer"),
    "episodes negative": (lambda e: [{**e, "episodes": -1}], "shards[0].episodes"),
    "path not a string": (lambda e: [{**e, "path": 7}], "shards[0].path: must be a non-empty string"),
}


@pytest.mark.parametrize("case", list(BAD_MANIFESTS))
def test_manifest_schema_is_checked_once_in_one_line(base: Path, tmp_path: Path, case: str) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(base, ds / "shards" / "own.zarr")
    entry = shard_entry(StoreReader(str(ds / "shards" / "own.zarr")), "shards/own.zarr")
    shards, message = BAD_MANIFESTS[case]
    manifest = {**build_manifest([entry]), "shards": shards(entry)}
    (ds / "dataset.json").write_text(json.dumps(manifest))
    where = str(ds / "dataset.json")
    with pytest.raises(DatasetError) as exc:
        open_store(str(ds))  # what the loader and training open
    assert str(exc.value).startswith(f"{where}: ") and message in str(exc.value)
    for args in (["info", str(ds)], ["validate", str(ds)]):
        result = run(*args)
        assert result.exit_code == 1 and "Traceback" not in result.output, result.output
        first = [line for line in error_lines(result) if line.startswith("error")][0]
        assert where in first and message in first, first


def test_filter_of_an_absolute_dataset_into_a_relative_output(base: Path, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(base, ds / "shards" / "own.zarr")
    own = shard_entry(StoreReader(str(ds / "shards" / "own.zarr")), "shards/own.zarr")
    (ds / "dataset.json").write_text(json.dumps(build_manifest([own])))
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    result = run("filter", str(ds), "--episodes", "0,2", "-o", "picked", "--json")
    assert result.exit_code == 0, result.output
    picked = open_store(str(work / "picked"), allow_external=True)
    assert picked.episode_sources == ["synthetic-0", "synthetic-2"]
    assert read_manifest("picked")["episodes"] == 2


def test_a_failed_edit_leaves_no_output(base: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    a = tmp_path / "a.zarr"
    shutil.copytree(base, a)
    assert run("filter", str(a), "--task", "nope", "-o", str(tmp_path / "f")).exit_code == 1
    assert run("filter", str(a), "--episodes", "7", "-o", str(tmp_path / "f")).exit_code == 1
    assert not (tmp_path / "f").exists()

    def full_disk(*args: object) -> None:
        raise OSError(28, "No space left on device", str(tmp_path / "m" / "dataset.json"))

    monkeypatch.setattr(os, "replace", full_disk)
    for args in (["merge", str(a), "-o", str(tmp_path / "m" / "deep")],
                 ["filter", str(a), "--episodes", "0", "-o", str(tmp_path / "m" / "deep")]):
        result = run(*args)
        assert result.exit_code == 1 and "No space left" in result.output, result.output
        assert not (tmp_path / "m").exists()


def test_a_conversion_resumes_only_its_own_shards(base: Path, recordings: list[Path], tmp_path: Path) -> None:
    """A rerun of `convert` into a dataset retries a recorded shard's missing sources in that shard:
    never through a symlink out of the dataset (shard or ``shards/`` itself)."""
    from dataset_fixtures import SIZE

    from converters import ConvertOptions
    from raydata.convert import convert, plan_sources
    from raydata.errors import ConversionError

    options = ConvertOptions(size=SIZE)
    source = plan_sources(recordings[:1], options).sources[0].id
    ds, victim, path = hostile_dataset(tmp_path, base, "symlink")
    manifest = json.loads((ds / "dataset.json").read_text())
    manifest["shards"][1].update(sources=[source], missing=[source])
    (ds / "dataset.json").write_text(json.dumps(manifest))
    before = snapshot(victim)
    summary = convert(recordings[:1], str(ds), options, workers=2)
    assert [r.status for r in summary.results] == ["skipped"]
    assert snapshot(victim) == before

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (tmp_path / "ds2").mkdir()
    (tmp_path / "ds2" / "shards").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(ConversionError, match="shards/ resolves outside the dataset"):
        convert(recordings[:1], str(tmp_path / "ds2"), options, workers=2)
    assert not any(elsewhere.iterdir())
