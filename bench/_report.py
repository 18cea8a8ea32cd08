"""How a benchmark writes its Markdown summary beside its JSON: the lines that name the command and the data,
then one table."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path


def write_markdown(out: Path, intro: list[str], columns: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    """Write ``out`` with the suffix .md: ``intro``, then the table (the first column names a row, the others are
    numbers, right-aligned); returns the text, for the benchmark to print."""
    lines = [*intro, "| " + " | ".join(columns) + " |", "|---|" + "---:|" * (len(columns) - 1)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    text = "\n".join(lines)
    out.with_suffix(".md").write_text(text + "\n")
    return text
