"""Service metrics in the Prometheus text format (served by ``appliance/service/web.py``).

The metrics are ``prometheus_client``'s (the Prometheus project's own client): counters, histograms and
the exposition come from it, and so do the standard process metrics (``process_resident_memory_bytes``,
``process_cpu_seconds_total``, ``process_open_fds``, ``process_start_time_seconds``, ...), the
interpreter's (``python_info``) and the garbage collector's (``python_gc_*``). Each ``Service`` has a
``MetricsRegistry`` of its own, with those collectors on it, never the library's global registry: two
services in one process (the tests, the demo's restarts) do not collide. The classes here keep the
appliance's calls small: ``CounterMetric``/``HistogramMetric`` are fed by the pipeline,
``GaugeMetric``/``CallbackCounter`` read a value at every scrape. The library's ``*_created``
series are left out: every series exposed is one of the documented names.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Sequence
from typing import TypeVar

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

log = logging.getLogger("appliance.service.metrics")

LabelValues = tuple[str, ...]
# Seconds, from a few milliseconds (one request) to tens of seconds (a target held by a PLC outage); finer
# from 50 to 350 ms, where one match (tens of ms) and trigger to written (a few hundred) lie on a 2-core CPU.
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.25, 0.35, 0.5, 0.75, 1.0, 2.5, 5.0, 10.0, 30.0)
INLIER_BUCKETS = (4, 8, 12, 16, 24, 32, 48, 64, 96, 128, 256, 512)
CONTENT_TYPE = CONTENT_TYPE_PLAIN_0_0_4  # generate_latest's text for ASCII names is format 0.0.4 (any Prometheus)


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
