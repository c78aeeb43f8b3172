"""One log format for every process of panoloc (the API with uvicorn's own loggers, the worker,
the CLI): text by default, one JSON object per line with ``PANOLOC_LOG_JSON=true``.

Every line carries the id of the HTTP request it was logged for (``-`` outside a request):
`app.api.middleware.RequestIdMiddleware` sets `request_id_var` for the request's task, and the
`RequestIdFilter` of the handler copies it into each record. Uvicorn's access lines are logged
inside that task (when the response starts), so they carry it too.
"""

from __future__ import annotations

import contextvars
import datetime as dt
import json
import logging
import sys

#: The id of the HTTP request being served in this context, or None.
request_id_var: contextvars.ContextVar[str | None] = contextvars.ContextVar(
    "panoloc_request_id", default=None
)

TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s [%(request_id)s] %(message)s"

#: Loggers whose INFO lines (which SIMD build loaded, alembic plugins) are noise to an operator.
QUIET_LOGGERS = ("faiss.loader", "alembic.runtime.plugins", "alembic.runtime.migration")


class RequestIdFilter(logging.Filter):
    """Adds ``record.request_id`` (the current request's id, ``-`` when none)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if not hasattr(record, "request_id"):
            record.request_id = request_id_var.get() or "-"
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per record: time (UTC, ISO 8601), level, logger, message, request_id,
    and the traceback as ``exc_info`` when there is one."""

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "time": dt.datetime.fromtimestamp(record.created, dt.timezone.utc)
            .isoformat(timespec="milliseconds"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
            "request_id": getattr(record, "request_id", None) or "-",
        }
        if record.exc_info:
            out["exc_info"] = self.formatException(record.exc_info)
        return json.dumps(out, ensure_ascii=False, default=str)


def make_handler(json_lines: bool = False, stream=None) -> logging.Handler:
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.addFilter(RequestIdFilter())
    handler.setFormatter(JsonFormatter() if json_lines else logging.Formatter(TEXT_FORMAT))
    handler.set_name("panoloc")
    return handler


def configure_logging(level: str = "INFO", json_lines: bool = False) -> None:
    """Route every logger (uvicorn's included: run uvicorn with ``log_config=None``) through
    one handler on the root logger, in the text or the JSON format. Idempotent."""
    root = logging.getLogger()
    for handler in list(root.handlers):
        if handler.get_name() == "panoloc":
            root.removeHandler(handler)
    root.addHandler(make_handler(json_lines))
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        logger = logging.getLogger(name)
        logger.handlers.clear()  # uvicorn's own formatters would log a second, other format
        logger.propagate = True
    for name in QUIET_LOGGERS:
        logging.getLogger(name).setLevel(logging.WARNING)
