"""Bad command-line values are usage errors (exit 2, one message) before anything runs or is written.

One parser for comma-separated name lists (``--cameras a,b``) and one for counts serve every command;
these tests go through the real commands, so a command that parses by hand again fails here.
"""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from raydata.cli import main


def _usage_error(tmp_path, *args: str) -> str:
    result = CliRunner().invoke(main, list(args))
    assert result.exit_code == 2, (result.exit_code, result.output)
    assert "Traceback" not in result.output
    assert not any(tmp_path.iterdir()), "a rejected command wrote something"
    return result.output


@pytest.mark.parametrize("args, message", [
    (["sim", "collect", "Lift", "--episodes", "-1"], "--episodes"),
    (["sim", "collect", "Lift", "--episodes", "0"], "--episodes"),
    (["sim", "collect", "Lift", "--max-attempts", "0"], "--max-attempts"),
    (["sim", "collect", "Lift", "--patch-size", "-4"], "--patch-size"),
    (["sim", "collect", "Lift", "--cameras", "agentview,,sideview"], "empty name"),
    (["sim", "collect", "Lift", "--cameras", "agentview,agentview"], "listed twice"),
    (["sim", "collect", "Lift", "--perturb", "--azimuth", "-5"], "--azimuth"),
    (["sim", "collect", "Lift", "--perturb", "--distance", "inf"], "--distance"),
    (["demo", "--episodes", "-1"], "--episodes"),
    (["convert", "x.mcap", "--workers", "0"], "--workers"),
    (["convert", "x.mcap", "--workers", "-3"], "--workers"),
    (["convert", "x.mcap", "--cameras", ",front"], "empty name"),
    (["eval", "--expert", "--episodes", "0"], "--episodes"),
    (["eval", "--expert", "--conditions", "default,default"], "listed twice"),
    (["calibrate", "--board", "circles", "--cols", "0", "--rows", "5", "--spacing", "0.04"], "--cols"),
    (["calibrate", "--board", "circles", "--cols", "7", "--rows", "5", "--spacing", "nan"], "--spacing"),
    (["calibrate", "--board", "circles", "--cols", "7", "--rows", "5", "--spacing", "-0.04"], "--spacing"),
    (["calibrate", "--apriltag", "--max-rms", "0"], "--max-rms"),
    (["calibrate", "--apriltag", "--stride", "0"], "--stride"),
    (["rays", "s.zarr", "--camera", "a", "--camera", "b,a"], "listed twice"),
])
def test_bad_values_are_usage_errors_before_anything_runs(tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    out = [*args, "-o", str(tmp_path / "out")] if args[:2] == ["sim", "collect"] or args[0] == "convert" else args
    assert message in _usage_error(tmp_path, *out)


def test_comma_lists_and_repeats_mean_the_same() -> None:
    import click

    from raydata.cli.common import NAMES, joined_names

    @click.command()
    @click.option("--cameras", "--camera", "cameras", type=NAMES, multiple=True, callback=joined_names)
    def show(cameras: list[str] | None) -> None:
        click.echo(",".join(cameras or ["none"]))

    runner = CliRunner()
    assert runner.invoke(show, ["--cameras", " a, b ,c"]).output.strip() == "a,b,c"
    assert runner.invoke(show, ["--camera", "a", "--camera", "b,c"]).output.strip() == "a,b,c"
    assert runner.invoke(show, []).output.strip() == "none"
