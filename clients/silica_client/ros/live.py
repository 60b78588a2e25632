"""The ROS 2 node's work without rclpy: synchronised colour / depth / camera info messages in, ``/silica/*``
message fields out, through the SDK's robot stream with latest-frame-wins, and the diagnostics.

The node (``clients/ros2``) only subscribes, publishes and declares parameters around this class.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import Counter, deque
from typing import Callable, Iterable, Optional

from silica_protocol.errors import SilicaError
from silica_protocol.ros import frames as fr

from ..sdk import SilicaClient

#: events that mean a frame was not computed
DROP_KINDS = ("dropped", "superseded", "expired", "lost")
#: frames kept while they wait for their event (each gets exactly one, normally within a frame or two)
MAX_PENDING = 64


class LiveBridge:
    """Frames to the service as they come, results to ``publish(name, fields)`` as they return.

    ``submit()`` never waits: a frame that the link or the service has not taken yet is replaced by the
    newer one (reported as ``dropped`` / ``superseded``). ``publish`` is called on the stream's thread.
    ``clock()`` gives the time the result age is measured against (the node passes its ROS clock).
    """

    def __init__(self, url: str, publish: Callable[[str, dict], None], *, api_key: Optional[str] = None,
                 outputs: Iterable[str] = fr.OUTPUTS, depth_encoding: Optional[str] = None, rectified: bool = False,
                 point_stride: int = 1, image_encoding: str = "jpeg", deadline_ms: Optional[float] = None,
                 fusion: Optional[str] = None, clock: Callable[[], float] = time.time, max_age_s: float = 1.0,
                 window: int = 50, connect_timeout: float = 5.0, point_color: str = "none",
                 stream_options: Optional[dict] = None):
        self.url, self.api_key, self.publish, self.clock = url, api_key, publish, clock
        self.outputs = fr.check_outputs(outputs)
        self.depth_encoding, self.rectified, self.point_stride = depth_encoding, rectified, point_stride
        self.point_color = fr.check_point_color(point_color)
        self.max_age_s = max_age_s
        self._config = dict(outputs=fr.service_outputs(self.outputs), fusion=fusion, image_encoding=image_encoding,
                            deadline_ms=deadline_ms or None, depth_units="m", depth_encoding="npy",
                            connect_timeout=connect_timeout,
                            formats={k: "f32.zst" for k in fr.service_outputs(self.outputs) if k.endswith("_depth")})
        self._config.update(stream_options or {})  # the SDK stream's own options (the uplink, ...)
        self.service_model: dict = {}  # the service's /v1/info model facts, once connected
        self._frames: dict = {}
        self._seq = itertools.count()
        self._lock = threading.Lock()
        self.counts: Counter = Counter()
        self.ages: deque = deque(maxlen=window)
        self.last_error: Optional[str] = None
        self._client = self._stream = None

    def __enter__(self) -> "LiveBridge":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        self._client = SilicaClient(self.url, api_key=self.api_key)
        self._stream = self._client.stream(on_event=self._on_event, **self._config)
        try:
            self._stream.start()
        except BaseException:
            self._client.close()
            self._stream = None
            raise
        try:
            self.service_model = self._client.info().get("model") or {}
        except Exception:  # an older or locked-down service: the stream works without it
            self.service_model = {}

    def try_start(self) -> bool:
        """:meth:`start` unless started; False (the reason in ``last_error``) when the service cannot be reached."""
        if self._stream is not None:
            return True
        try:
            self.start()
        except Exception as exc:  # unreachable, refused config or key: the node keeps running and retries
            with self._lock:
                self.last_error = f"cannot open a stream to {self.url}: {exc}"
            return False
        return True

    def close(self) -> None:
        if self._stream is not None:
            self._stream.close()
            self._client.close()
            self._stream = None

    def submit(self, color, depth, info) -> Optional[int]:
        """Hand a synchronised triple to the stream; its seq, or None when the messages were refused."""
        with self._lock:
            self.counts["received"] += 1
            if self._stream is None:
                self.counts["not_connected"] += 1
                return None
        try:
            frame = fr.read_frame(color, depth, info, rectified=self.rectified)
        except SilicaError as exc:
            with self._lock:
                self.counts["invalid"] += 1
                self.last_error = f"{exc.code}: {exc}"
            return None
        seq = next(self._seq)
        with self._lock:
            self._frames[seq] = frame
            while len(self._frames) > MAX_PENDING:  # frames whose event can no longer come (a dead stream)
                self._frames.pop(min(self._frames))
        self._stream.send(frame.rgb, frame.depth_m, frame_id=frame.header.frame_id, seq=seq, stamp=frame.header.seconds)
        return seq

    def _on_event(self, ev) -> None:
        with self._lock:
            frame = self._frames.pop(ev.seq, None)
            self.counts[ev.kind] += 1
            if ev.kind == "error":
                self.last_error = f"{(ev.error or {}).get('code')}: {(ev.error or {}).get('message')}"
        if ev.kind != "result" or frame is None:
            return
        msgs = fr.output_messages(frame, fr.outputs_from_result(ev.result), outputs=self.outputs,
                                  depth_encoding=self.depth_encoding, point_stride=self.point_stride,
                                  point_color=self.point_color)
        # the small camera info before the images: over DDS a small sample sent right after large ones is the
        # one a receive buffer full of their fragments drops, and it waits for the writer's next heartbeat
        for name in sorted(msgs, key=lambda n: n != "camera_info"):
            self.publish(name, msgs[name])
        age = self.clock() - frame.header.seconds
        with self._lock:
            self.counts["published"] += 1
            self.ages.append(age)

    def diagnostics(self) -> tuple[str, str, dict]:
        """``(level, message, values)``: level ``OK`` / ``WARN`` / ``ERROR`` (not connected, or every frame
        refused), with the counts, the result age (last and mean, seconds) and the last error."""
        with self._lock:
            counts, ages, last_error = dict(self.counts), list(self.ages), self.last_error
        connected = self._stream is not None and self._stream.stream is not None and self._stream.stream.connected
        values = {k: counts.get(k, 0) for k in ("received", "not_connected", "invalid", "result", "published", "error",
                                                *DROP_KINDS)}
        values["sent"] = self._stream.stats.get("sent", 0) if self._stream is not None else 0
        values["drops"] = sum(values[k] for k in DROP_KINDS)
        values["last_age_s"] = round(ages[-1], 4) if ages else None
        values["mean_age_s"] = round(sum(ages) / len(ages), 4) if ages else None
        values["connected"] = connected
        values["session_id"] = self._stream.session_id if self._stream is not None else None
        values["last_error"] = last_error
        if not connected:
            return "ERROR", f"not connected to {self.url}" + (f" ({last_error})" if last_error else ""), values
        if values["received"] and values["invalid"] == values["received"]:
            return "ERROR", f"every frame refused: {last_error}", values
        if ages and ages[-1] > self.max_age_s:
            return "WARN", f"result age {ages[-1]:.2f} s above {self.max_age_s:g} s", values
        return "OK", f"{values['published']} results, {values['drops']} drops", values
