"""The dataset format: loaders, their errors, and the geometry helpers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.common.geo import haversine_m
from app.eval.dataset import (
    SANITY_COMMENT,
    heading_error_deg,
    load_dataset,
    load_manifest,
    load_panoramas,
    load_queries,
)
from app.exceptions import InvalidInputError

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "cc0-panoramas"


def _touch(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x")


def test_panoramas_csv_minimal_columns_and_relative_paths(tmp_path):
    _touch(tmp_path / "p" / "a.jpg")
    (tmp_path / "panoramas.csv").write_text("file,lat,lon\np/a.jpg,47.1,8.2\n")
    (rec,) = load_panoramas(tmp_path)
    assert rec.path == tmp_path / "p" / "a.jpg"
    assert (rec.lat, rec.lon, rec.heading_deg, rec.place_id) == (47.1, 8.2, None, None)


def test_missing_required_column_names_it(tmp_path):
    (tmp_path / "panoramas.csv").write_text("file,lat\na.jpg,1\n")
    with pytest.raises(InvalidInputError, match=r"missing required column\(s\) \['lon'\]"):
        load_panoramas(tmp_path)


def test_bad_values_and_missing_images_name_the_line(tmp_path):
    _touch(tmp_path / "a.jpg")
    (tmp_path / "panoramas.csv").write_text("file,lat,lon\na.jpg,north,8\n")
    with pytest.raises(InvalidInputError, match="line 2: lat='north' is not a number"):
        load_panoramas(tmp_path)
    (tmp_path / "panoramas.csv").write_text("file,lat,lon\na.jpg,95,8\n")
    with pytest.raises(InvalidInputError, match="outside"):
        load_panoramas(tmp_path)
    (tmp_path / "panoramas.csv").write_text("file,lat,lon\nb.jpg,1,8\n")
    with pytest.raises(InvalidInputError, match="image 'b.jpg' not found"):
        load_panoramas(tmp_path)
    with pytest.raises(InvalidInputError, match="does not exist"):
        load_panoramas(tmp_path / "nope.csv")


def test_queries_optional_columns_and_sanity_label(tmp_path):
    _touch(tmp_path / "q.jpg")
    _touch(tmp_path / "a.jpg")
    (tmp_path / "panoramas.csv").write_text("file,lat,lon\na.jpg,1,2\n")
    (tmp_path / "queries.csv").write_text(
        "file,lat,lon,heading_deg,fov_deg,yaw_deg\nq.jpg,1,2,,75,12.5\n"
    )
    (q,), sanity = load_queries(tmp_path)
    assert not sanity
    assert q.heading_deg is None and q.fov_deg == 75 and q.extra == {"yaw_deg": "12.5"}
    (tmp_path / "queries.csv").write_text(
        SANITY_COMMENT + "\nfile,lat,lon,heading_deg\nq.jpg,1,2,30\n"
    )
    ds = load_dataset(tmp_path)
    assert ds.sanity_check and "SANITY CHECK (same capture)" in ds.label
    assert ds.queries[0].heading_deg == 30 and ds.queries[0].fov_deg is None


@pytest.mark.skipif(not SHARED.is_dir(), reason=f"shared panoramas not found at {SHARED}")
def test_shared_manifest_reads_as_panoramas_csv():
    records = load_manifest(SHARED)
    assert len(records) == 49
    assert all(r.path.is_file() and r.heading_deg is None and r.place_id for r in records)


def test_haversine_and_circular_heading_error():
    # 0.001° of latitude ~ 111.2 m
    assert haversine_m(47.0, 8.0, 47.001, 8.0) == pytest.approx(111.19, rel=1e-3)
    assert haversine_m(47.0, 8.0, 47.0, 8.0) == 0.0
    np.testing.assert_allclose(heading_error_deg([359.0, 10.0, 90.0], [1.0, 350.0, 270.0]),
                               [2.0, 20.0, 180.0])
