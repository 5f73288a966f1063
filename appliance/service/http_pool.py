"""The HTTP server under the service's endpoint (``appliance/service/web.py``): the standard library's
``HTTPServer`` with a fixed pool of worker threads.

One request per connection (HTTP/1.0). A connection has ``REQUEST_TIMEOUT_S`` in all, from accept to
the last byte of the answer: every socket read and write times out, and the accept loop shuts down a
connection past that deadline (a client trickling a byte at a time holds a worker no longer). At most
``HTTP_WORKERS`` connections are served at once; one more is answered 503 at once and closed from the
accept loop, so a flood of connections never creates a thread.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, HTTPServer
from typing import Any

log = logging.getLogger("appliance.service.http_pool")

# A scrape or a health probe is a few kilobytes on a local link: 5 s is ample for a real client.
REQUEST_TIMEOUT_S = 5.0
# Prometheus, a health probe and an operator's curl at once, with room to spare.
HTTP_WORKERS = 4
_BUSY = (  # the answer to a connection beyond HTTP_WORKERS, sent from the accept loop
    b"HTTP/1.0 503 Service Unavailable\r\nContent-Type: text/plain\r\nContent-Length: 5\r\nRetry-After: 1\r\n\r\nbusy\n"
)


class PoolServer(HTTPServer):
    """``HTTPServer`` whose connections are served by ``workers`` threads started with it, each
    connection within ``timeout_s`` from accept; beyond ``workers`` at once, answered 503 and closed."""

    request_queue_size = 64  # the listen backlog: a burst of connects is refused by us, not stalled by the kernel

    def __init__(
        self, address: tuple[str, int], handler: type[BaseHTTPRequestHandler], workers: int, timeout_s: float
    ) -> None:
        super().__init__(address, handler)
        self.workers = workers
        self.timeout_s = timeout_s
        self.refused = 0  # connections answered 503 because every worker was busy
        self.timed_out = 0  # connections shut down at their deadline
        self._lock = threading.Lock()
        self._deadlines: dict[socket.socket, float] = {}  # connections accepted and not yet closed
        self._jobs: queue.SimpleQueue[tuple[socket.socket, Any] | None] = queue.SimpleQueue()
        self._threads = [
            threading.Thread(target=self._work, name=f"gangue-http-{i}", daemon=True) for i in range(workers)
        ]

    def serve_forever(self, poll_interval: float = 0.5) -> None:
        for t in self._threads:
            t.start()
        super().serve_forever(poll_interval)

    @property
    def threads(self) -> list[threading.Thread]:
        return list(self._threads)

    @property
    def serving(self) -> int:
        """Connections handed to a worker and not yet closed."""
        with self._lock:
            return len(self._deadlines)

    def process_request(self, request: Any, client_address: Any) -> None:
        """In the accept loop: hand the connection to a worker, or answer 503 when all are busy."""
        with self._lock:
            busy = len(self._deadlines) >= self.workers
            if not busy:
                self._deadlines[request] = time.monotonic() + self.timeout_s
        if busy:
            self.refused += 1
            log.debug("http %s refused: %d connections being served", client_address[0], self.workers)
            with contextlib.suppress(OSError):
                request.setblocking(False)  # never wait on a client that does not read
                request.send(_BUSY)
            self.shutdown_request(request)
            return
        self._jobs.put((request, client_address))

    def _work(self) -> None:
        while (job := self._jobs.get()) is not None:
            request, client_address = job
            try:
                self.finish_request(request, client_address)
            except Exception:
                self.handle_error(request, client_address)
            finally:
                with self._lock:
                    self._deadlines.pop(request, None)
                self.shutdown_request(request)

    def service_actions(self) -> None:
        """Between accepts (at least every poll interval): shut down connections past their deadline; the
        worker's blocked read or write then fails and it moves on."""
        now = time.monotonic()
        with self._lock:
            late = [s for s, deadline in self._deadlines.items() if now >= deadline]
            for s in late:
                del self._deadlines[s]
        for s in late:
            self.timed_out += 1
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)

    def handle_error(self, request: Any, client_address: Any) -> None:
        log.debug("http %s: connection failed", client_address[0], exc_info=True)

    def server_close(self) -> None:
        super().server_close()
        with self._lock:
            open_now = list(self._deadlines)
        for s in open_now:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
        started = [t for t in self._threads if t.ident is not None]
        for _ in started:
            self._jobs.put(None)
        for t in started:
            t.join(timeout=self.timeout_s)
