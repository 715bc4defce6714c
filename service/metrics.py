"""Prometheus metrics of the service, in one registry that /metrics exposes."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

_LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.04, 0.08, 0.16, 0.5, 1.0)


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
                                     registry=self.registry)
        self.active_streams = Gauge("mgcn_active_streams", "open websocket streams", registry=self.registry)
        self.shed = Counter("mgcn_shed_total", "requests refused because the queue was full", ["model"],
                            registry=self.registry)


METRICS = ServiceMetrics()
