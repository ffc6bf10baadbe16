"""The service's HTTP/1.1 connections: uvicorn's h11 protocol with limits it lacks.

uvicorn's protocols accept request heads of any size (httptools: a 100 MB head was read for
10 s, blocking the event loop), never time out a connection that is still sending its head
(slowloris), answer malformed requests in plain text, and at shutdown wait for streaming
responses and stalled uploads until the graceful timeout runs out. This protocol:

- refuses a request line + headers over ``max_header_bytes`` with 431 as soon as that many
  bytes are buffered (uvicorn's config must give h11 the same ``h11_max_incomplete_event_size``);
- closes, with 408, a connection that has not sent a complete head ``header_timeout_s`` after
  it opened or after its head's first byte;
- answers every protocol error with the service's JSON error body;
- at shutdown, ends streaming responses (the dashboard's event streams) and uploads whose body
  is still arriving at once, and lets requests being processed finish.

Request bodies are timed by :class:`activeface.server.middleware.BodyLimitMiddleware`.
"""

from __future__ import annotations

import asyncio
import http
import json
from collections.abc import Callable
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

#: How long a refused connection's remaining request bytes are read and dropped, so that the
#: client (still sending) reads the error instead of a connection reset.
DRAIN_S = 1.0


def error_bytes(status: int, code: str, message: str) -> bytes:
    """A complete HTTP/1.1 response with the service's JSON error body; it closes the connection."""
    body = json.dumps({"error": {"code": code, "message": message}}).encode()
    head = (
        f"HTTP/1.1 {status} {http.HTTPStatus(status).phrase}\r\n"
        "content-type: application/json\r\n"
        f"content-length: {len(body)}\r\n"
        "connection: close\r\n\r\n"
    )
    return head.encode("ascii") + body


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with the limits of the module docstring; configured by subclasses
    that :func:`guarded_protocol` makes (uvicorn instantiates the class itself)."""

    max_header_bytes: int = 64 * 1024
    header_timeout_s: float = 10.0

    def on_refused(self, reason: str) -> None:
        """Called once per refused connection (see :func:`guarded_protocol`)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._head_timer: asyncio.TimerHandle | None = None
        self._refused = False

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_head_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_head_timer()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self._refused:
            return  # draining what the client still sends after its error
        if self.conn.their_state is h11.IDLE:
            self._arm_head_timer()
        super().data_received(data)
        if self.conn.their_state is not h11.IDLE:
            self._disarm_head_timer()

    def send_400_response(self, msg: str) -> None:
        # h11 (built with max_header_bytes as its incomplete-event limit) raises the same
        # error for a head over the limit as for a malformed one: the buffer tells them apart.
        if len(self.conn.trailing_data[0]) > self.max_header_bytes:
            self._refuse(
                431,
                "headers_too_large",
                f"the request line and headers are larger than {self.max_header_bytes} bytes",
            )
        else:
            self._refuse(400, "bad_request", "the request is not valid HTTP/1.1")

    def shutdown(self) -> None:
        cycle = self.cycle
        if cycle is not None and not cycle.response_complete:
            streaming = cycle.response_started
            uploading = self.conn.their_state is h11.SEND_BODY
            if streaming or uploading:
                # Nobody waits for an event stream to end, and an upload that has not
                # arrived yet is no work in progress: end both now, not after the timeout.
                cycle.disconnected = True
                cycle.message_event.set()
                self.transport.close()
                return
        super().shutdown()

    def _arm_head_timer(self) -> None:
        if self._head_timer is None:
            self._head_timer = self.loop.call_later(self.header_timeout_s, self._head_timed_out)

    def _disarm_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_timed_out(self) -> None:
        self._head_timer = None
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            self._refuse(
                408,
                "request_timeout",
                f"no complete request head within {self.header_timeout_s:g} s",
            )

    def _refuse(self, status: int, code: str, message: str) -> None:
        self.on_refused(code if code != "request_timeout" else "header_timeout")
        self._refused = True
        self._disarm_head_timer()
        self._unset_keepalive_if_required()
        self.transport.write(error_bytes(status, code, message))
        if self.transport.can_write_eof():
            self.transport.write_eof()
        self.loop.call_later(DRAIN_S, self.transport.close)


def guarded_protocol(
    max_header_bytes: int,
    header_timeout_s: float,
    on_refused: Callable[[str], None] = lambda reason: None,
) -> type[H11Protocol]:
    """The protocol class for ``uvicorn.Config(http=...)``; ``on_refused(reason)`` counts each
    refusal (reason: ``headers_too_large``, ``header_timeout`` or ``bad_request``)."""
    namespace = {
        "max_header_bytes": max_header_bytes,
        "header_timeout_s": header_timeout_s,
        "on_refused": lambda self, reason: on_refused(reason),
    }
    return type("ConfiguredGuardedH11Protocol", (GuardedH11Protocol,), namespace)
