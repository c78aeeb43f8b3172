"""One log format for the app's and uvicorn's lines, text or JSON, each with its request id."""

from __future__ import annotations

import io
import json
import logging
import re

import httpx
import pytest

from app.core.logs import TEXT_FORMAT, make_handler, request_id_var
from tests.support import settings_env
from tests.support.processes import ServerProcess


def _log_with(handler: logging.Handler, request_id: str | None, message: str) -> None:
    logger = logging.getLogger("app.test_logs")
    logger.addHandler(handler)
    logger.propagate = False
    token = request_id_var.set(request_id)
    try:
        logger.warning(message, "x")
    finally:
        request_id_var.reset(token)
        logger.removeHandler(handler)
        logger.propagate = True


def test_text_lines_carry_the_request_id():
    stream = io.StringIO()
    _log_with(make_handler(stream=stream), "req-1", "hello %s")
    _log_with(make_handler(stream=stream), None, "outside %s")
    first, second = stream.getvalue().splitlines()
    assert re.fullmatch(r"\S+ \S+ WARNING app\.test_logs \[req-1\] hello x", first), first
    assert second.endswith("[-] outside x")
    assert "%(request_id)s" in TEXT_FORMAT


def test_json_lines_are_one_object_each():
    stream = io.StringIO()
    _log_with(make_handler(json_lines=True, stream=stream), "req-2", "hello %s")
    line = json.loads(stream.getvalue())
    assert line["request_id"] == "req-2" and line["message"] == "hello x"
    assert line["level"] == "WARNING" and line["logger"] == "app.test_logs"
    assert line["time"].endswith("+00:00")


@pytest.mark.timeout(120)
def test_a_served_app_logs_uvicorns_lines_and_its_own_in_one_json_format(tmp_path):
    data_dir = tmp_path / "data"
    env = settings_env(data_dir, log_json=True)
    log_path = tmp_path / "server.log"
    with ServerProcess(env, log_path=log_path) as server:
        server.wait_ready()
        r = httpx.get(server.base_url + "/panoramas/4242", headers={"X-Request-ID": "probe-77"})
        assert r.status_code == 404 and r.headers["X-Request-ID"] == "probe-77"
    lines = [line for line in log_path.read_text().splitlines() if line.strip()]
    records = [json.loads(line) for line in lines]  # every line: uvicorn's and the app's
    loggers = {r["logger"] for r in records}
    assert {"uvicorn.error", "uvicorn.access", "app.main"} <= loggers, loggers
    access = [r for r in records if r["logger"] == "uvicorn.access" and "/panoramas/4242" in r["message"]]
    assert access and access[0]["request_id"] == "probe-77", access
    assert all(r["request_id"] == "-" for r in records if r["logger"] == "app.main")


def test_repeated_identical_errors_are_throttled_and_counted():
    """Issue 21, item 2: a flood of one error (an accept error per try, each with its
    traceback) is a few lines per window, the next one saying how many were left out;
    other lines and INFO lines pass."""
    from app.core.logs import RepeatFilter

    now = [0.0]
    stream = io.StringIO()
    handler = make_handler(stream=stream)
    handler.filters = [f for f in handler.filters if not isinstance(f, RepeatFilter)]
    handler.addFilter(RepeatFilter(burst=3, window_s=60.0, clock=lambda: now[0]))
    logger = logging.getLogger("app.test_logs.flood")
    logger.addHandler(handler)
    logger.propagate = False
    logger.setLevel(logging.INFO)
    try:
        for i in range(1000):
            try:
                raise OSError(24, "Too many open files")
            except OSError:
                # asyncio's accept error: the socket's repr on the lines below the first
                logger.error("socket.accept() out of system resource\nsocket: <fd=%d>", i,
                             exc_info=True)
        logger.error("another error")
        for _ in range(10):
            logger.info("an access line")
        now[0] = 61.0
        try:
            raise OSError(24, "Too many open files")
        except OSError:
            logger.error("socket.accept() out of system resource\nsocket: <fd=%d>", 0,
                         exc_info=True)
    finally:
        logger.removeHandler(handler)
        logger.propagate = True
        logger.setLevel(logging.NOTSET)
    text = stream.getvalue()
    assert text.count("out of system resource") == 4
    assert text.count("Traceback") == 4
    assert "another error" in text and text.count("an access line") == 10
    assert "[997 like it not logged in the last 60 s]" in text
    assert len(text) < 10_000
