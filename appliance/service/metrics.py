"""Service metrics in the Prometheus text format, and the local HTTP endpoint that serves them.

The metrics are ``prometheus_client``'s (the Prometheus project's own client): counters, histograms and
the exposition come from it, and so do the standard process metrics (``process_resident_memory_bytes``,
``process_cpu_seconds_total``, ``process_open_fds``, ``process_start_time_seconds``, ...), the
interpreter's (``python_info``) and the garbage collector's (``python_gc_*``). Each ``Service`` has a
``MetricsRegistry`` of its own, with those collectors on it, never the library's global registry: two
services in one process (the tests, the demo's restarts) do not collide. The classes here keep the
appliance's calls small: ``CounterMetric``/``HistogramMetric`` are fed by the pipeline,
``GaugeMetric``/``CallbackCounter`` read a value at every scrape. The library's ``*_created``
series are left out: every series exposed is one of the documented names.

The endpoint is the standard library's ``HTTPServer`` with a fixed pool of worker threads, bound to
127.0.0.1 unless configured otherwise (any other address is logged as a warning: the endpoint has no
authentication):

- ``GET /metrics``: Prometheus text format 0.0.4;
- ``GET /health``: a JSON document (200 when healthy, 503 when degraded or hung);
- anything else: 404.

One request per connection (HTTP/1.0). A connection has ``REQUEST_TIMEOUT_S`` in all, from accept to
the last byte of the answer: every socket read and write times out, and the accept loop shuts down a
connection past that deadline (a client trickling a byte at a time holds a worker no longer). At most
``HTTP_WORKERS`` connections are served at once; one more is answered 503 at once and closed from the
accept loop, so a flood of connections never creates a thread.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import socket
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from http.server import BaseHTTPRequestHandler, HTTPServer
from typing import Any, TypeVar

from prometheus_client import (
    CollectorRegistry,
    Counter,
    GCCollector,
    Histogram,
    PlatformCollector,
    ProcessCollector,
    generate_latest,
)
from prometheus_client.exposition import CONTENT_TYPE_PLAIN_0_0_4
from prometheus_client.metrics_core import CounterMetricFamily, GaugeMetricFamily, Metric

from appliance.base.net import is_loopback

log = logging.getLogger("appliance.service.metrics")

LabelValues = tuple[str, ...]
# Seconds, from a few milliseconds (one request) to tens of seconds (a target held by a PLC outage); finer
# from 50 to 350 ms, where one match (tens of ms) and trigger to written (a few hundred) lie on a 2-core CPU.
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.25, 0.35, 0.5, 0.75, 1.0, 2.5, 5.0, 10.0, 30.0)
INLIER_BUCKETS = (4, 8, 12, 16, 24, 32, 48, 64, 96, 128, 256, 512)
CONTENT_TYPE = CONTENT_TYPE_PLAIN_0_0_4  # generate_latest's text for ASCII names is format 0.0.4 (any Prometheus)
# A scrape or a health probe is a few kilobytes on a local link: 5 s is ample for a real client.
REQUEST_TIMEOUT_S = 5.0
# Prometheus, a health probe and an operator's curl at once, with room to spare.
HTTP_WORKERS = 4
_BUSY = (  # the answer to a connection beyond HTTP_WORKERS, sent from the accept loop
    b"HTTP/1.0 503 Service Unavailable\r\nContent-Type: text/plain\r\nContent-Length: 5\r\nRetry-After: 1\r\n\r\nbusy\n"
)


def _without_created(families: Iterable[Metric]) -> list[Metric]:
    """The families with the library's ``*_created`` samples (time of the first observation) taken out."""
    out = list(families)
    for family in out:
        family.samples = [s for s in family.samples if not s.name.endswith("_created")]
    return out


