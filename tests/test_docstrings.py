"""The docstring examples of the library run (pytest collects no module's doctests), and the entry
points' docstrings name options and fields that exist."""

from __future__ import annotations

import doctest
import importlib
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _modules_with_examples() -> list[str]:
    """Every library module whose source holds a ``>>>`` example: a new one is tested without a list to edit."""
    names = []
    for package in ("raydata", "converters"):
        for path in sorted((REPO / package).rglob("*.py")):
            if ">>> " in path.read_text():
                parts = path.relative_to(REPO).with_suffix("").parts
                names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


@pytest.mark.parametrize("name", _modules_with_examples())
def test_docstring_examples_run(name: str) -> None:
    import fsspec

    memory = fsspec.filesystem("memory")
    before = set(memory.store)
    try:
        module = importlib.import_module(name)
        result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    finally:  # the examples' in-memory stores, so a second run starts from nothing again
        for key in set(memory.store) - before:
            memory.store.pop(key, None)
    assert result.failed == 0, f"{name}: {result.failed} of {result.attempted} examples failed (output above)"


ENTRY_POINTS = ["raydata.store.reader:StoreReader", "converters.base:Converter", "converters.ros:RosConverter",
                "converters.robosuite:RobosuiteConverter", "converters.lerobot:LeRobotConverter"]


@pytest.mark.parametrize("spec", ENTRY_POINTS)
def test_entry_points_document_errors_and_an_example(spec: str) -> None:
    module, name = spec.split(":")
    doc = getattr(importlib.import_module(module), name).__doc__ or ""
    assert ("Raises:" in doc or "Errors:" in doc) and "Example" in doc, f"{spec}: no errors or example section"


def test_config_section_docstrings_name_real_flags_and_fields() -> None:
    """A renamed CLI option or config field cannot leave a section's docstring pointing at nothing."""
    from raydata.cli.train_cmd import rayvit_cmd
    from raydata.train import config as C

    flags = {opt for p in rayvit_cmd.params for opt in (*p.opts, *p.secondary_opts) if opt.startswith("--")}
    for name, cls in {**C._SECTIONS, "train": C.TrainConfig}.items():
        doc = cls.__doc__ or ""
        assert doc and ("--set" in doc or cls is C.TrainConfig), f"{name}: no docstring naming --set"
        named = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", doc))
        assert named and named <= flags, f"{cls.__name__} names options rayvit does not have: {named - flags}"
        for section, field in re.findall(r"--set ([a-z]+)\.([a-z_]+)=", doc):  # the examples, not SECTION.FIELD
            assert section in C._SECTIONS and field in C._field_hints(section), f"{cls.__name__}: {section}.{field}"
        if cls is not C.TrainConfig:
            assert f"--set {name}." in doc, f"{cls.__name__}: the --set prefix is not {name}."
