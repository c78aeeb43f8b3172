"""`ReadinessMonitor`: the blocking parts of ``/readyz`` (a DB round trip; any check that does
I/O) run in a thread of their own every ``interval_s``; ``/readyz`` reads their last answers
and so answers at once whatever the query load (it used to wait for a request thread behind
the queries). An answer older than ``stale_after_s`` (a check that hangs, e.g. on a DB that
no longer answers) reads "no answer for N s", which is not ready.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping

from app.core.periodic import PeriodicThread

logger = logging.getLogger(__name__)


class ReadinessMonitor:
    """Runs ``checks`` (name -> function returning ``"ok"`` or what is wrong) in a daemon
    thread; `results` is the last answer of each."""

    def __init__(self, checks: Mapping[str, Callable[[], str]], interval_s: float = 2.0,
                 stale_after_s: float | None = None):
        self.checks = dict(checks)
        self.interval_s = interval_s
        self.stale_after_s = stale_after_s if stale_after_s is not None else max(10.0, 5 * interval_s)
        self._answers: dict[str, tuple[str, float]] = {}
        self._started_at = time.monotonic()
        # Not joined for long at stop: a check stuck on the network must not hold the shutdown.
        self._thread = PeriodicThread("panoloc-readiness", interval_s, self.check_now,
                                      what="readiness checks", join_timeout_s=2, logger=logger)

    def check_now(self) -> None:
        """Run every check once, here (blocking); a check that raises is "failed: ..."."""
        for name, check in self.checks.items():
            try:
                answer = check()
            except Exception as exc:  # a failing check is an answer, never a dead thread
                logger.warning("readiness check %s failed", name, exc_info=True)
                answer = f"failed: {type(exc).__name__}"
            previous = self._answers.get(name, ("ok", 0.0))[0]
            if answer != previous:  # once per change, with the paths /readyz leaves out
                log = logger.info if answer == "ok" else logger.warning
                log("readiness check %s: %s", name, answer)
            self._answers[name] = (answer, time.monotonic())

    def results(self) -> dict[str, str]:
        """The last answer of each check (never blocks)."""
        now = time.monotonic()
        out = {}
        for name in self.checks:
            answer, at = self._answers.get(name, (None, self._started_at))
            age_s = now - at
            if answer is None or age_s > self.stale_after_s:
                out[name] = f"no answer for {age_s:.0f} s (the check hangs; see the server log)"
            else:
                out[name] = answer
        return out

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._thread.stop()
