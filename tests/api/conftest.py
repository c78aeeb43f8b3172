"""Fixtures of the API tests: an app on a temporary data directory with the `tiny-test`
backbone and small panoramas, a TestClient, an in-process worker step, and synthetic
images."""

from __future__ import annotations

import io
import socket
import threading
import time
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
    """A 2:1 colour panorama of random filled circles and rectangles on a plain background
    (H x 2H x 3 uint8), different per seed: structure at the scale the CNN cells see."""
    rng = np.random.default_rng(seed)
    w = 2 * height_px
    img = np.empty((height_px, w, 3), np.uint8)
    img[:] = rng.integers(0, 256, 3)
    for _ in range(60):
        colour = tuple(int(v) for v in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, height_px))
        r = int(rng.integers(height_px // 32, height_px // 6))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), r, colour, -1)
        else:
            cv2.rectangle(img, (x - r, y - r), (x + r, y + int(r * rng.uniform(0.3, 2))), colour, -1)
    return img


def encode(rgb: np.ndarray, fmt: str = "JPEG", **params) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format=fmt, **params)
    return buf.getvalue()


@pytest.fixture
def settings(tmp_path: Path, db_url: str | None) -> Settings:
    return make_settings(tmp_path / "data", database_url=db_url)


@pytest.fixture(autouse=True)
def _fresh_engines():
    yield
    from app.core.db import dispose_engines

    dispose_engines()


@pytest.fixture
def make_client(tmp_path: Path, db_url: str | None) -> Iterator[Callable[..., TestClient]]:
    """``make_client(**setting_overrides)`` -> a started TestClient (closed at teardown), on
    SQLite and again on PostgreSQL (``db_url`` from tests/conftest.py)."""
    from app.main import create_app

    opened: list[TestClient] = []

    def make(**overrides) -> TestClient:
        settings = make_settings(tmp_path / "data", **{"database_url": db_url, **overrides})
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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[Callable[..., str]]:
    """``live_server(with_worker=False, **setting_overrides)`` -> base URL of a real uvicorn
    server on 127.0.0.1 (a free port), in a thread, stopped at teardown."""
    import uvicorn

    from app.main import create_app

    servers: list[tuple[uvicorn.Server, threading.Thread]] = []

    def start(with_worker: bool = False, **overrides) -> str:
        port = _free_port()
        app = create_app(make_settings(tmp_path / "data", **overrides), with_worker=with_worker)
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port,
                                               log_level="warning"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        servers.append((server, thread))
        deadline = time.monotonic() + 30
        while not server.started:
            if time.monotonic() > deadline or not thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.05)
        return f"http://127.0.0.1:{port}"

    yield start
    for server, thread in servers:
        server.should_exit = True
        thread.join(timeout=15)
