"""Fixtures of the API tests: an app on a temporary data directory with the `tiny-test`
backbone and small panoramas, a TestClient, an in-process worker step. The live server and
the engines' disposal are `tests.support.fixtures`'; helpers (settings, synthetic images,
`upload`) live in `tests/support/`."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.core.config import Settings
from tests.support import make_api_settings, open_client, run_worker_until_idle
from tests.support.fixtures import _fresh_engines  # noqa: F401  (autouse fixture)


@pytest.fixture
def settings(tmp_path: Path, db_url: str | None) -> Settings:
    return make_api_settings(tmp_path / "data", database_url=db_url)


@pytest.fixture
def make_client(tmp_path: Path, db_url: str | None) -> Iterator[Callable[..., TestClient]]:
    """``make_client(**setting_overrides)`` -> a started TestClient (closed at teardown), on
    SQLite and again on PostgreSQL (``db_url`` from tests/conftest.py)."""
    opened: list[TestClient] = []

    def make(**overrides) -> TestClient:
        settings = make_api_settings(tmp_path / "data", **{"database_url": db_url, **overrides})
        client = open_client(settings)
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

    state = client.app.state

    def run() -> int:
        n = run_worker_until_idle(state.settings, worker_id="test-worker", engine=state.engine,
                                  model=state.model)
        refresh_index(client.app)
        return n

    return run
