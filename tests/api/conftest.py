"""Fixtures of the API tests: an app on a temporary data directory with the `tiny-test`
backbone and small panoramas, a TestClient, an in-process worker step, and synthetic
images."""

from __future__ import annotations

import io
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from app.core.config import Settings

PANO_H = 128


def make_settings(data_dir: Path, **overrides) -> Settings:
    values = dict(
        data_dir=data_dir,
        backbone="tiny-test",
        pano_height_px=PANO_H,
        index_refresh_s=0.2,
        worker_poll_s=0.05,
        default_query_fov_deg=90.0,
    )
    values.update(overrides)
    return Settings(_env_file=None, **values)


def synthetic_panorama(seed: int, height_px: int = PANO_H) -> np.ndarray:
    """A smooth, non-repetitive colour panorama (H x 2H x 3 uint8), different per seed."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, size=(8, 16, 3), dtype=np.uint8)
    fine = rng.integers(0, 256, size=(32, 64, 3), dtype=np.uint8)
    w = 2 * height_px
    img = 0.6 * cv2.resize(coarse, (w, height_px), interpolation=cv2.INTER_CUBIC).astype(float)
    img += 0.4 * cv2.resize(fine, (w, height_px), interpolation=cv2.INTER_LINEAR).astype(float)
    return np.clip(img, 0, 255).astype(np.uint8)


def encode(rgb: np.ndarray, fmt: str = "JPEG", **params) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format=fmt, **params)
    return buf.getvalue()


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return make_settings(tmp_path / "data")


@pytest.fixture(autouse=True)
def _fresh_engines():
    yield
    from app.core.db import dispose_engines

    dispose_engines()


@pytest.fixture
def make_client(tmp_path: Path) -> Iterator[Callable[..., TestClient]]:
    """``make_client(**setting_overrides)`` -> a started TestClient (closed at teardown)."""
    from app.main import create_app

    opened: list[TestClient] = []

    def make(**overrides) -> TestClient:
        settings = make_settings(tmp_path / "data", **overrides)
        client = TestClient(create_app(settings), raise_server_exceptions=False)
        client.__enter__()
        opened.append(client)
        return client

    yield make
    for client in reversed(opened):
        client.__exit__(None, None, None)


@pytest.fixture
def client(make_client) -> TestClient:
    return make_client()


@pytest.fixture
def process_queue(client: TestClient) -> Callable[[], int]:
    """Run an in-process worker until the queue is empty, then sync the app's index."""
    from app.main import refresh_index
    from workers.ingest import Worker

    state = client.app.state
    worker = Worker(state.settings, worker_id="test-worker", engine=state.engine,
                    model=state.model)

    def run() -> int:
        n = worker.run_until_empty()
        refresh_index(client.app)
        return n

    return run


def upload(client: TestClient, rgb_or_bytes, *, filename: str = "pano.jpg",
           content_type: str = "image/jpeg", headers=None, **fields):
    data = rgb_or_bytes if isinstance(rgb_or_bytes, bytes) else encode(rgb_or_bytes)
    form = {"lat": 47.0, "lon": 8.0, **fields}  # a field passed as None is left out
    form = {k: str(v) for k, v in form.items() if v is not None}
    return client.post("/panoramas", data=form, files={"image": (filename, data, content_type)},
                       headers=headers or {})
