"""make-queries: reproducible renders with ground truth, sanity labelling, yaw rejection."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest

from app.eval.dataset import load_dataset
from app.eval.make_queries import QueryRenderConfig, draw_yaw_deg, make_queries
from app.exceptions import InvalidInputError


def _synthetic_pano(seed: int, height: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, size=(8, 16, 3), dtype=np.uint8)
    return cv2.resize(small, (2 * height, height), interpolation=cv2.INTER_CUBIC)


@pytest.fixture
def db(tmp_path):
    root = tmp_path / "db"
    root.mkdir()
    rows = ["file,lat,lon,heading_deg"]
    for i in range(2):
        cv2.imwrite(str(root / f"p{i}.png"), cv2.cvtColor(_synthetic_pano(i), cv2.COLOR_RGB2BGR))
        rows.append(f"p{i}.png,47.0,{8 + i * 0.01},{'' if i == 0 else 100}")
    (root / "panoramas.csv").write_text("\n".join(rows) + "\n")
    return root


def test_yaw_never_near_multiples_of_45():
    rng = np.random.default_rng(0)
    yaws = np.array([draw_yaw_deg(rng, 3.0) for _ in range(2000)])
    offsets = np.abs(((yaws + 22.5) % 45.0) - 22.5)
    assert offsets.min() >= 3.0 and yaws.min() >= -180 and yaws.max() < 180
    assert np.histogram(yaws, bins=8, range=(-180, 180))[0].min() > 150  # roughly uniform


def test_sanity_queries_are_labelled_reproducible_and_within_ranges(db, tmp_path):
    config = QueryRenderConfig(n_per_pano=3, seed=7, width_px=96)
    out1 = make_queries(db, tmp_path / "q1", config, sanity=True, progress=False)
    out2 = make_queries(db, tmp_path / "q2", config, sanity=True, progress=False)
    assert out1.read_text().startswith("# SANITY CHECK (same capture)")
    assert out2.read_text() == out1.read_text()  # same seed, same ground truth
    ds = load_dataset(tmp_path / "q1")
    assert ds.sanity_check and len(ds.queries) == 6 and len(ds.panoramas) == 2
    assert [p.path.resolve() for p in ds.panoramas] == [db / "p0.png", db / "p1.png"]
    for q1, q2 in zip(ds.queries, load_dataset(tmp_path / "q2").queries):
        assert q1.path.read_bytes() == q2.path.read_bytes()  # same seed, same bytes
    rows = list(csv.DictReader(l for l in out1.read_text().splitlines() if not l.startswith("#")))
    for q, row in zip(ds.queries, rows):
        img = cv2.imread(str(q.path))
        assert img.shape == (72, 96, 3)
        assert 60 <= q.fov_deg <= 100 and abs(float(row["pitch_deg"])) <= 10
        assert 50 <= int(row["jpeg_quality"]) <= 95
        pano_heading = 0.0 if row["source_file"] == "p0.png" else 100.0
        assert q.heading_deg == pytest.approx((pano_heading + float(row["yaw_deg"])) % 360, abs=1e-2)
    other_seed = make_queries(db, tmp_path / "q3", QueryRenderConfig(n_per_pano=3, seed=8, width_px=96),
                              sanity=True, progress=False)
    assert other_seed.read_text() != out1.read_text()


def test_requires_a_source_and_labels_shared_images(db, tmp_path):
    with pytest.raises(InvalidInputError, match="--sanity"):
        make_queries(db, tmp_path / "q", progress=False)
    # "another capture" that is in fact the database: still labelled a sanity check
    out = make_queries(db, tmp_path / "q", QueryRenderConfig(n_per_pano=1, width_px=64),
                       render_from=db, progress=False)
    assert load_dataset(tmp_path / "q").sanity_check and out.exists()
