"""One log format for every process of panoloc (the API with uvicorn's own loggers, the worker,
the CLI): text by default, one JSON object per line with ``PANOLOC_LOG_JSON=true``.

Every line carries the id of the HTTP request it was logged for (``-`` outside a request):
`app.api.middleware.RequestIdMiddleware` sets `request_id_var` for the request's task, and the
`RequestIdFilter` of the handler copies it into each record. Uvicorn's access lines are logged
inside that task (when the response starts), so they carry it too. `RepeatFilter` throttles
the same line repeated (a flood of one error).
"""

from __future__ import annotations

import contextvars
import datetime as dt
import json
import logging
import sys
import threading
import time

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


class RepeatFilter(logging.Filter):
    """Throttles repeated identical warnings and errors: of the records with the same
    logger, level, message template and exception type, the first ``burst`` of each
    ``window_s`` pass; the rest are dropped and counted, and the first one that passes afterwards says how many were
    (``[N like it not logged in the last W s]``). A flood (an accept error per try when file
    descriptors run out, the same failing request over and over) stays a few lines a minute
    instead of megabytes a second."""

    #: Keys tracked at most; beyond, the table starts afresh (bounded memory).
    MAX_KEYS = 1000

    def __init__(self, burst: int = 5, window_s: float = 60.0, clock=time.monotonic):
        super().__init__()
        self.burst = burst
        self.window_s = window_s
        self.clock = clock
        self._lock = threading.Lock()
        #: key -> [window start, records passed in it, records dropped since the last pass]
        self._seen: dict[tuple, list] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.WARNING:  # access and progress lines are all wanted
            return True
        exc_type = record.exc_info[0].__name__ if record.exc_info and record.exc_info[0] else None
        # The template's first line: asyncio's accept errors add the socket's repr below it.
        key = (record.name, record.levelno, str(record.msg).split("\n", 1)[0][:200], exc_type)
        now = self.clock()
        with self._lock:
            entry = self._seen.get(key)
            if entry is None:
                if len(self._seen) >= self.MAX_KEYS:
                    self._seen.clear()
                entry = self._seen[key] = [now, 0, 0]
            if now - entry[0] >= self.window_s:
                entry[0], entry[1] = now, 0
            if entry[1] >= self.burst:
                entry[2] += 1
                return False
            entry[1] += 1
            dropped, entry[2] = entry[2], 0
        if dropped:
            record.msg = f"{record.msg} [{dropped} like it not logged in the last " \
                         f"{self.window_s:.0f} s]"
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per record: time (UTC, ISO 8601), level, logger, message, request_id,
    and the traceback as ``exc_info`` when there is one."""

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "time": dt.datetime.fromtimestamp(record.created, dt.UTC)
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
    handler.addFilter(RepeatFilter())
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
