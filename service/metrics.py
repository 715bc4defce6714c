"""Prometheus metrics of the service, in one registry that /metrics exposes.

With several workers (PROMETHEUS_MULTIPROC_DIR set before start-up, as mgcn-serve --workers does) every
worker writes its values to files there and /metrics, on any worker, reports the sum over all of them.
"""

from __future__ import annotations

import os
from pathlib import Path

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.multiprocess import MultiProcessCollector

if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):  # the metric files go there from the first metric on
    Path(os.environ["PROMETHEUS_MULTIPROC_DIR"]).mkdir(parents=True, exist_ok=True)

_LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.04, 0.08, 0.16, 0.5, 1.0)
_COVERAGE_BUCKETS = (0.5, 0.7, 0.8, 0.85, 0.875, 0.9, 0.925, 0.95, 0.975, 0.99, 1.0)
REPORTED_MS = (80, 160, 320, 400, 560, 1000)  # the future times the radii's coverage is counted at


class ServiceMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter("mgcn_requests_total", "HTTP requests by route and status",
                                ["route", "status"], registry=self.registry)
        self.request_seconds = Histogram("mgcn_request_seconds", "HTTP request latency, whole handling",
                                         ["route"], buckets=_LATENCY_BUCKETS, registry=self.registry)
        self.queue_seconds = Histogram("mgcn_queue_seconds", "time a window waited for its batch",
                                       ["model"], buckets=_LATENCY_BUCKETS, registry=self.registry)
        self.inference_seconds = Histogram("mgcn_inference_seconds", "onnxruntime time per batch",
                                           ["model"], buckets=_LATENCY_BUCKETS, registry=self.registry)
        self.batch_size = Histogram("mgcn_batch_size", "windows per onnxruntime call", ["model"],
                                    buckets=(1, 2, 4, 8, 16, 32, 64, 128), registry=self.registry)
        self.stream_prediction_seconds = Histogram("mgcn_stream_prediction_seconds",
                                                   "websocket: pose received -> its prediction ready to send",
                                                   ["model"], buckets=_LATENCY_BUCKETS, registry=self.registry)
        self.stream_messages = Counter("mgcn_stream_messages_total", "websocket messages by type",
                                       ["type"], registry=self.registry)
        self.predictions = Counter("mgcn_predictions_total", "predictions returned", ["model"],
                                   registry=self.registry)
        self.active_sessions = Gauge("mgcn_active_sessions", "sessions with a sliding window",
                                     registry=self.registry, multiprocess_mode="max")  # a shared store's count
        self.active_streams = Gauge("mgcn_active_streams", "open websocket streams", registry=self.registry,
                                    multiprocess_mode="livesum")
        self.radii_scored = Counter("mgcn_radii_scored_total", "predictions whose radii were scored when their true "
                                    "pose arrived (streams and sessions), by future time", ["model", "ms"],
                                    registry=self.registry)
        self.radii_covered = Counter("mgcn_radii_covered_total", "their summed fractions of joints inside the radius: "
                                     "covered / scored is the observed coverage", ["model", "ms"],
                                     registry=self.registry)
        self.stream_coverage = Histogram("mgcn_stream_observed_coverage", "a websocket stream's observed coverage of "
                                         "its radii when it closed, by future time", ["model", "ms"],
                                         buckets=_COVERAGE_BUCKETS, registry=self.registry)
        self.loop_lag = Histogram("mgcn_event_loop_lag_seconds", "how much later than asked the event loop ran a "
                                  "timer (sampled every 0.25 s): time its callbacks wait for the loop",
                                  buckets=_LATENCY_BUCKETS, registry=self.registry)
        self.loop_cpu = Counter("mgcn_event_loop_cpu_seconds_total", "CPU time of the event loop's thread (the "
                                "service's own work; the model runs in the inference lanes' threads)",
                                registry=self.registry)
        self.shed = Counter("mgcn_shed_total", "requests refused because the queue was full", ["model"],
                            registry=self.registry)

    def exposition(self) -> bytes:
        """The Prometheus text of this process, or of every worker in multiprocess mode."""
        if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
            registry = CollectorRegistry()
            MultiProcessCollector(registry)
            return generate_latest(registry)
        return generate_latest(self.registry)


METRICS = ServiceMetrics()