class _Metric:
    """One metric family: a collector for ``MetricsRegistry.add``."""

    def __init__(self, name: str, doc: str, labels: Sequence[str] = ()) -> None:
        if not doc.strip():
            raise ValueError(f"metric {name}: no help text (every metric is documented)")
        self.name = name
        self.doc = doc
        self.label_names = tuple(labels)

    def describe(self) -> list[Metric]:
        """The family without samples: what the registry checks names against, without reading a value."""
        raise NotImplementedError

    def collect(self) -> list[Metric]:
        raise NotImplementedError


class CounterMetric(_Metric):
    """A counter the pipeline increments; ``name`` is its exposition name and ends in ``_total``.
    ``initial``: label values exposed at 0 before their first event."""

    def __init__(self, name: str, doc: str, labels: Sequence[str] = (), initial: Iterable[LabelValues] = ()) -> None:
        super().__init__(_counter_name(name), doc, labels)
        self._counter = Counter(name, doc, self.label_names, registry=None)
        for values in initial:
            self._counter.labels(*values)

    def inc(self, *labels: str, amount: float = 1.0) -> None:
        (self._counter.labels(*labels) if labels else self._counter).inc(amount)

    def value(self, *labels: str) -> float:
        want = dict(zip(self.label_names, labels, strict=True))
        for family in self._counter.collect():
            for s in family.samples:
                if s.name == self.name and s.labels == want:
                    return float(s.value)
        return 0.0

    def describe(self) -> list[Metric]:
        return list(self._counter.describe())

    def collect(self) -> list[Metric]:
        return _without_created(self._counter.collect())


Reading = Callable[[], float | dict[LabelValues, float]]


class _ReadMetric(_Metric):
    """A metric read from ``fn`` at every scrape: {label values: value}, or a single number. A reading that
    fails leaves the metric out of that scrape (a scrape never fails for one reading)."""

    _family: type[GaugeMetricFamily] | type[CounterMetricFamily]

    def __init__(self, name: str, doc: str, fn: Reading, labels: Sequence[str] = ()) -> None:
        super().__init__(name, doc, labels)
        self._fn = fn

    def describe(self) -> list[Metric]:
        return [self._family(self.name, self.doc, labels=self.label_names)]

    def collect(self) -> list[Metric]:
        try:
            got = self._fn()
        except Exception:
            log.debug("metric %s: reading failed", self.name, exc_info=True)
            return []
        family = self._family(self.name, self.doc, labels=self.label_names)
        for values, v in sorted(got.items()) if isinstance(got, dict) else [((), got)]:
            family.add_metric(values, float(v))
        return [family]


class GaugeMetric(_ReadMetric):
    """A gauge read from ``fn`` at every scrape."""

    _family = GaugeMetricFamily


class CallbackCounter(_ReadMetric):
    """A counter kept elsewhere (the PLC link's, the spool's), read from ``fn`` at every scrape; ``name``
    ends in ``_total``."""

    _family = CounterMetricFamily

    def __init__(self, name: str, doc: str, fn: Reading, labels: Sequence[str] = ()) -> None:
        super().__init__(_counter_name(name), doc, fn, labels)


def _counter_name(name: str) -> str:
    if not name.endswith("_total"):
        raise ValueError(f"counter {name}: a counter's name ends in _total")
    return name


class HistogramMetric(_Metric):
    def __init__(
        self,
        name: str,
        doc: str,
        buckets: Sequence[float],
        labels: Sequence[str] = (),
        initial: Iterable[LabelValues] = (),
    ) -> None:
        super().__init__(name, doc, labels)
        self.buckets = tuple(sorted(float(b) for b in buckets))
        self._hist = Histogram(name, doc, self.label_names, buckets=self.buckets, registry=None)
        for values in initial:
            self._hist.labels(*values)

    def observe(self, value: float, *labels: str) -> None:
        (self._hist.labels(*labels) if labels else self._hist).observe(value)

    def _count_sum(self) -> dict[LabelValues, list[float]]:
        out: dict[LabelValues, list[float]] = {}
        for family in self._hist.collect():
            for s in family.samples:
                suffix = s.name.removeprefix(self.name)
                if suffix in ("_count", "_sum"):
                    key = tuple(s.labels[n] for n in self.label_names)
                    out.setdefault(key, [0.0, 0.0])[1 if suffix == "_sum" else 0] = float(s.value)
        return out

    def means(self) -> dict[LabelValues, tuple[float, float]]:
        """(count, mean) per label values."""
        return {k: (n, total / n if n else 0.0) for k, (n, total) in self._count_sum().items()}

    def count(self, *labels: str) -> float:
        return self._count_sum().get(labels, [0.0, 0.0])[0]

    def describe(self) -> list[Metric]:
        return list(self._hist.describe())

    def collect(self) -> list[Metric]:
        return _without_created(self._hist.collect())


