"""The encoder registry is the one list: built-ins and plugins registered alike, listed by --help, their
per-encoder defaults read from their specs, and a plugin that does not import is one line."""

from __future__ import annotations

from importlib import metadata

import pytest
from click.testing import CliRunner

from raydata.cli import main
from raydata.train import registry
from raydata.train.config import EncoderConfig
from raydata.train.errors import ConfigError
from raydata.train.registry import EncoderSpec, get_encoder_spec, list_encoders, register_encoder


@pytest.fixture
def private_registry(monkeypatch: pytest.MonkeyPatch) -> None:
    registry.list_encoders()  # plugins of this install loaded before the copy
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    monkeypatch.setattr(registry, "_PLUGIN_ERRORS", [])


def test_builtins_are_registered_entries() -> None:
    assert list_encoders()[:4] == ["rayvit", "rayvit-cls", "rgb", "campose"]
    assert [get_encoder_spec(n).default_cos_weight for n in ("rayvit", "rayvit-cls", "rgb", "campose")] == \
        [0.01, 0.01, 0.0, 0.01]


def test_default_cos_weight_comes_from_the_spec(private_registry: None) -> None:
    register_encoder("plain-like", EncoderSpec(description="no rays, no cosine loss", default_cos_weight=0.0))
    assert EncoderConfig(name="plain-like").resolved_cos_weight() == 0.0
    assert EncoderConfig(name="plain-like", cos_weight=0.5).resolved_cos_weight() == 0.5
    register_encoder("rgb", EncoderSpec(description="overridden", default_cos_weight=0.3))
    assert EncoderConfig(name="rgb").resolved_cos_weight() == 0.3


def test_help_lists_runtime_encoders(private_registry: None) -> None:
    register_encoder("toy-encoder", EncoderSpec(description="toy"))
    out = CliRunner().invoke(main, ["train", "rayvit", "--help"]).output
    assert "rayvit, rayvit-cls, rgb, campose, toy-encoder" in " ".join(out.split())


def test_broken_plugin_is_one_line(private_registry: None, monkeypatch: pytest.MonkeyPatch) -> None:
    broken = metadata.EntryPoint("broken", "no_such_encoder_package", registry.ENTRY_POINT_GROUP)
    monkeypatch.setattr(registry, "entry_points", lambda group: [broken] if group == registry.ENTRY_POINT_GROUP else [])
    monkeypatch.setattr(registry, "_plugins_loaded", False)
    assert "rayvit" in list_encoders()  # the others still load
    with pytest.raises(ConfigError) as info:
        get_encoder_spec("broken")
    message = str(info.value)
    assert "\n" not in message and message.startswith("encoder 'broken': choose one of rayvit, rayvit-cls, rgb")
    assert message.endswith("encoder plugin 'broken' (entry point raydata.encoders: no_such_encoder_package) does "
                            "not load: ModuleNotFoundError: No module named 'no_such_encoder_package'")
    result = CliRunner().invoke(main, ["train", "rayvit", "--store", "x.zarr", "--encoder", "broken", "--dry-run"])
    assert result.exit_code == 2 and "does not load: ModuleNotFoundError" in result.output
    assert "Traceback" not in result.output
