"""Every YAML file a user hands raydata (recipe, calibration file, training config) goes through the
one bounded reader: an alias bomb, deep nesting, a binary file or a Python tag is one clear line."""

from __future__ import annotations

from pathlib import Path

import pytest

from raydata.errors import RaydataError

BOMB = "a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, "
    f"*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}]\n"
    for i in range(8))  # 10^9 leaves once expanded
HOSTILE = {
    "alias bomb": (BOMB, "expands to more than"),
    "deep nesting": ("[" * 150 + "]" * 150 + "\n", "nests more than"),
    "binary": (b"\x00\xff\xfe" * 20, "UTF-8"),
    "python tag": ("a: !!python/object/apply:os.system [true]\n", "cannot read"),
}


def _readers():
    from converters.ros.recipe import load_recipe
    from raydata.calibration_files import load_calibration_file

    yield "recipe", load_recipe
    yield "calibration", load_calibration_file
    try:
        from raydata.train.config import apply_config_file, preset
    except ImportError:  # the trainer's extra is not installed
        return
    yield "config", lambda path: apply_config_file(preset("tiny"), path)


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_every_yaml_input_is_bounded(tmp_path: Path, case: str) -> None:
    content, message = HOSTILE[case]
    path = tmp_path / "input.yaml"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    for name, read in _readers():
        with pytest.raises(RaydataError, match=message) as info:
            read(path)
        assert "input.yaml" in str(info.value) and "\n" not in str(info.value), name
