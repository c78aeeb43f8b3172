"""The one manifest CSV reader: BOM, comments, stripping, column aliases, errors that name the
file and the column."""

from __future__ import annotations

import pytest

from app.core.manifest import first_value, line_error, read_manifest_csv
from app.exceptions import InvalidInputError


def test_rows_are_stripped_with_line_numbers_and_comments_apart(tmp_path):
    path = tmp_path / "m.csv"
    path.write_bytes("\ufeff# made by hand\n path , lat,lon\n a.jpg , 1,2,surplus\nb.jpg,3\n"
                     .encode("utf-8"))
    table = read_manifest_csv(path, (("file", "path"), "lat", "lon"))
    assert table.columns == ["path", "lat", "lon"] and table.comments == ["# made by hand"]
    # A value past the last column is ignored; a missing one reads as "".
    assert table.rows == [(2, {"path": "a.jpg", "lat": "1", "lon": "2"}),
                          (3, {"path": "b.jpg", "lat": "3", "lon": ""})]
    assert first_value(table.rows[0][1], ("file", "path")) == "a.jpg"
    assert first_value(table.rows[1][1], ("lon", "file")) is None


def test_errors_name_the_file_and_the_missing_column_with_its_aliases(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("image,lat\nx.jpg,1\n")
    with pytest.raises(InvalidInputError) as caught:
        read_manifest_csv(path, (("file", "image"), "lat", "lon"))
    assert caught.value.message.startswith(f"{path}: missing required column(s) ['lon']; ")
    with pytest.raises(InvalidInputError, match=r"missing required column\(s\) \['file \(or path\)'\]"):
        read_manifest_csv(path, (("file", "path"), "lat"))
    with pytest.raises(InvalidInputError, match="does not exist"):
        read_manifest_csv(tmp_path / "none.csv", ("file",))
    error = line_error(path, 7, "lat='x' is not a number", "lat")
    assert (error.message, error.field) == (f"{path} line 7: lat='x' is not a number", "lat")
