from pathlib import Path

import pytest
from pydantic import ValidationError

from app.core.config import Settings, settings_markdown_table

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_configuration_table_matches_the_settings():
    text = README.read_text(encoding="utf-8")
    start, end = "<!-- CONFIG_TABLE_START -->", "<!-- CONFIG_TABLE_END -->"
    block = text[text.index(start) + len(start) : text.index(end)]
    assert settings_markdown_table() in block, "regenerate with app.core.config.settings_markdown_table()"


def test_environment_overrides_and_database_url_alias(monkeypatch, tmp_path):
    monkeypatch.setenv("PANOLOC_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("PANOLOC_WINDOW_FOVS_DEG", "[120, 60]")
    monkeypatch.setenv("DATABASE_URL", "postgresql+psycopg://u@h/db")
    s = Settings(_env_file=None)
    assert s.data_dir == tmp_path and s.window_fovs_deg == [60.0, 120.0]
    assert s.sqlalchemy_url == "postgresql+psycopg://u@h/db"
    monkeypatch.delenv("DATABASE_URL")
    assert Settings(_env_file=None).sqlalchemy_url == f"sqlite:///{(tmp_path / 'panoloc.db').as_posix()}"


def test_bad_window_fovs_are_refused():
    with pytest.raises(ValidationError, match="window_fovs_deg"):
        Settings(_env_file=None, window_fovs_deg=[0.0])
