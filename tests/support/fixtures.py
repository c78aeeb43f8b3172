"""Fixtures more than one test package uses, defined once. A conftest or a test module takes
one by importing it (``from tests.support.fixtures import _fresh_engines  # noqa: F401``):
pytest registers the fixtures it finds in a module's namespace."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tests.support import make_api_settings
from tests.support.processes import ThreadedServer


@pytest.fixture(autouse=True)
def _fresh_engines() -> Iterator[None]:
    """Engines are cached per URL per process (`app.core.db.get_engine`): dispose them after
    each test, so the test's temporary databases are closed."""
    yield
    from app.core.db import dispose_engines

    dispose_engines()


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[Callable[..., str]]:
    """``live_server(with_worker=False, **setting_overrides)`` -> base URL of a real uvicorn
    server on 127.0.0.1 (a free port), in a thread, stopped at teardown (on ``tmp_path /
    "data"`` unless ``data_dir`` is among the overrides)."""
    from app.main import create_app

    servers: list[ThreadedServer] = []

    def start(with_worker: bool = False, **overrides) -> str:
        data_dir = overrides.pop("data_dir", tmp_path / "data")
        settings = make_api_settings(data_dir, **overrides)
        app = create_app(settings, with_worker=with_worker)
        # Served as `panoloc serve` serves it (app.server: timeouts, connection limit).
        servers.append(ThreadedServer(app, settings=settings))
        return servers[-1].base_url

    yield start
    for server in servers:
        server.stop()
