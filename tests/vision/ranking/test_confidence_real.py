"""Confidence of photos of places the database does not hold, with the REAL efficientnet-lite0
backbone, the service's default ranking and the built-in calibration, on a small real
database (8 of ``../shared/data/cc0-panoramas``, skipped when absent): uniform noise, a black
frame and a view of a panorama that is NOT in the database get a confidence below 0.2 and no
best match above the background; a view of a panorama that IS in it gets both (the control).
"""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest

from app.vision.projection import render_perspective
from app.vision.query import describe_query
from app.vision.ranking.confidence import DEFAULT_CALIBRATION
from app.vision.ranking.localize import rank_candidates
from tests.vision.test_acceptance import (  # noqa: F401  (the model fixture)
    DATA_DIR,
    DEFAULT_OPTIONS,
    PANO_WIDTH_PX,
    _database,
    model,
)

N_DATABASE = 8


def _pano(name: str) -> np.ndarray:
    bgr = cv2.imread(str(DATA_DIR / name))
    return cv2.resize(bgr[:, :, ::-1], (PANO_WIDTH_PX, PANO_WIDTH_PX // 2), interpolation=cv2.INTER_AREA)


@pytest.fixture(scope="module")
def database(model):  # noqa: F811
    manifest = DATA_DIR / "manifest.csv"
    if not manifest.is_file():
        pytest.skip(f"shared test panoramas not found at {DATA_DIR}")
    with manifest.open() as f:
        files = [row["file"] for row in csv.DictReader(f)]
    images = [_pano(name) for name in files[:N_DATABASE]]
    foreign = _pano(files[N_DATABASE + 3])  # a place the database does not hold
    return images, _database(images, model), foreign


def _answer(photo: np.ndarray, database, model, fov_deg: float = 90.0):  # noqa: F811
    backbone, pooling = model
    query = describe_query(photo, backbone, pooling, fov_deg, PANO_WIDTH_PX)
    return rank_candidates(query, database[1], DEFAULT_OPTIONS, backbone, pooling, PANO_WIDTH_PX)


def _photos(foreign: np.ndarray) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "noise": rng.integers(0, 256, (480, 640, 3), dtype=np.uint8),
        "black": np.zeros((480, 640, 3), np.uint8),
        "foreign place": render_perspective(foreign, 40.0, 0.0, 90.0, 640, 480),
    }


def test_photos_of_places_not_held_get_a_low_confidence(database, model):  # noqa: F811
    background = DEFAULT_CALIBRATION.background
    for name, photo in _photos(database[2]).items():
        ranked = _answer(photo, database, model)
        assert ranked[0].confidence < 0.2, (name, ranked[0].score, ranked[0].confidence)
        assert not background.above(ranked[0].score), (name, ranked[0].score)


def test_a_view_of_a_held_place_is_found_with_a_high_confidence(database, model):  # noqa: F811
    images = database[0]
    ranked = _answer(render_perspective(images[2], -60.0, 0.0, 90.0, 640, 480), database, model)
    assert ranked[0].key == 2
    assert ranked[0].confidence > 0.5 and DEFAULT_CALIBRATION.background.above(ranked[0].score)
