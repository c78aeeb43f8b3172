from pathlib import Path

import pytest
from pydantic import ValidationError

from app.core.config import Settings
from app.core.config_docs import settings_markdown_table

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_configuration_table_matches_the_settings():
    text = README.read_text(encoding="utf-8")
    start, end = "<!-- CONFIG_TABLE_START -->", "<!-- CONFIG_TABLE_END -->"
    block = text[text.index(start) + len(start) : text.index(end)]
    assert settings_markdown_table() in block, "regenerate with app.core.config_docs.settings_markdown_table()"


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


def test_an_empty_api_key_is_unset_with_a_warning(monkeypatch, caplog):
    monkeypatch.setenv("PANOLOC_API_KEY", "")
    monkeypatch.setenv("PANOLOC_QUERY_API_KEY", "   ")
    with caplog.at_level("WARNING", logger="app.core.config"):
        s = Settings(_env_file=None)
    assert s.api_key is None and s.query_api_key is None
    messages = " ".join(r.getMessage() for r in caplog.records)
    assert "PANOLOC_API_KEY is set but empty" in messages
    assert "PANOLOC_QUERY_API_KEY is set but empty" in messages
    monkeypatch.setenv("PANOLOC_API_KEY", "k")
    assert Settings(_env_file=None).api_key.get_secret_value() == "k"


def test_cors_origins_from_a_comma_separated_or_json_list(monkeypatch):
    assert Settings(_env_file=None).cors_allow_origins == []
    monkeypatch.setenv("PANOLOC_CORS_ALLOW_ORIGINS", "https://a.example, http://b.example:8080/")
    assert Settings(_env_file=None).cors_allow_origins == ["https://a.example",
                                                           "http://b.example:8080"]
    monkeypatch.setenv("PANOLOC_CORS_ALLOW_ORIGINS", '["https://c.example"]')
    assert Settings(_env_file=None).cors_allow_origins == ["https://c.example"]
    monkeypatch.setenv("PANOLOC_CORS_ALLOW_ORIGINS", "c.example")
    with pytest.raises(ValidationError, match="not an origin"):
        Settings(_env_file=None)


@pytest.mark.parametrize("value", ["secret\n", "secret ", " secret", "sec ret\t"])
def test_an_api_key_with_surrounding_whitespace_is_refused(monkeypatch, value):
    """Issue 21, item 7: a trailing newline or space locked out every client (no header can
    carry it); it is refused at start-up, naming the setting (an inner space is fine)."""
    monkeypatch.setenv("PANOLOC_QUERY_API_KEY", value)
    with pytest.raises(ValidationError, match="PANOLOC_QUERY_API_KEY starts or ends with whitespace"):
        Settings(_env_file=None)
    monkeypatch.setenv("PANOLOC_QUERY_API_KEY", "sec ret")
    assert Settings(_env_file=None).query_api_key.get_secret_value() == "sec ret"


def test_panoloc_serve_refuses_a_key_with_a_newline_with_a_clear_message(monkeypatch, capsys,
                                                                         tmp_path):
    from app.cli import main
    from app.core.config import get_settings

    monkeypatch.setenv("PANOLOC_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("PANOLOC_API_KEY", "the-key\n")
    get_settings.cache_clear()
    try:
        for argv in (["serve", "--port", "1"], ["worker", "--once"]):
            assert main(argv) == 2, argv
            err = capsys.readouterr().err
            assert "error: invalid settings: PANOLOC_API_KEY starts or ends with whitespace" in err
            assert "Traceback" not in err
    finally:
        get_settings.cache_clear()
    assert not (tmp_path / "data").exists()


@pytest.mark.parametrize("name, bad, bound", [
    ("self_eval_max_panoramas", 0, "greater than or equal to 1"),
    ("self_eval_max_panoramas", 100_001, "less than or equal to 100000"),
    ("self_eval_crops_per_size", 51, "less than or equal to 50"),
    ("self_eval_seed", -1, "greater than or equal to 0"),
    ("self_eval_neighbour_radius_m", -5.0, "greater than or equal to 0"),
    ("self_eval_neighbour_radius_m", 1e4, "less than or equal to 1000"),
])
def test_self_evaluation_settings_are_refused_outside_their_range(name, bad, bound):
    with pytest.raises(ValidationError, match=name) as info:
        Settings(_env_file=None, **{name: bad})
    assert bound in str(info.value)


@pytest.mark.parametrize("name, bad, bound", [
    ("learned_weight", 1.5, "less than or equal to 1"),
    ("learned_shrinkage", -0.1, "greater than or equal to 0"),
    ("learned_dim", -1, "greater than or equal to 0"),
    ("learned_radius_m", 0.0, "greater than 0"),
    ("learned_min_pairs", 0, "greater than or equal to 1"),
    ("learned_max_panorama_pairs", 0, "greater than or equal to 1"),
    ("learned_refit_share", 0.0, "greater than 0"),
    ("learned_check_s", -1.0, "greater than or equal to 0"),
    ("learned_whitening", "sometimes", "'auto', 'on' or 'off'"),
    ("learned_pairs", "some", "'all' or 'cross-date'"),
])
def test_learned_whitening_settings_are_refused_outside_their_range(name, bad, bound):
    with pytest.raises(ValidationError, match=name) as info:
        Settings(_env_file=None, **{name: bad})
    assert bound in str(info.value)
