"""The README's quoted outputs are what the commands they quote print (``nima_app/readme_tables.py``).

The drift test runs every quoted command (``nima eval`` and ``nima compare`` with seed 0, about a
minute on two cores) and fails on any difference in words or beyond the last digit that a
processor's floating point can move (``readme_tables.agrees``); ``python -m
nima_app.readme_tables --write`` brings the README up to date.
"""

from __future__ import annotations

import difflib

import pytest

from nima_app import readme_tables
from nima_app.readme_tables import README, ReadmeError, commands, regenerate

CHEAP = "nima synth rec.csv --seed 0 --rate-hz 50"
"""A quick deterministic command for testing the mechanism itself."""


def test_the_readme_blocks_are_what_their_commands_print() -> None:
    text = README.read_text(encoding="utf-8")
    quoted = commands(text)
    assert text.count("<!-- generated:") == len(quoted) == text.count("<!-- end generated -->"), "a marker is unpaired"
    assert any(c.startswith("nima eval") for c in quoted) and any(c.startswith("nima compare") for c in quoted)
    fresh = regenerate(text)
    if not readme_tables.agrees(text, fresh):
        diff = "".join(difflib.unified_diff(text.splitlines(keepends=True), fresh.splitlines(keepends=True),
                                            "README.md", "as the commands print", n=1))
        pytest.fail(f"README.md quotes stale output; run: python -m nima_app.readme_tables --write\n{diff}")


def test_a_block_gets_exactly_the_standard_output_and_the_rest_is_kept() -> None:
    text = f"before\n<!-- generated: {CHEAP} -->\nold\n<!-- end generated -->\nafter\n"
    out = regenerate(text)
    assert out.startswith(f"before\n<!-- generated: {CHEAP} -->\n```text\nwrote ")
    assert out.endswith("```\n<!-- end generated -->\nafter\n")
    assert regenerate(out) == out  # deterministic: the same command prints the same text


@pytest.mark.parametrize("command", ["python -c 1", "nima synth", "nima eval --round-trips-s=-1"])
def test_a_block_whose_command_fails_is_an_error_naming_it(command: str) -> None:
    with pytest.raises(ReadmeError, match="generated block"):
        regenerate(f"<!-- generated: {command} -->\n<!-- end generated -->\n")


def test_check_exits_1_on_drift_and_write_fixes_it(tmp_path, capsys) -> None:
    readme = tmp_path / "README.md"
    readme.write_text(f"<!-- generated: {CHEAP} -->\n```text\nstale\n```\n<!-- end generated -->\n")
    assert readme_tables.main(["--check", "--readme", str(readme)]) == 1
    assert "-stale" in capsys.readouterr().out
    assert readme_tables.main(["--write", "--readme", str(readme)]) == 0
    assert readme_tables.main(["--check", "--readme", str(readme)]) == 0
    assert "stale" not in readme.read_text()
    assert not (tmp_path / "rec.csv").exists()  # the command ran in a scratch folder


def test_a_readme_without_blocks_is_an_error(tmp_path, capsys) -> None:
    readme = tmp_path / "README.md"
    readme.write_text("no blocks\n")
    assert readme_tables.main(["--check", "--readme", str(readme)]) == 2
    assert capsys.readouterr().err.strip() == f"readme_tables: error: {readme}: no generated blocks"


def test_a_number_may_differ_in_its_last_digits_and_nothing_else_may() -> None:
    line = "increment / velocity      3.68      306.9      ≥ 500"
    assert readme_tables.agrees(line, "increment / velocity      3.68      306.6      ≥ 500")  # 0.1 %
    assert readme_tables.agrees(line, "increment / velocity      3.69      306.9      ≥ 500")  # one unit
    assert not readme_tables.agrees(line, "increment / velocity      3.70      306.9      ≥ 500")
    assert not readme_tables.agrees(line, "increment / velocity      3.68      299.0      ≥ 500")  # 2.6 %
    assert not readme_tables.agrees(line, "increment / presence      3.68      306.9      ≥ 500")
    assert not readme_tables.agrees(line, "increment / velocity      3.68      306.9      ≥ 500 mm")
    assert not readme_tables.agrees("stable yes", "stable NO")
    assert readme_tables.agrees("0.000 N", "-0.000 N")
