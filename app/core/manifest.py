"""Reading manifest CSV files: a header row naming the columns, one record per line.

One reader for every such file (``panoloc ingest``'s manifest.csv, the evaluation's
panoramas.csv and queries.csv); each caller then parses the columns of its own format. What
they share is written here once: UTF-8 with or without a byte-order mark, lines starting with
``#`` are comments, names and values are stripped, a column may be known by several names
(aliases), and every error names the file (and the line and column where there is one).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from app.exceptions import InvalidInputError


@dataclass(frozen=True)
class ManifestRows:
    path: Path
    #: Column names of the header, stripped.
    columns: list[str]
    #: ``(line, row)``: the row's number (the header is line 1) and its stripped values by
    #: column name; a column the row lacks is ``""``.
    rows: list[tuple[int, dict[str, str]]]
    #: The comment lines, stripped (``#`` included).
    comments: list[str]


def _is_comment(line: str) -> bool:
    return line.lstrip().startswith("#")


def _column_label(names: tuple[str, ...]) -> str:
    return names[0] if len(names) == 1 else f"{names[0]} (or {', '.join(names[1:])})"


def read_manifest_csv(path: Path, required: Sequence[str | Sequence[str]]) -> ManifestRows:
    """The rows of the CSV at ``path``. ``required`` lists the columns that must be present:
    a name, or the accepted names of one column (``("file", "path")``: either will do).
    InvalidInputError when the file is missing or a required column is."""
    path = Path(path)
    required = [(names,) if isinstance(names, str) else tuple(names) for names in required]
    if not path.is_file():
        raise InvalidInputError(f"{path} does not exist (expected a CSV file)", field="file")
    lines = path.read_text(encoding="utf-8-sig").splitlines()
    comments = [line.strip() for line in lines if _is_comment(line)]
    reader = csv.DictReader(io.StringIO("\n".join(line for line in lines if not _is_comment(line))))
    columns = [c.strip() for c in (reader.fieldnames or [])]
    missing = [_column_label(names) for names in required if not set(names) & set(columns)]
    if missing:
        raise InvalidInputError(
            f"{path}: missing required column(s) {missing}; found {columns}; "
            f"required: {[_column_label(names) for names in required]}"
        )
    rows = []
    for line, row in enumerate(reader, start=2):
        # Values past the header's last column come under the key None: no column, ignored.
        values = {(k or "").strip(): (v or "").strip() for k, v in row.items() if k is not None}
        rows.append((line, values))
    return ManifestRows(path=path, columns=columns, rows=rows, comments=comments)


def first_value(row: dict[str, str], names: Sequence[str]) -> str | None:
    """The first non-empty value among the aliases ``names`` of one column, else None."""
    for name in names:
        value = row.get(name, "")
        if value:
            return value
    return None


def line_error(path: Path, line: int, problem: str, column: str | None = None) -> InvalidInputError:
    """The error for a bad value: ``<path> line <line>: <problem>``, naming the column."""
    return InvalidInputError(f"{path} line {line}: {problem}", field=column)
