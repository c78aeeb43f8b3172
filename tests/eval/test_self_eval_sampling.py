"""Self-evaluation sampling: neighbours, the three kinds' truths, the automatic radius on the
shared cc0 database, seeded reproducible samples."""

from __future__ import annotations

import csv
import datetime as dt
import math
from pathlib import Path

import pytest

from app.common.geo import EARTH_RADIUS_M
from app.eval.self_eval.sampling import (
    AUTO_RADIUS_MIN_M,
    CROSS_POSITION,
    CROSS_TIME,
    SAME_CAPTURE,
    auto_radius_m,
    neighbours_within,
    sample_held_out,
)
from app.services.learned import PanoramaPosition
from tests.support import REPO_ROOT

SHARED = REPO_ROOT.parent / "shared" / "data"
D1, D2 = dt.date(2020, 1, 1), dt.date(2021, 6, 1)


def _east(lat: float, lon: float, metres: float) -> float:
    return lon + math.degrees(metres / (EARTH_RADIUS_M * math.cos(math.radians(lat))))


def _north(lat: float, metres: float) -> float:
    return lat + math.degrees(metres / EARTH_RADIUS_M)


def _points() -> list[PanoramaPosition]:
    lat, lon = 47.0, 8.0
    return [
        PanoramaPosition(1, lat, lon, D1),
        PanoramaPosition(2, lat, _east(lat, lon, 10), D2),          # another date, 10 m
        PanoramaPosition(3, _north(lat, 5), lon, D1),               # same date, 5 m
        PanoramaPosition(4, lat, _east(lat, lon, 1), D2),           # another date, 1 m: merged
        PanoramaPosition(5, 48.0, 9.0, None),                       # no date
        PanoramaPosition(6, _north(48.0, 8), 9.0, D1),              # its neighbour, 8 m
        PanoramaPosition(7, 49.0, 10.0, D1),                        # alone
    ]


def test_neighbours_are_within_the_radius_nearest_first():
    near = neighbours_within(_points(), radius_m=30.0)
    assert [n for n, _ in near[1]] == [4, 3, 2]
    assert near[1][0][1] == pytest.approx(1.0, abs=0.01)
    assert near[7] == [] and [n for n, _ in near[5]] == [6]
    assert [n for n, _ in neighbours_within(_points(), radius_m=7.0)[1]] == [4, 3]


def test_truths_of_the_three_kinds():
    sample, n_eligible = sample_held_out(_points(), 100, seed=0, radius_m=30.0, merge_m=3.0)
    assert n_eligible == 6 and 7 not in {h.panorama_id for h in sample}
    truths = {h.panorama_id: h.truths for h in sample}
    t1 = truths[1]
    # same-capture: itself or the panorama merged with it (1 m); nothing dropped
    assert t1[SAME_CAPTURE].positives == {1, 4} and not t1[SAME_CAPTURE].dropped
    # cross-time: other dates are right; the same-date neighbour is hidden, itself dropped
    assert t1[CROSS_TIME].positives == {2, 4} and t1[CROSS_TIME].dropped == {1, 3}
    # cross-position: >= 3 m away are right; itself and the merged one dropped
    assert t1[CROSS_POSITION].positives == {2, 3} and t1[CROSS_POSITION].dropped == {1, 4}
    # a panorama without captured_at: cross-position only
    assert set(truths[5]) == {SAME_CAPTURE, CROSS_POSITION}
    # ... and it is no cross-time positive of its neighbour (its date is unknown): hidden
    assert CROSS_TIME not in truths[6]
    # the held-out panorama is dropped from both cross kinds, always
    for pid, t in truths.items():
        for kind in (CROSS_TIME, CROSS_POSITION):
            if kind in t:
                assert pid in t[kind].dropped and pid not in t[kind].positives


def test_the_sample_is_seeded_and_capped():
    a, _ = sample_held_out(_points(), 3, seed=4, radius_m=30.0, merge_m=3.0)
    b, _ = sample_held_out(_points(), 3, seed=4, radius_m=30.0, merge_m=3.0)
    c, _ = sample_held_out(_points(), 6, seed=5, radius_m=30.0, merge_m=3.0)
    assert [h.panorama_id for h in a] == [h.panorama_id for h in b] and len(a) == 3
    assert sorted(h.panorama_id for h in c) == [1, 2, 3, 4, 5, 6]


def test_auto_radius_floor_on_a_dense_street():
    lat = [47.0] * 50
    lon = [_east(47.0, 8.0, 5.0 * i) for i in range(50)]  # every 5 m
    assert auto_radius_m(lat, lon) == AUTO_RADIUS_MIN_M
    assert auto_radius_m([47.0], [8.0]) == AUTO_RADIUS_MIN_M


def _manifest_points(path: Path, start_id: int, dated: bool) -> list[PanoramaPosition]:
    rows = list(csv.DictReader(path.open(encoding="utf-8")))
    return [PanoramaPosition(start_id + i, float(r["lat"]), float(r["lon"]),
                          dt.date.fromisoformat(r["captured_at"][:10]) if dated else None)
            for i, r in enumerate(rows)]


@pytest.mark.skipif(not (SHARED / "cc0-series" / "manifest.csv").is_file(),
                    reason="../shared/data/cc0-series not here")
def test_auto_radius_on_cc0_series_with_distractors_takes_every_series_and_no_grid_neighbour():
    series = _manifest_points(SHARED / "cc0-series" / "manifest.csv", 1, dated=True)
    grid = _manifest_points(SHARED / "cc0-panoramas" / "manifest.csv", 1000, dated=False)
    points = series + grid
    radius = auto_radius_m([p.lat for p in points], [p.lon for p in points])
    assert 81.0 < radius < 99.0  # the cave_site spread (81 m) in, the 100 m grid out
    near = neighbours_within(points, radius)
    assert all(near[p.id] for p in series)  # every series member has its series
    assert not any(near[p.id] for p in grid)
    sample, n_eligible = sample_held_out(points, 200, 0, radius, merge_m=3.0)
    assert n_eligible == len(series)
    by_id = {h.panorama_id: h for h in sample}
    # blue_grotto (manifest row 8) has both other cave members, 33 and 81 m away
    assert len(by_id[8].truths[CROSS_POSITION].positives) == 2
