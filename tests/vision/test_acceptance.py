"""Issue 2 acceptance, with the REAL efficientnet-lite0 backbone and the service's DEFAULT
panorama size and ranking (spatial re-scoring, no rendering): heading of a 37° query within 2°
after refinement, a query centred on the seam found with its heading, and FOV 60 / 120
queries found at their scale.

The synthetic panoramas are smooth random colour blobs plus random shapes (seeded, continuous
across the seam: `tests.support.images.synthetic_panorama`). FOV 60 and 120 are also checked on real panoramas
(``../shared/data/cc0-panoramas``, skipped when absent).
"""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import pytest
import torch

from app.core.config import Settings
from app.services.model import rank_options_from_settings
from app.vision.backbones import create_backbone
from app.vision.heading import angular_distance_deg
from app.vision.panorama import PanoramaConfig, extract_panorama
from app.vision.pooling import create_pooling
from app.vision.projection import render_perspective
from app.vision.query import describe_query
from app.vision.ranking.candidates import Candidate, RankOptions
from app.vision.ranking.localize import rank_candidates
from app.vision.windows import WindowConfig
from tests.support.images import synthetic_panorama

DATA_DIR = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "cc0-panoramas"
#: The service's defaults: panorama size and ranking (spatial re-scoring on, no rendering).
DEFAULTS = Settings(_env_file=None)
PANO_HEIGHT_PX = DEFAULTS.pano_height_px
PANO_WIDTH_PX = 2 * PANO_HEIGHT_PX
DEFAULT_OPTIONS = rank_options_from_settings(DEFAULTS)


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(2)
    return create_backbone("efficientnet-lite0"), create_pooling("gem")


def _database(images, model):
    backbone, pooling = model
    out = []
    for key, image in enumerate(images):
        feats = extract_panorama(
            image, backbone, pooling, PanoramaConfig(height_px=PANO_HEIGHT_PX), WindowConfig()
        )
        out.append(
            Candidate(
                key=key,
                windows=feats.windows,
                band=feats.band,
                band_top_cell=feats.band_top_cell,
                map_height_cells=feats.map_height_cells,
                load_image=lambda image=image: image,
            )
        )
    return out


@pytest.fixture(scope="module")
def synthetic(model):
    images = [synthetic_panorama(seed, PANO_HEIGHT_PX) for seed in range(3)]
    return images, _database(images, model)


@pytest.fixture(scope="module")
def real(model):
    manifest = DATA_DIR / "manifest.csv"
    if not manifest.is_file():
        pytest.skip(f"shared test panoramas not found at {DATA_DIR}")
    with manifest.open() as f:
        files = [row["file"] for row in csv.DictReader(f)][:3]
    images = []
    for name in files:
        bgr = cv2.imread(str(DATA_DIR / name))
        images.append(cv2.resize(bgr[:, :, ::-1], (PANO_WIDTH_PX, PANO_WIDTH_PX // 2), interpolation=cv2.INTER_AREA))
    return images, _database(images, model)


def _locate(db, model, key, yaw_deg, fov_deg, options=DEFAULT_OPTIONS):
    backbone, pooling = model
    images, candidates = db
    photo = render_perspective(images[key], yaw_deg, 0.0, fov_deg, 640, 480)
    query = describe_query(photo, backbone, pooling, fov_deg, PANO_WIDTH_PX)
    return rank_candidates(query, candidates, options, backbone, pooling, PANO_WIDTH_PX)


def test_heading_of_a_37_degree_query_within_2_degrees(synthetic, model):
    ranked = _locate(synthetic, model, 0, 37.0, 90.0)
    assert ranked[0].key == 0
    assert angular_distance_deg(ranked[0].heading_deg, 37.0) < 2.0
    # Without the spatial re-scoring the window heading alone is coarser.
    plain = _locate(synthetic, model, 0, 37.0, 90.0, RankOptions(heading_verify=False))
    assert plain[0].key == 0
    assert angular_distance_deg(plain[0].yaw_deg, 37.0) > angular_distance_deg(ranked[0].yaw_deg, 37.0)


def test_query_centred_on_the_seam_is_found(synthetic, model):
    ranked = _locate(synthetic, model, 1, 180.0, 90.0)
    assert ranked[0].key == 1
    assert angular_distance_deg(ranked[0].heading_deg, 180.0) < 2.0


@pytest.mark.parametrize("key, yaw_deg, fov_deg", [(2, 120.0, 120.0), (0, -70.0, 60.0)])
def test_fov_60_and_120_queries_found_at_their_scale_synthetic(synthetic, model, key, yaw_deg, fov_deg):
    ranked = _locate(synthetic, model, key, yaw_deg, fov_deg)
    assert ranked[0].key == key and ranked[0].fov_deg == fov_deg
    assert angular_distance_deg(ranked[0].yaw_deg, yaw_deg) < 2.0


@pytest.mark.parametrize("key, yaw_deg, fov_deg", [(0, -70.0, 60.0), (1, 100.0, 120.0)])
def test_fov_60_and_120_queries_found_at_their_scale_real(real, model, key, yaw_deg, fov_deg):
    ranked = _locate(real, model, key, yaw_deg, fov_deg)
    assert ranked[0].key == key and ranked[0].fov_deg == fov_deg
    # Real scenes repeat more than the synthetic ones (one of these is 6.3° off).
    assert angular_distance_deg(ranked[0].yaw_deg, yaw_deg) < 10.0
