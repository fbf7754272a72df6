"""docs/reference/cli.md is the commands' own help: a changed option without a regenerated page fails."""

from __future__ import annotations

from pathlib import Path

from cwbc_cli.reference import cli_reference

PAGE = Path(__file__).resolve().parent.parent / "docs" / "reference" / "cli.md"


def test_the_cli_reference_page_matches_the_commands():
    assert PAGE.read_text(encoding="utf-8") == cli_reference(), (
        "docs/reference/cli.md is out of date: run `python -m cwbc_cli.reference > docs/reference/cli.md`"
    )
