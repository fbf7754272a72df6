"""Every numeric table in docs/results/ says which command and which commit made it.

A table counts as numeric when one of its body cells starts with a number (a table of commands
or names is not a result).  Its context is the page's
header (the text before the first ``## `` section) plus its own ``## `` section up to the table;
that context must name the command (a ``**Command`` line) and the commit (a ``**Commit`` line
with a hexadecimal hash in backticks).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

RESULTS = Path(__file__).resolve().parent.parent / "docs" / "results"
COMMIT = re.compile(r"\*\*Commits?:?\*\*.*`[0-9a-f]{7,40}`")
COMMAND = re.compile(r"\*\*Commands?:?\*\*")
NUMBER = re.compile(r"^[~<>≤≥+-]?\s*\d")


def _tables(text: str) -> list[tuple[int, list[str]]]:
    """(first line index, rows) of every Markdown table (outside code fences)."""
    out: list[tuple[int, list[str]]] = []
    lines = text.splitlines()
    fence = False
    i = 0
    while i < len(lines):
        if lines[i].lstrip().startswith("```"):
            fence = not fence
        if not fence and lines[i].startswith("|") and i + 1 < len(lines) and re.match(r"^\|[\s:|-]+\|$", lines[i + 1]):
            j = i
            while j < len(lines) and lines[j].startswith("|"):
                j += 1
            out.append((i, lines[i:j]))
            i = j
            continue
        i += 1
    return out


def problems(path: Path) -> list[str]:
    text = path.read_text()
    lines = text.splitlines()
    first_section = next((k for k, ln in enumerate(lines) if ln.startswith("## ")), len(lines))
    header = "\n".join(lines[:first_section])
    bad = []
    for start, rows in _tables(text):
        body = rows[2:]
        if not any(NUMBER.match(cell.strip(" *")) for row in body for cell in row.split("|")[1:-1]):
            continue
        sec = max((k for k in range(start) if lines[k].startswith("## ")), default=None)
        context = header + "\n" + ("\n".join(lines[sec:start]) if sec is not None else "")
        missing = [what for what, rx in (("command", COMMAND), ("commit", COMMIT)) if not rx.search(context)]
        if missing:
            bad.append(f"{path.name}:{start + 1}: table without its {' and '.join(missing)} ({rows[0][:60]})")
    return bad


def test_the_check_finds_a_table_without_provenance(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("# P\n\n## A\n\n| a | b |\n|---|---:|\n| x | 1.5 |\n")
    assert len(problems(page)) == 1 and "command and commit" in problems(page)[0]
    page.write_text(
        "# P\n\n- **Command:** `cwbc x`\n- **Commit:** `0123abc`\n\n## A\n\n| a | b |\n|---|---:|\n| x | 1.5 |\n"
    )
    assert problems(page) == []
    page.write_text("# P\n\n## A\n\n- **Command:** `cwbc x`\n\n| a | b |\n|---|---|\n| x | y |\n")
    assert problems(page) == []  # not numeric


@pytest.mark.parametrize("path", sorted(RESULTS.glob("*.md")), ids=lambda p: p.name)
def test_every_numeric_results_table_names_its_command_and_commit(path):
    assert problems(path) == []
