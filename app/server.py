"""How ``panoloc serve`` runs the app: uvicorn (h11) with a guard against held connections.

A client that opens a connection and sends part of a request, then nothing, used to keep its
socket forever: uvicorn's h11 protocol has no timeout for the request head nor for a stalled
body (its ``timeout_keep_alive`` only starts after a response, and any byte cancels it), and no
limit on open connections. ~20,000 such sockets took every file descriptor: ``/healthz`` and
``/query`` timed out, and asyncio logged an accept-error traceback per try (149 MB in 17 s).
Here, for every connection (`GuardedH11Protocol`):

- **request head**: one not complete within ``http_header_timeout_s`` of the connection (or
  of the previous response) is closed;
- **request body**: one that stalls (no byte for ``http_body_timeout_s`` while the app waits
  for more) is closed; while the app itself reads slowly (uvicorn paused the socket) the
  clock does not run;
- **connections**: above ``http_max_connections`` open connections, a new one closes the one
  that has waited longest for a request head (a held socket, or an idle keep-alive one), so a
  real client is served however many are held; when every connection is busy with a request,
  the new one is closed instead;
- **Content-Length with Transfer-Encoding** (RFC 9112 §6.1): h11 reads the body by the
  Transfer-Encoding; the connection is closed after the response, so that what a proxy in
  front read differently cannot smuggle a second request;
- idle keep-alive connections close after ``http_keep_alive_s`` (uvicorn's own timer).

`raise_open_files_limit` lifts the process's soft ``RLIMIT_NOFILE`` to its hard limit at
start-up (the soft one is often 1024), and `serve` caps ``http_max_connections`` to what that
limit leaves (the database, the index and the uploads need descriptors too). Repeated
identical log lines are throttled by `app.core.logs.RepeatFilter`. Behind a reverse proxy,
the proxy's own limits come first (README, "Running in production").
"""

from __future__ import annotations

import asyncio
import logging
import resource
from dataclasses import dataclass

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from app.core.config import Settings

logger = logging.getLogger(__name__)

#: File descriptors kept for everything but client connections (DB, index, uploads, logs).
RESERVED_FDS = 256


@dataclass(frozen=True)
class ConnectionLimits:
    header_timeout_s: float
    body_timeout_s: float
    max_connections: int


def raise_open_files_limit() -> int:
    """Raise the soft ``RLIMIT_NOFILE`` to the hard limit; returns the soft limit now."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard == resource.RLIM_INFINITY or soft == resource.RLIM_INFINITY or soft < hard:
        target = hard if hard != resource.RLIM_INFINITY else max(soft, 1 << 20)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError) as exc:  # a container may refuse: keep what there is
            logger.warning("could not raise the open-files limit from %d to %d: %s",
                           soft, target, exc)
    return int(soft)


def guarded_protocol(limits: ConnectionLimits) -> type[H11Protocol]:
    """uvicorn's h11 protocol with these limits (module docstring)."""
    return type("GuardedH11Protocol", (GuardedH11Protocol,), {"limits": limits})


