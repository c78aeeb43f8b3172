"""Query descriptor: FOV choice, size at the panorama's scale, pooling like the windows."""

from __future__ import annotations

import numpy as np
import pytest

from app.exceptions import InvalidInputError
from app.vision.backbones import create_backbone
from app.vision.pooling import create_pooling
from app.vision.query import choose_fov, describe_query, query_size_px


def test_choose_fov_order_request_exif_default():
    assert choose_fov(70.0, 50.0, 90.0) == (70.0, "request")
    assert choose_fov(None, 50.0, 90.0) == (50.0, "exif")
    assert choose_fov(None, None, 90.0) == (90.0, "default")
    assert choose_fov(None, 175.0, 90.0) == (90.0, "default")  # implausible EXIF ignored
    for bad in (0.0, 180.0, -5.0, float("nan")):
        with pytest.raises(InvalidInputError) as err:
            choose_fov(bad, None, 90.0)
        assert err.value.field == "fov_deg"


def test_query_size_matches_pixels_per_degree_of_the_panorama():
    # 90° of a 1024-px panorama is 256 px; a 4:3 photo is 192 px tall.
    assert query_size_px(90.0, 4000, 3000, 1024, 32) == (256, 192)
    # 60° -> 170.7 px -> 5.33 cells -> 5 cells; height 128 px -> 4 cells.
    assert query_size_px(60.0, 4000, 3000, 1024, 32) == (160, 128)
    # Portrait: the height follows the exact width (256 * 4/3 = 341.3 px -> 11 cells).
    assert query_size_px(90.0, 3000, 4000, 1024, 32) == (256, 352)
    # Never less than one cell.
    assert query_size_px(1.0, 100, 1, 1024, 32) == (32, 32)
    with pytest.raises(InvalidInputError):
        query_size_px(90.0, 0, 10, 1024, 32)


def test_describe_query_resizes_runs_the_backbone_and_pools():
    backbone, pooling = create_backbone("tiny-test"), create_pooling("gem")
    image = np.random.default_rng(0).integers(0, 256, (300, 400, 3), dtype=np.uint8)
    q = describe_query(image, backbone, pooling, 90.0, 1024, fov_source="exif")
    assert q.size_px == (256, 192) and q.fmap.shape == (64, 6, 8)
    assert q.fov_deg == 90.0 and q.fov_source == "exif"
    assert q.descriptor.shape == (64,) and q.descriptor.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(q.descriptor), 1.0, rtol=1e-5)
    np.testing.assert_allclose(q.descriptor, pooling.pool_map(q.fmap), rtol=1e-5, atol=1e-6)
    # The same content at another resolution gives (nearly) the same descriptor.
    q2 = describe_query(image[::2, ::2], backbone, pooling, 90.0, 1024)
    assert q2.size_px == q.size_px and float(q.descriptor @ q2.descriptor) > 0.98
    with pytest.raises(InvalidInputError):
        describe_query(image[:, :, 0], backbone, pooling, 90.0, 1024)
