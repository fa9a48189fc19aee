"""``raydata train rayvit``'s config options are built from the config dataclasses' Flag metadata: each
flag is defined once (beside its field), listed with help, and sets its field exactly as before."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from raydata.cli import main
from raydata.train import config as C


@pytest.fixture
def resolved(monkeypatch: pytest.MonkeyPatch) -> list[C.TrainConfig]:
    """The config the command resolves, caught at validate (nothing is built or trained)."""
    out: list[C.TrainConfig] = []

    def catch(self: C.TrainConfig) -> None:
        out.append(self)
        raise SystemExit(0)

    monkeypatch.setattr(C.TrainConfig, "validate", catch)
    return out


def _run(*args: str) -> object:
    return CliRunner().invoke(main, ["train", "rayvit", "--store", "s.zarr", *args])


def test_every_flag_is_listed_with_help() -> None:
    out = CliRunner().invoke(main, ["train", "rayvit", "--help"]).output
    for _section, name, _hint, spec in C.flags():
        option = spec.option or "--" + name.replace("_", "-")
        assert option in out, option
    text = " ".join(out.split())
    assert "--workers INTEGER DataLoader workers." in text
    assert "--augment / --no-augment Colour jitter." in text
    assert "--cache-budget GB Largest decoded cache" in text
    assert "--encoder ENCODER A registered encoder: rayvit, rayvit-cls, rgb, campose" in text
    assert all(spec.help or spec.kind == "encoder" for *_, spec in C.flags())


def test_flags_set_their_fields(resolved: list[C.TrainConfig]) -> None:
    _run("--preset", "tiny", "--encoder", "rgb", "--workers", "3", "--cache-budget", "1.5", "--split", "val",
         "--no-bf16", "--compile", "--allow-random-init", "--cameras", "a,b", "--keep-epochs", "1,2", "--lr", "0.5",
         "--backbone", "vit_tiny_patch16_224")
    cfg = resolved.pop()
    assert (cfg.encoder.name, cfg.data.num_workers, cfg.data.cache_budget_gb, cfg.data.split) == ("rgb", 3, 1.5, "val")
    assert (cfg.run.bf16, cfg.run.compile, cfg.encoder.allow_random_init) == (False, True, True)
    assert (cfg.data.cameras, cfg.run.keep_epochs, cfg.optim.lr) == (["a", "b"], [1, 2], 0.5)
    assert cfg.encoder.backbone_kwargs == {}  # --backbone drops the tiny sizes
    _run("--cache-budget", "0", "--seed", "0", "--cos-weight", "0")  # zero is a value, not "unset"
    cfg = resolved.pop()
    assert (cfg.data.cache_budget_gb, cfg.optim.seed, cfg.encoder.cos_weight) == (0.0, 0, 0.0)
    _run()
    cfg = resolved.pop()
    assert cfg == _with_store(C.preset("paper"))  # no flag: the preset untouched
    assert cfg.run.bf16 is None and cfg.data.augment is False


def _with_store(cfg: C.TrainConfig) -> C.TrainConfig:
    cfg.data.store = "s.zarr"
    return cfg


@pytest.mark.parametrize("args, steps, epochs", [
    (["--steps", "5"], 5, None), (["--epochs", "3"], None, 3.0), (["--steps", "5", "--epochs", "3"], 5, None),
    ([], None, 50),
])
def test_steps_and_epochs_clear_each_other(resolved: list[C.TrainConfig], args: list[str], steps: int | None,
                                           epochs: float | None) -> None:
    _run(*args)
    cfg = resolved.pop()
    assert (cfg.optim.steps, cfg.optim.epochs) == (steps, epochs)


def test_bad_flag_values_are_usage_errors() -> None:
    for args, words in ((["--keep-epochs", "a,b"], "'--keep-epochs': a,b: expected whole epochs"),
                        (["--cache-budget", "-1"], "-1.0 is not in the range x>=0"),
                        (["--decoder", "x"], "'x' is not one of 'xlstm-large', 'mlstm'")):
        result = _run(*args)
        assert result.exit_code == 2 and words in result.output, result.output
    assert "Missing option '--store'" in CliRunner().invoke(main, ["train", "rayvit"]).output