M = TypeVar("M", bound=_Metric)


class MetricsRegistry:
    """The metrics of one service: a ``prometheus_client`` registry of its own, with the process,
    interpreter and garbage-collector collectors on it, and the service's metrics added in order."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        ProcessCollector(registry=self.registry)
        PlatformCollector(registry=self.registry)
        GCCollector(registry=self.registry)  # registers itself on CPython only

    def add(self, metric: M) -> M:
        """Register ``metric``; a name already taken raises ``ValueError``."""
        self.registry.register(metric)
        return metric

    def sample(self, name: str, labels: dict[str, str] | None = None) -> float | None:
        """The value of one exposed sample (``gangue_targets_total``, ``x_bucket`` with ``le``, ...), None if absent."""
        return self.registry.get_sample_value(name, labels)

    def render(self) -> str:
        """The exposition, Prometheus text format 0.0.4 (``CONTENT_TYPE``)."""
        return generate_latest(self.registry).decode()


class _PoolServer(HTTPServer):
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


class HealthServer:
    """``/metrics`` and ``/health`` over HTTP: an accept thread and ``workers`` handler threads, each
    connection within ``timeout_s``. ``health()`` returns (healthy, document)."""

    def __init__(
        self,
        host: str,
        port: int,
        metrics: Callable[[], str],
        health: Callable[[], tuple[bool, dict[str, Any]]],
        *,
        workers: int = HTTP_WORKERS,
        timeout_s: float = REQUEST_TIMEOUT_S,
    ) -> None:
        metrics_fn, health_fn = metrics, health

        class Handler(BaseHTTPRequestHandler):
            server_version = "gangue"
            timeout = timeout_s  # every read and write of the connection (set again by StreamRequestHandler)

            def do_GET(self) -> None:
                path = self.path.split("?", 1)[0]
                try:
                    if path == "/metrics":
                        body, ctype, code = metrics_fn().encode(), CONTENT_TYPE, 200
                    elif path in ("/health", "/healthz"):
                        ok, doc = health_fn()
                        body = (json.dumps(doc, indent=1, sort_keys=True, default=str) + "\n").encode()
                        ctype, code = "application/json", 200 if ok else 503
                    else:
                        body, ctype, code = b"not found: try /metrics or /health\n", "text/plain", 404
                except Exception as exc:  # never take the service down from here
                    log.exception("health endpoint %s failed", path)
                    body, ctype, code = f"internal error: {exc}\n".encode(), "text/plain", 500
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, format: str, *args: Any) -> None:
                log.debug("http %s " + format, self.client_address[0], *args)

        self._server = _PoolServer((host, port), Handler, workers, timeout_s)
        addr = self._server.server_address
        self.host, self.port = str(addr[0]), int(addr[1])
        if not is_loopback(self.host):
            log.warning(
                "health and metrics endpoint on %s:%d, beyond loopback: it has no authentication", self.host, self.port
            )
        self._thread = threading.Thread(target=self._server.serve_forever, name="gangue-http", daemon=True)

    @property
    def refused(self) -> int:
        """Connections answered 503 because every worker was busy."""
        return self._server.refused

    @property
    def timed_out(self) -> int:
        """Connections shut down at their deadline."""
        return self._server.timed_out

    @property
    def threads(self) -> list[threading.Thread]:
        """The accept thread and the workers: every thread the endpoint runs."""
        return [self._thread, *self._server.threads]

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)
