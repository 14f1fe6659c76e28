"""The doctor's table and command line, without running a scenario."""

from __future__ import annotations

import io

from sonoflow.cli import build_parser
from sonoflow.faults import ScenarioResult, doctor


def test_the_table_puts_targets_in_their_own_column_and_escapes_pipes() -> None:
    row = ScenarioResult(scenario="x", injected="a|b", reaction="came back",
                         figures={"kill→ready max (s)": 0.4, "target restart ≤ 1 s": "pass (max 0.4 s)"})
    bad = ScenarioResult(scenario="y", injected="i", reaction="r", ok=False, problems=["not restarted"])
    table = doctor.render([row, bad], cpu="Some CPU, 2 cores", profile="quick", seconds={"x": 1.25})
    lines = table.splitlines()
    assert lines[0] == "CPU: Some CPU, 2 cores"
    assert "| x | a\\|b | came back | kill→ready max (s): 0.4 | restart ≤ 1 s: pass (max 0.4 s) | ok | 1.2 |" in lines
    assert "| y | i | r |  | - | FAILED: not restarted | 0.0 |" in lines


def test_an_unknown_scenario_is_named_with_the_known_ones(capsys: object) -> None:
    out = io.StringIO()
    assert doctor.main("quick", "no-such", out=out) == 2
    err = capsys.readouterr().err  # type: ignore[attr-defined]
    assert "no scenario 'no-such'" in err and "operator-kill" in err
    assert out.getvalue() == ""


def test_the_doctor_subcommand_parses_profile_and_only() -> None:
    args = build_parser().parse_args(["doctor", "--profile", "full", "--only", "operator-kill"])
    assert (args.profile, args.only) == ("full", "operator-kill")
    assert build_parser().parse_args(["doctor"]).profile == "quick"


def test_only_takes_several_names_and_names_the_unknown_one(capsys: object) -> None:
    assert "commander-kill" in doctor.available()
    out = io.StringIO()
    assert doctor.main("quick", "operator-stop,no-such", out=out) == 2
    err = capsys.readouterr().err  # type: ignore[attr-defined]
    assert "no scenario 'no-such'" in err and "commander-kill" in err
    assert out.getvalue() == ""