class GuardedH11Protocol(H11Protocol):
    """uvicorn's `H11Protocol` with the request head and body timeouts, the connection
    limit and the close after a request with both Content-Length and Transfer-Encoding
    (module docstring). Subclassed per server by `guarded_protocol`."""

    limits = ConnectionLimits(header_timeout_s=10.0, body_timeout_s=30.0, max_connections=2048)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._head_timer: asyncio.TimerHandle | None = None
        self._body_timer: asyncio.TimerHandle | None = None
        self._last_data_at = 0.0
        # Shared by the connections of one server: those waiting for a request head, oldest
        # first (a dict keeps insertion order).
        if not hasattr(self.server_state, "panoloc_waiting"):
            self.server_state.panoloc_waiting = {}
        self._waiting: dict[GuardedH11Protocol, None] = self.server_state.panoloc_waiting

    # --- the connection's life -------------------------------------------------------------
    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._await_head()
        if len(self.connections) > self.limits.max_connections:
            victim = next((c for c in self._waiting if c is not self), self)
            logger.debug("%d connections open (PANOLOC_HTTP_MAX_CONNECTIONS=%d): closing %s",
                         len(self.connections), self.limits.max_connections,
                         "the new one" if victim is self else "the longest waiting one")
            victim._close()

    def connection_lost(self, exc) -> None:
        self._waiting.pop(self, None)
        self._cancel_timers()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        self._last_data_at = self.loop.time()
        super().data_received(data)

    def handle_events(self) -> None:
        before = self.cycle
        super().handle_events()
        if self.cycle is not before and self.cycle is not None:
            self._on_request_head()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing() and self.conn.their_state is h11.IDLE:
            self._await_head()

    # --- the guards --------------------------------------------------------------------------
    def _await_head(self) -> None:
        """Now waiting for a request head: evictable, and closed unless it comes in time."""
        self._waiting.pop(self, None)
        self._waiting[self] = None
        if self._head_timer is not None:
            self._head_timer.cancel()
        self._head_timer = self.loop.call_later(self.limits.header_timeout_s, self._head_late)

    def _on_request_head(self) -> None:
        self._waiting.pop(self, None)
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None
        names = {name for name, _ in self.headers}
        if b"content-length" in names and b"transfer-encoding" in names:
            # RFC 9112 §6.1: answer it, then close the connection.
            self.cycle.keep_alive = False
        if self.conn.their_state is h11.SEND_BODY:
            self._last_data_at = self.loop.time()
            self._arm_body_timer(self.limits.body_timeout_s)

    def _head_late(self) -> None:
        self._head_timer = None
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            logger.debug("no complete request head in %.0f s: connection closed",
                         self.limits.header_timeout_s)
            self._close()

    def _arm_body_timer(self, delay_s: float) -> None:
        if self._body_timer is not None:
            self._body_timer.cancel()
        self._body_timer = self.loop.call_later(delay_s, self._body_check)

    def _body_check(self) -> None:
        self._body_timer = None
        if self.transport.is_closing() or self.conn.their_state is not h11.SEND_BODY:
            return
        now = self.loop.time()
        if self.flow is not None and self.flow.read_paused:
            self._last_data_at = now  # the app reads slowly, not the client
        idle_s = now - self._last_data_at
        if idle_s >= self.limits.body_timeout_s:
            logger.debug("request body stalled for %.0f s: connection closed", idle_s)
            self._close()
        else:
            self._arm_body_timer(self.limits.body_timeout_s - idle_s)

    def _cancel_timers(self) -> None:
        for timer in (self._head_timer, self._body_timer):
            if timer is not None:
                timer.cancel()
        self._head_timer = self._body_timer = None

    def _close(self) -> None:
        self._waiting.pop(self, None)
        self._cancel_timers()
        if self.transport is None or self.transport.is_closing():
            return
        try:
            self.conn.send(h11.ConnectionClosed())
        except h11.LocalProtocolError:
            pass
        self.transport.close()


def connection_limits(settings: Settings, open_files: int) -> ConnectionLimits:
    """The guard's limits from the settings, ``http_max_connections`` capped to what
    ``open_files`` descriptors leave once `RESERVED_FDS` are kept back."""
    max_connections = settings.http_max_connections
    room = max(16, open_files - RESERVED_FDS)
    if max_connections > room:
        logger.warning("PANOLOC_HTTP_MAX_CONNECTIONS=%d is more than the open-files limit "
                       "(%d) leaves: %d connections at most (raise `ulimit -n`)",
                       max_connections, open_files, room)
        max_connections = room
    return ConnectionLimits(settings.http_header_timeout_s, settings.http_body_timeout_s,
                            max_connections)


def uvicorn_config(app, settings: Settings, host: str, port: int, open_files: int | None = None,
                   log_level: str | None = None):
    """uvicorn's `Config` for ``app`` with the guard of the settings (module docstring);
    ``open_files``: the open-files limit (default: the process's soft limit now)."""
    import uvicorn

    if open_files is None:
        open_files = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
    limits = connection_limits(settings, open_files)
    logger.info("HTTP: request head within %.0f s, body chunks within %.0f s, keep-alive "
                "%.0f s, at most %d connections (open-files limit %d)",
                limits.header_timeout_s, limits.body_timeout_s, settings.http_keep_alive_s,
                limits.max_connections, open_files)
    # log_config=None: uvicorn's loggers go through the one handler of app.core.logs.
    return uvicorn.Config(app, host=host, port=port,
                          log_level=log_level or settings.log_level.lower(), log_config=None,
                          http=guarded_protocol(limits),
                          timeout_keep_alive=settings.http_keep_alive_s,  # type: ignore[arg-type]
                          # The listen queue: connections the kernel holds before the accept.
                          backlog=2048)


def serve(app, settings: Settings, host: str, port: int) -> None:
    """Run ``app`` with uvicorn on ``host:port`` until stopped, the open-files limit raised
    first (module docstring)."""
    import uvicorn

    open_files = raise_open_files_limit()
    uvicorn.Server(uvicorn_config(app, settings, host, port, open_files)).run()
