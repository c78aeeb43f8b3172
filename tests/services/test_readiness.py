"""`ReadinessMonitor`: blocking checks run in its thread; `results` never blocks, and an
answer that is too old (a hung check) reads as not ready."""

from __future__ import annotations

import threading
import time

from app.services.readiness import ReadinessMonitor
from tests.support import wait_for


def test_results_are_the_last_answers_and_a_raising_check_is_an_answer():
    answers = iter(["ok", "not reachable"])
    monitor = ReadinessMonitor({"db": lambda: next(answers), "disk": lambda: 1 / 0})
    assert monitor.results()["db"].startswith("no answer")  # never checked yet
    monitor.check_now()
    assert monitor.results() == {"db": "ok", "disk": "failed: ZeroDivisionError"}
    monitor.check_now()
    assert monitor.results()["db"] == "not reachable"


def test_a_hung_check_does_not_block_results_and_turns_stale():
    release = threading.Event()
    calls = []

    def slow_check() -> str:
        calls.append(1)
        if len(calls) > 1:
            release.wait(10)  # hangs, like a ping to a DB that no longer answers
        return "ok"

    monitor = ReadinessMonitor({"db": slow_check}, interval_s=0.05, stale_after_s=0.3)
    monitor.check_now()
    monitor.start()
    try:
        assert wait_for(lambda: len(calls) > 1, 5)
        started = time.perf_counter()
        assert monitor.results() == {"db": "ok"}  # the last answer, at once
        assert time.perf_counter() - started < 0.05
        assert wait_for(lambda: monitor.results()["db"].startswith("no answer for"), 5)
    finally:
        release.set()
        monitor.stop()
