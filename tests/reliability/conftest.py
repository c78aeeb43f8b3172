"""Fixtures of the reliability tests (helpers live in `tests/support/`)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tests.support import open_client, settings_kwargs
from tests.support.fixtures import _fresh_engines  # noqa: F401  (autouse fixture)


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    # Nested, so that a path-like filename escaping it would still land inside tmp_path.
    path = tmp_path / "srv" / "panoloc" / "data"
    path.mkdir(parents=True)
    return path


@pytest.fixture
def make_settings(data_dir: Path) -> Callable[..., object]:
    from app.core.config import Settings

    def make(**overrides):
        return Settings(**settings_kwargs(data_dir, **overrides))

    return make


@pytest.fixture
def settings(make_settings):
    return make_settings()


@pytest.fixture
def client(settings) -> Iterator:
    with open_client(settings) as test_client:
        yield test_client
