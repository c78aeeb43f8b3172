"""The self-evaluation's report on disk: where ``panoloc eval self`` writes it and what
``GET /stats/accuracy`` answers (`latest_accuracy`)."""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import ValidationError

from app.core.config import Settings
from app.exceptions import NotFoundError, StorageError
from app.schemas import AccuracyReportPublic


def report_path(data_dir: Path) -> Path:
    """The latest self-evaluation report (JSON)."""
    return Path(data_dir) / "stats" / "accuracy.json"


def outcomes_path(data_dir: Path) -> Path:
    """Its per-crop outcomes (JSON), beside it."""
    return Path(data_dir) / "stats" / "accuracy-outcomes.json"


def latest_accuracy(settings: Settings) -> AccuracyReportPublic:
    """The latest report; `NotFoundError` when no self-evaluation has run on this data
    directory, `StorageError` when the file cannot be read or is not a report."""
    path = report_path(settings.data_dir)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise NotFoundError(
            "no self-evaluation has run on this database yet: run `panoloc eval self` with "
            "the service's settings (the same PANOLOC_DATA_DIR); it writes stats/accuracy.json "
            "in the data directory"
        ) from None
    except OSError as exc:
        raise StorageError(f"the self-evaluation report {path} cannot be read "
                           f"({exc.strerror or exc})") from exc
    try:
        return AccuracyReportPublic.model_validate(json.loads(text))
    except (ValueError, ValidationError) as exc:
        raise StorageError(f"the self-evaluation report {path} is not a valid report; run "
                           "`panoloc eval self` again to rewrite it") from exc
