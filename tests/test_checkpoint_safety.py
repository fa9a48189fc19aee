"""Checkpoints and weight files never run code: hostile, garbage and foreign files are one line each."""

from __future__ import annotations

import importlib.util
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from train_fixtures import tiny_cfg

from raydata.cli import main
from raydata.train.checkpoint import CheckpointError, load_checkpoint, safe_torch_load, save_checkpoint


class _Payload:
    """Unpickling this creates ``marker``: proof that loading ran code from the file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: D105
        return (open, (str(self.marker), "w"))


def _hostile(path: Path, marker: Path, how: str) -> Path:
    """Hostile files of three kinds: torch.save's zip format, a legacy raw pickle, and a payload
    nested inside an otherwise plausible checkpoint dict."""
    if how == "torch":
        torch.save(_Payload(marker), path)
    elif how == "pickle":
        path.write_bytes(pickle.dumps(_Payload(marker)))
    else:
        torch.save({"format": "raydata-checkpoint", "version": 1, "model": {}, "config": {}, "meta": _Payload(marker)},
                   path)
    return path


def _garbage(path: Path, kind: str) -> Path:
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("not a checkpoint\n")
    elif kind == "truncated":
        torch.save({"model": {"w": torch.ones(1000)}}, path)
        path.write_bytes(path.read_bytes()[:300])
    elif kind == "foreign":  # a valid torch file of plain data that is not ours
        torch.save({"state_dict": {"w": torch.ones(3)}}, path)
    return path


HOSTILE = ["torch", "pickle", "nested"]
GARBAGE = ["empty", "text", "truncated", "foreign"]


@pytest.mark.parametrize("how", HOSTILE)
def test_hostile_file_is_refused_without_running_it(tmp_path: Path, how: str) -> None:
    marker = tmp_path / "pwned"
    path = _hostile(tmp_path / "evil.pt", marker, how)
    for load in (load_checkpoint, safe_torch_load):
        with pytest.raises(CheckpointError, match="evil.pt"):
            load(path)
    assert not marker.exists()


@pytest.mark.parametrize("kind", GARBAGE)
def test_garbage_checkpoint_is_one_line(tmp_path: Path, kind: str) -> None:
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(_garbage(tmp_path / "bad.pt", kind))
    assert "bad.pt" in str(info.value) and "\n" not in str(info.value)


def test_round_trip_keeps_numpy_state_and_embeddings(tmp_path: Path) -> None:
    rng = np.random.RandomState(7)
    payload = {"model": {"w": torch.arange(4.0)}, "config": {"a": [1, 2]}, "step": 3,
               "meta": {"task_embedding": np.ones((2, 5), np.float32), "cameras": ["a"]},
               "rng": {"numpy": rng.get_state(), "torch": torch.get_rng_state()}}
    save_checkpoint(tmp_path / "c.pt", payload)
    back = load_checkpoint(tmp_path / "c.pt")
    np.testing.assert_array_equal(back["meta"]["task_embedding"], np.ones((2, 5), np.float32))
    restored = np.random.RandomState()
    restored.set_state(back["rng"]["numpy"])
    assert restored.randint(0, 10**9) == rng.randint(0, 10**9)
    assert back["step"] == 3 and torch.equal(back["model"]["w"], torch.arange(4.0))


def _one_line_error(output: str, name: str) -> None:
    assert "Traceback" not in output and name in output
    assert sum("error" in line.lower() for line in output.splitlines()) == 1


@pytest.mark.parametrize("how", HOSTILE)
def test_cli_never_runs_a_hostile_checkpoint(store: str, tmp_path: Path, how: str) -> None:
    marker = tmp_path / "pwned"
    evil = _hostile(tmp_path / "evil.pt", marker, how)
    # eval --checkpoint (needs robosuite for the env; the checkpoint is loaded before any env is built)
    if importlib.util.find_spec("robosuite") is not None:
        res = CliRunner().invoke(main, ["eval", "--checkpoint", str(evil), "--episodes", "1", "--device", "cpu"])
        assert res.exit_code == 1, res.output
        _one_line_error(res.output, "evil.pt")
    # train --resume from OUT/checkpoints/last.pt
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    _hostile(out / "checkpoints" / "last.pt", marker, how)
    res = CliRunner().invoke(main, ["train", "rayvit", "--store", store, "--preset", "tiny", "--steps", "1",
                                    "--out", str(out), "--resume", "--device", "cpu"])
    assert res.exit_code == 1, res.output
    _one_line_error(res.output, "last.pt")
    # --weights (backbone state dict)
    res = CliRunner().invoke(main, ["train", "rayvit", "--store", store, "--preset", "tiny", "--steps", "1",
                                    "--out", str(tmp_path / "run2"), "--weights", str(evil), "--dry-run"])
    assert res.exit_code == 1, res.output
    _one_line_error(res.output, "evil.pt")
    assert not marker.exists()


def test_trained_checkpoint_loads_safely_and_resumes(store: str, tmp_path: Path) -> None:
    from raydata.train.loop import train
    from raydata.train.rollout import Policy

    cfg = tiny_cfg(store, tmp_path / "run", steps=2)
    result = train(cfg, progress=False)
    # loads under weights_only=True: everything in it is tensors and plain data
    torch.load(result.checkpoint, map_location="cpu", weights_only=True)
    Policy.load(result.checkpoint, "cpu")
    cfg.optim.steps = 3
    again = train(cfg, resume=True, progress=False)
    assert again.step == 3
