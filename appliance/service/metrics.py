"""Service metrics in the Prometheus text format, and the local HTTP endpoint that serves them.

A few dozen lines of our own rather than ``prometheus_client``: three metric types are needed
(counter, gauge, histogram, each with labels), the text format is small and stable
(https://prometheus.io/docs/instrumenting/exposition_formats/), and the appliance keeps one
dependency less. The endpoint is the standard library's ``ThreadingHTTPServer`` in a daemon
thread, bound to 127.0.0.1 unless configured otherwise:

- ``GET /metrics``: Prometheus text format 0.0.4;
- ``GET /health``: a JSON document (200 when healthy, 503 when degraded or hung);
- anything else: 404.
"""

from __future__ import annotations

import json
import logging
import math
import threading
from collections.abc import Callable, Iterable, Sequence
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

log = logging.getLogger("appliance.service.metrics")

LabelValues = tuple[str, ...]
# Seconds: from a few milliseconds (one request) to tens of seconds (a target held by a PLC outage).
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
INLIER_BUCKETS = (4, 8, 12, 16, 24, 32, 48, 64, 96, 128, 256, 512)


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _fmt(value: float) -> str:
    if math.isinf(value):
        return "+Inf" if value > 0 else "-Inf"
    if math.isnan(value):
        return "NaN"
    if float(value).is_integer() and abs(value) < 1e15:
        return str(int(value))
    return repr(float(value))


def _labels(names: Sequence[str], values: Sequence[str], extra: str = "") -> str:
    parts = [f'{n}="{_escape(v)}"' for n, v in zip(names, values, strict=True)]
    if extra:
        parts.append(extra)
    return "{" + ",".join(parts) + "}" if parts else ""


class _Metric:
    kind = "untyped"

    def __init__(self, name: str, doc: str, labels: Sequence[str] = ()) -> None:
        self.name = name
        self.doc = doc
        self.label_names = tuple(labels)
        self._lock = threading.Lock()

    def header(self) -> list[str]:
        return [f"# HELP {self.name} {self.doc}", f"# TYPE {self.name} {self.kind}"]

    def render(self) -> list[str]:
        raise NotImplementedError


class CounterMetric(_Metric):
    kind = "counter"

    def __init__(self, name: str, doc: str, labels: Sequence[str] = (), initial: Iterable[LabelValues] = ()) -> None:
        super().__init__(name, doc, labels)
        self._values: dict[LabelValues, float] = {tuple(v): 0.0 for v in initial}

    def inc(self, *labels: str, amount: float = 1.0) -> None:
        with self._lock:
            self._values[labels] = self._values.get(labels, 0.0) + amount

    def value(self, *labels: str) -> float:
        with self._lock:
            return self._values.get(labels, 0.0)

    def render(self) -> list[str]:
        with self._lock:
            items = sorted(self._values.items())
        return self.header() + [f"{self.name}{_labels(self.label_names, k)} {_fmt(v)}" for k, v in items]


class GaugeMetric(_Metric):
    """A gauge read from ``fn`` at every scrape: {label values: value}, or a single number."""

    kind = "gauge"

    def __init__(
        self, name: str, doc: str, fn: Callable[[], float | dict[LabelValues, float]], labels: Sequence[str] = ()
    ) -> None:
        super().__init__(name, doc, labels)
        self._fn = fn

    def render(self) -> list[str]:
        try:
            got = self._fn()
        except Exception:  # a scrape must never fail because one reading did
            log.debug("gauge %s: reading failed", self.name, exc_info=True)
            return []
        items = sorted(got.items()) if isinstance(got, dict) else [((), float(got))]
        return self.header() + [f"{self.name}{_labels(self.label_names, k)} {_fmt(v)}" for k, v in items]


class HistogramMetric(_Metric):
    kind = "histogram"

    def __init__(
        self,
        name: str,
        doc: str,
        buckets: Sequence[float],
        labels: Sequence[str] = (),
        initial: Iterable[LabelValues] = (),
    ) -> None:
        super().__init__(name, doc, labels)
        self.buckets = tuple(sorted(buckets))
        self._series: dict[LabelValues, list[float]] = {}  # bucket counts..., count, sum
        for v in initial:
            self._series[tuple(v)] = [0.0] * (len(self.buckets) + 2)

    def observe(self, value: float, *labels: str) -> None:
        with self._lock:
            s = self._series.setdefault(labels, [0.0] * (len(self.buckets) + 2))
            for i, b in enumerate(self.buckets):
                if value <= b:
                    s[i] += 1
            s[-2] += 1
            s[-1] += value

    def means(self) -> dict[LabelValues, tuple[float, float]]:
        """(count, mean) per label values."""
        with self._lock:
            return {k: (v[-2], v[-1] / v[-2] if v[-2] else 0.0) for k, v in self._series.items()}

    def count(self, *labels: str) -> float:
        with self._lock:
            s = self._series.get(labels)
            return s[-2] if s else 0.0

    def render(self) -> list[str]:
        with self._lock:
            items = sorted((k, list(v)) for k, v in self._series.items())
        out = self.header()
        for k, s in items:
            for b, c in zip(self.buckets, s, strict=False):
                le = 'le="' + _fmt(b) + '"'
                out.append(f"{self.name}_bucket{_labels(self.label_names, k, le)} {_fmt(c)}")
            inf = 'le="+Inf"'
            out.append(f"{self.name}_bucket{_labels(self.label_names, k, inf)} {_fmt(s[-2])}")
            out.append(f"{self.name}_count{_labels(self.label_names, k)} {_fmt(s[-2])}")
            out.append(f"{self.name}_sum{_labels(self.label_names, k)} {_fmt(s[-1])}")
        return out


class MetricsRegistry:
    def __init__(self) -> None:
        self._metrics: list[_Metric] = []

    def add(self, metric: _Metric) -> Any:
        self._metrics.append(metric)
        return metric

    def render(self) -> str:
        lines: list[str] = []
        for m in self._metrics:
            lines.extend(m.render())
        return "\n".join(lines) + "\n"


class HealthServer:
    """``/metrics`` and ``/health`` over HTTP in a daemon thread. ``health()`` returns (healthy, document)."""

    def __init__(
        self, host: str, port: int, metrics: Callable[[], str], health: Callable[[], tuple[bool, dict[str, Any]]]
    ) -> None:
        metrics_fn, health_fn = metrics, health

        class Handler(BaseHTTPRequestHandler):
            server_version = "gangue"

            def do_GET(self) -> None:
                path = self.path.split("?", 1)[0]
                try:
                    if path == "/metrics":
                        body, ctype, code = metrics_fn().encode(), "text/plain; version=0.0.4; charset=utf-8", 200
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

        self._server = ThreadingHTTPServer((host, port), Handler)
        self._server.daemon_threads = True
        addr = self._server.server_address
        self.host, self.port = str(addr[0]), int(addr[1])
        self._thread = threading.Thread(target=self._server.serve_forever, name="gangue-http", daemon=True)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)
