"""The one way the code base stamps a record with the time: UTC, ISO 8601, to the second."""

from __future__ import annotations

import datetime as dt


def utc_now_iso() -> str:
    """Now, e.g. ``2026-12-24T16:20:00+00:00``."""
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
