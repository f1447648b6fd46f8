"""Prometheus metrics of one app (its own registry, so apps and tests never share counts)."""

from __future__ import annotations

import collections
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, Metric

from grid.estimate import Estimate
from service.policy import fallback_kind

_LATENCY_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0,
                      2.5, 5.0, 10.0)


class Metrics:
    """The service's metrics.

    Attributes:
        registry: the collector registry ``/metrics`` exposes.
        request_seconds: HTTP request latency by route, feeder, method and status code.
        estimate_seconds: estimation latency by feeder, method used and outcome.
        auto_choices: which method answered ``auto`` requests.
        fallbacks: ``auto`` answers given by P2N2 because WLS could not, by reason.
        unobservable: snapshots that did not make the feeder observable.
        bad_data: measurements WLS removed as bad data.
        rejected: requests refused, by error code.
        warned: answers carrying a warning, by feeder and warning code (an answer counts
            once per code).
        overloaded: estimate requests refused with a 503 because the estimation queue
            was full, by feeder and reason.
        queue_waiting: estimates waiting for the estimation pool (read when scraped).

    With :meth:`watch_batchers`, ``/metrics`` also reads the estimate route's P2N2
    inferences and the snapshot rows they stacked, by feeder, when it is scraped.
    """

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry(auto_describe=True)
        self.request_seconds = Histogram(
            "dsse_http_request_duration_seconds", "HTTP request latency.",
            ["route", "feeder", "method", "status"], buckets=_LATENCY_BUCKETS_S, registry=r)
        self.estimate_seconds = Histogram(
            "dsse_estimate_duration_seconds", "Estimation latency per snapshot.",
            ["feeder", "method", "status"], buckets=_LATENCY_BUCKETS_S, registry=r)
        self.auto_choices = Counter(
            "dsse_auto_choices_total", "Method that answered an auto request.",
            ["feeder", "method"], registry=r)
        self.fallbacks = Counter(
            "dsse_auto_fallbacks_total", "Auto answers from P2N2 because WLS could not answer.",
            ["feeder", "reason"], registry=r)
        self.unobservable = Counter(
            "dsse_unobservable_snapshots_total", "Snapshots that leave the feeder unobservable.",
            ["feeder"], registry=r)
        self.bad_data = Counter(
            "dsse_bad_data_removed_total", "Measurements removed by WLS bad-data detection.",
            ["feeder"], registry=r)
        self.warned = Counter(
            "dsse_warned_answers_total", "Answers carrying a warning, by warning code.",
            ["feeder", "code"], registry=r)
        self.rejected = Counter(
            "dsse_rejected_requests_total", "Requests refused with a 4xx, by error code.",
            ["code"], registry=r)
        self.overloaded = Counter(
            "dsse_overload_rejected_requests", "Estimate requests refused with 503 and "
            "Retry-After (back-pressure), by feeder and reason.", ["feeder", "reason"],
            registry=r)
        self.queue_waiting = Gauge(
            "dsse_estimate_queue_waiting", "Estimates waiting for the estimation pool.",
            registry=r)
        # the labelled latency histograms of every request, by their labels: a dict look-up
        # instead of labels()'s checks and lock (1.4 us each)
        self._request_latency: dict[tuple[str, ...], Any] = {}
        self._estimate_latency: dict[tuple[str, ...], Any] = {}

    def request_latency(self, route: str, feeder: str, method: str, status: int) -> Any:
        """``request_seconds``'s child of these labels."""
        return _child(self._request_latency, self.request_seconds, route, feeder, method,
                      str(status))

    def estimate_latency(self, feeder: str, method: str, status: str) -> Any:
        """``estimate_seconds``'s child of these labels."""
        return _child(self._estimate_latency, self.estimate_seconds, feeder, method, status)

    def watch_pool(self, pending: Callable[[], int]) -> None:
        """Read the estimation pool's waiting jobs when scraped."""
        self.queue_waiting.set_function(lambda: float(pending()))

    def record_estimate(self, feeder: str, requested: str, est: Estimate) -> None:
        """Count one answered snapshot."""
        self.estimate_latency(feeder, est.method, "ok").observe(est.elapsed_ms / 1e3)
        if requested == "auto":
            self.auto_choices.labels(feeder, est.method).inc()
            kind = fallback_kind(est)
            if kind is not None:
                self.fallbacks.labels(feeder, kind).inc()
        if est.observable is False:
            self.unobservable.labels(feeder).inc()
        if est.wls is not None and est.wls.bad_data_removed:
            self.bad_data.labels(feeder).inc(len(est.wls.bad_data_removed))
        for code in {w["code"] for w in est.warnings}:
            self.warned.labels(feeder, code).inc()

    def record_estimates(self, feeder: str, requested: str, ests: Sequence[Estimate]) -> None:
        """Count the answered snapshots of a batch (as :meth:`record_estimate` each)."""
        latency: dict[str, Any] = {}
        for est in ests:
            child = latency.get(est.method)
            if child is None:
                child = latency[est.method] = self.estimate_seconds.labels(feeder, est.method,
                                                                          "ok")
            child.observe(est.elapsed_ms / 1e3)
        if requested == "auto":
            for method, n in collections.Counter(e.method for e in ests).items():
                self.auto_choices.labels(feeder, method).inc(n)
            kinds = collections.Counter(k for k in map(fallback_kind, ests) if k is not None)
            for kind, n in kinds.items():
                self.fallbacks.labels(feeder, kind).inc(n)
        unobservable = sum(e.observable is False for e in ests)
        if unobservable:
            self.unobservable.labels(feeder).inc(unobservable)
        removed = sum(len(e.wls.bad_data_removed) for e in ests if e.wls is not None)
        if removed:
            self.bad_data.labels(feeder).inc(removed)
        codes = collections.Counter(c for e in ests if e.warnings
                                    for c in {w["code"] for w in e.warnings})
        for code, n in codes.items():
            self.warned.labels(feeder, code).inc(n)

    def record_failure(self, feeder: str, requested: str, code: str, elapsed_s: float) -> None:
        """Count one snapshot that could not be estimated."""
        self.estimate_latency(feeder, requested, code).observe(elapsed_s)
        if code == "not_observable":
            self.unobservable.labels(feeder).inc()

    def watch_batchers(self, batchers: Callable[[], Mapping[str, Any]]) -> None:
        """Expose the counts of the inference batchers ``batchers()`` gives by feeder.

        Args:
            batchers: feeder name to its :class:`~service.batching.InferenceBatcher`.
        """
        self.registry.register(_BatcherCollector(batchers))

    def exposition(self) -> bytes:
        """The Prometheus text format."""
        return generate_latest(self.registry)


class _BatcherCollector:
    """The batchers' inference and row counts, read at scrape time (nothing per request)."""

    def __init__(self, batchers: Callable[[], Mapping[str, Any]]) -> None:
        self._batchers = batchers

    def collect(self) -> Iterator[Metric]:
        calls = CounterMetricFamily(
            "dsse_p2n2_batched_inferences", "P2N2 inferences run for the estimate route, each "
            "stacking the rows of concurrent requests.", labels=["feeder"])
        rows = CounterMetricFamily(
            "dsse_p2n2_batched_rows", "Snapshots estimated by those inferences (rows / "
            "inferences = the mean batch).", labels=["feeder"])
        for feeder, batcher in sorted(self._batchers().items()):
            calls.add_metric([feeder], batcher.calls)
            rows.add_metric([feeder], batcher.rows)
        yield calls
        yield rows


def _child(kept: dict[tuple[str, ...], Any], metric: Any, *labels: str) -> Any:
    """``metric.labels(*labels)``, kept in ``kept`` by its labels."""
    child = kept.get(labels)
    if child is None:
        child = kept[labels] = metric.labels(*labels)
    return child
