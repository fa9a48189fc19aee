"""Every config field is settable from a YAML file or ``--set``, type-checked; kept epoch checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner
from train_fixtures import tiny_cfg

from raydata.cli import main
from raydata.train.config import ConfigError, apply_config_file, apply_overrides, preset


def test_dotted_overrides_reach_every_section() -> None:
    cfg = preset("tiny")
    apply_overrides(cfg, ["policy.num_blocks=3", "data.cameras=[a, b]", "optim.betas=[0.8, 0.9]",
                          "run.bf16=true", "encoder.cos_weight=0", "optim.steps=null", "optim.lr=2e-4"])
    assert cfg.policy.num_blocks == 3 and cfg.data.cameras == ["a", "b"] and cfg.optim.betas == (0.8, 0.9)
    assert cfg.run.bf16 is True and cfg.encoder.cos_weight == 0.0 and cfg.optim.steps is None and cfg.optim.lr == 2e-4


def test_cosine_loss_defaults_per_preset() -> None:
    """tiny: one setting (none) for every encoder, so encoders compare on equal losses; paper: the
    paper's recipe (ray encoders 0.01, rgb 0); an explicit weight applies to every encoder alike."""
    for name in ("rgb", "rayvit-cls", "rayvit", "campose"):
        tiny, paper = preset("tiny"), preset("paper")
        tiny.encoder.name = paper.encoder.name = name
        assert tiny.encoder.resolved_cos_weight() == 0.0
        assert paper.encoder.resolved_cos_weight() == (0.0 if name == "rgb" else 0.01)
        paper.encoder.cos_weight = 0.02
        assert paper.encoder.resolved_cos_weight() == 0.02


@pytest.mark.parametrize("item, message", [
    ("policy.num_blocks=four", "expected int"), ("policy.nope=1", "no field 'nope'"), ("nope.x=1", "SECTION.FIELD"),
    ("policy.num_blocks", "SECTION.FIELD=VALUE"), ("optim.betas=[1]", "expected 2 values"),
    ("run.bf16=3", "expected bool"), ("data.cameras=[[", "cannot parse"),
])
def test_bad_override_is_one_clear_line(item: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        apply_overrides(preset("tiny"), [item])


def test_config_file(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("policy:\n  num_blocks: 5\noptim:\n  batch_size: 8\n")
    cfg = preset("tiny")
    apply_config_file(cfg, path)
    assert cfg.policy.num_blocks == 5 and cfg.optim.batch_size == 8
    for text, message in [("- 1\n", "mapping"), ("bogus:\n  a: 1\n", "not a config section"),
                          ("policy: {num_blocks: !!python/object/apply:os.system [true]}\n", "cannot read config file"),
                          ("policy:\n  decoder: 3\n", "expected str")]:
        path.write_text(text)
        with pytest.raises(ConfigError, match=message):
            apply_config_file(preset("tiny"), path)
    path.write_bytes(b"\x00\xff" * 10)
    with pytest.raises(ConfigError, match="UTF-8"):
        apply_config_file(preset("tiny"), path)


@pytest.mark.parametrize("args, message", [
    (["--batch-size", "0"], "batch_size"), (["--steps", "-1"], "optim.steps"), (["--lr", "nan"], "optim.lr"),
    (["--workers", "-3"], "num_workers"), (["--set", "run.keep_epochs=[0]"], "keep_epochs"),
])
def test_bad_numbers_are_refused_before_training(store: str, tmp_path: Path, args: list[str], message: str) -> None:
    res = CliRunner().invoke(main, ["train", "rayvit", "--store", store, "--preset", "tiny", "--out", str(tmp_path),
                                    *args])
    assert res.exit_code in (1, 2) and message in res.output and "Traceback" not in res.output, res.output


def test_cli_config_and_set_in_dry_run(store: str, tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("policy:\n  num_blocks: 3\n")
    res = CliRunner().invoke(main, ["train", "rayvit", "--store", store, "--preset", "tiny", "--config", str(path),
                                    "--set", "policy.num_heads=1", "--keep-epochs", "2,4", "--dry-run", "--json"])
    assert res.exit_code == 0, res.output
    cfg = json.loads(res.stdout[res.stdout.index("{"):])["config"]
    assert cfg["policy"]["num_blocks"] == 3 and cfg["policy"]["num_heads"] == 1 and cfg["run"]["keep_epochs"] == [2, 4]


def test_kept_epoch_checkpoints(store: str, tmp_path: Path) -> None:
    from raydata.train.loop import train

    cfg = tiny_cfg(store, tmp_path / "run", steps=None)
    cfg.optim.steps, cfg.optim.epochs, cfg.optim.batch_size = None, 3, 16   # 48 frames: 3 steps per epoch
    cfg.run.keep_epochs = [1, 3]
    result = train(cfg, progress=False)
    kept = sorted(p.name for p in (tmp_path / "run" / "checkpoints").glob("epoch_*.pt"))
    assert kept == ["epoch_001.pt", "epoch_003.pt"] and result.step == 9
    from raydata.train.checkpoint import load_checkpoint

    assert load_checkpoint(tmp_path / "run" / "checkpoints" / "epoch_001.pt")["step"] == 3
