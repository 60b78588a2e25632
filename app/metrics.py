"""Every Prometheus metric the service exports, declared here and nowhere else, on one
:class:`~prometheus_client.CollectorRegistry` per app (tests build many apps): the frame path's
(:class:`Metrics`, also the scheduler's observer), admission's (:meth:`Metrics.bind_admission`) and the
connection layer's (:class:`ConnectionMetrics`, filled by :mod:`app.http.connection`)."""

from __future__ import annotations

from typing import Callable, Optional

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

from .scheduler import SchedulerObserver

_TIME_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)


class Metrics(SchedulerObserver):
    """Every metric the service exports; also the scheduler's observer."""

    def __init__(self, max_batch_size: int = 8):
        self.registry = r = CollectorRegistry(auto_describe=True)
        self.requests = Counter("silica_requests_total", "HTTP requests by route template, method and status",
                                ["route", "method", "status"], registry=r)
        self.request_seconds = Histogram("silica_request_duration_seconds", "HTTP request duration by route",
                                         ["route"], buckets=_TIME_BUCKETS, registry=r)
        self.queue_depth = Gauge("silica_queue_depth", "frames waiting for the model", registry=r)
        self.running = Gauge("silica_batch_running", "frames in the model right now", registry=r)
        self.ready = Gauge("silica_ready", "1 when the model is loaded and warmed and the service not draining",
                           registry=r)
        self.streams = Gauge("silica_stream_sessions", "open WebSocket stream sessions", registry=r)
        self.inflight = Gauge("silica_inflight_requests", "HTTP predict requests being answered", registry=r)
        size_buckets = sorted({1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64, max_batch_size})
        self.batch_size = Histogram("silica_batch_size", "frames per model call", buckets=size_buckets, registry=r)
        self.stage_seconds = {
            stage: Histogram(f"silica_{stage}_seconds", text, buckets=_TIME_BUCKETS, registry=r)
            for stage, text in (
                ("queue", "time a frame waited for its batch to start"),
                ("compute", "model time per batch"),
                ("decode", "image / depth decoding and validation per frame"),
                ("postprocess", "unpad, resize, alignment, fusion, back-projection per frame"),
                ("encode", "output encoding (codecs + base64) per frame"),
            )
        }
        self.rejected = Counter("silica_rejected_total", "frames refused at the door", ["reason"], registry=r)
        self.expired = Counter("silica_expired_total", "frames whose deadline passed before compute", registry=r)
        self.cancelled = Counter("silica_cancelled_total", "queued frames dropped because the client went away",
                                 registry=r)
        self.superseded = Counter("silica_superseded_total", "stream frames replaced by a newer one", registry=r)
        self.batch_failures = Counter("silica_batch_failures_total", "model calls that raised", registry=r)
        self.stream_frames = Counter("silica_stream_frames_total", "stream frames by outcome", ["outcome"], registry=r)
        for reason in ("queue_full", "shutting_down", "not_ready"):
            self.rejected.labels(reason)

    def bind_queue(self, depth: Callable[[], float], running: Callable[[], float]) -> None:
        self.queue_depth.set_function(depth)
        self.running.set_function(running)

    def bind_admission(self, admission) -> None:
        """The gauges of :class:`app.admission.Admission` (its pixel budget) and its heap trims."""
        r, pixels = self.registry, admission.pixels
        Gauge("silica_pixels_in_flight", "image pixels admitted and not yet answered (SILICA_MAX_PIXELS_IN_FLIGHT)",
              registry=r).set_function(lambda: pixels.in_flight)
        Gauge("silica_pixels_waiting", "image pixels waiting for room", registry=r).set_function(lambda: pixels.waiting)
        Gauge("silica_pixels_in_flight_max", "most image pixels in flight at once since the start",
              registry=r).set_function(lambda: pixels.peak)
        self.malloc_trims = Counter("silica_malloc_trims_total", "heap memory handed back after large frames",
                                    registry=r)

    def observe_stage(self, stage: str, seconds: float) -> None:
        self.stage_seconds[stage].observe(max(0.0, seconds))

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.registry), CONTENT_TYPE_LATEST

    # --- SchedulerObserver

    def on_batch(self, size: int, compute_s: float) -> None:
        self.batch_size.observe(size)
        self.stage_seconds["compute"].observe(compute_s)

    def on_start(self, queue_s: float) -> None:
        self.stage_seconds["queue"].observe(queue_s)

    def on_drop(self, reason: str) -> None:
        if reason == "expired":
            self.expired.inc()
        elif reason == "cancelled":
            self.cancelled.inc()
        elif reason == "superseded":
            self.superseded.inc()
        elif reason == "shutting_down":
            self.rejected.labels("shutting_down").inc()

    def on_reject(self, reason: str) -> None:
        self.rejected.labels(reason).inc()

    def on_failure(self, size: int) -> None:  # noqa: ARG002 (the scheduler's observer protocol)
        self.batch_failures.inc()


class ConnectionMetrics:
    """``silica_connection_errors_total{reason}`` (answers written by :class:`app.http.connection.GuardMixin`) and
    ``silica_open_connections`` (HTTP and WebSocket), on the app's registry."""

    REASONS = ("idle_timeout", "header_timeout", "body_timeout", "headers_too_large", "too_many_connections",
               "bad_framing", "half_closed_mid_request", "client_gone")

    def __init__(self, registry):
        self.errors = Counter("silica_connection_errors_total", "connections answered or closed by the connection "
                                                                "layer (timeouts, limits, malformed framing)",
                              ["reason"], registry=registry)
        for reason in self.REASONS:
            self.errors.labels(reason)
        self._connections: Optional[set] = None
        self.open = Gauge("silica_open_connections", "open client connections (HTTP and WebSocket)", registry=registry)
        self.open.set_function(lambda: len(self._connections) if self._connections is not None else 0)

    def on_error(self, reason: str) -> None:
        self.errors.labels(reason).inc()

    def bind(self, connections: set) -> None:
        self._connections = connections
