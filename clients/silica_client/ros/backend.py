"""``silica bag --url``'s frame backend: the service through the SDK's robot stream.

It takes a :class:`~silica_protocol.ros.frames.Frame` and returns a
:class:`~silica_protocol.ros.frames.FrameOutputs`, as the local model's backend does
(:class:`silica_core.local_backend.LocalBackend`); points are made from the fused depth afterwards, so both give
the same cloud for the same depth.
"""

from __future__ import annotations

import itertools
import time
from typing import Iterable, Optional

from silica_protocol.errors import SilicaError
from silica_protocol.ros.frames import OUTPUTS, Frame, FrameOutputs, outputs_from_result, service_outputs

from ..errors import SilicaClientError
from ..sdk import SilicaClient


class FrameError(SilicaError):
    """A frame could not be computed (the service refused it, or it never came back)."""

    code = "frame_failed"


class ServiceBackend:
    """The service's ``WS /v1/stream`` through ``silica_client``, one frame in flight at a time.

    A recording wants every frame, so the stream's latest-frame-wins rule is never given a frame to drop;
    a frame ``lost`` / ``dropped`` / ``superseded`` / ``expired`` is sent again up to ``retries`` times.
    Depth travels as float32 metres, bit exact (``uplink="auto"``, the SDK's default, may send it as JPEG XL of
    millimetres or zstd: only where the service decodes the same float32 metres), and comes back as float32
    metres. ``uplink``: the SDK stream's (:mod:`silica_client.uplink`); ``"fixed"`` sends every frame whole.
    """

    def __init__(self, url: str, *, api_key: Optional[str] = None, outputs: Iterable[str] = OUTPUTS,
                 fusion: Optional[str] = None, image_encoding: str = "png", timeout: float = 60.0, retries: int = 2,
                 uplink: str = "auto"):
        self.url, self.api_key, self.timeout, self.retries = url, api_key, float(timeout), int(retries)
        wanted = service_outputs(outputs)
        self._config = dict(outputs=wanted, formats={k: "f32.zst" for k in wanted if k.endswith("_depth")},
                            fusion=fusion, depth_units="m", depth_encoding="npy", image_encoding=image_encoding,
                            deadline_ms=int(self.timeout * 1000), connect_timeout=min(10.0, self.timeout),
                            uplink=uplink)
        self._seq = itertools.count()
        self._stream = self._client = None

    def __enter__(self) -> "ServiceBackend":
        self._client = SilicaClient(self.url, api_key=self.api_key)
        try:
            self._stream = self._client.stream(**self._config)
            self._stream.start()
        except (SilicaClientError, ValueError, OSError) as exc:
            self._stream = None
            self._client.close()
            raise FrameError(f"cannot open a stream to {self.url}: {exc}", code="service_unavailable") from exc
        return self

    def __exit__(self, *exc) -> None:
        if self._stream is not None:
            self._stream.close()
            self._stream = None
            self._client.close()

    def describe(self) -> str:
        uplink = self._stream.stream.uplink_setting if self._stream and self._stream.stream else None
        return f"service {self.url} (session {self._stream.session_id if self._stream else None}, uplink {uplink})"

    def process(self, frame: Frame) -> FrameOutputs:
        kinds = []
        for _ in range(self.retries + 1):
            seq = next(self._seq)
            self._stream.send(frame.rgb, frame.depth_m, frame_id=frame.header.frame_id, seq=seq,
                              stamp=frame.header.seconds)
            ev = self._wait(seq)
            if ev is None:
                raise FrameError(f"no answer from {self.url} within {self.timeout:g} s", code="timeout")
            if ev.kind == "result":
                return outputs_from_result(ev.result)
            if ev.kind == "error":
                err = ev.error or {}
                raise FrameError(f"the service refused the frame: {err.get('code')}: {err.get('message')}",
                                 code="service_error")
            kinds.append(ev.kind)
        raise FrameError(f"the frame was {' then '.join(kinds)}; gave up after {len(kinds)} tries", code="frame_lost")

    def _wait(self, seq: int):
        end = time.monotonic() + self.timeout
        while (left := end - time.monotonic()) > 0:
            ev = self._stream.get(left)
            if ev is None:
                return None
            if ev.seq == seq:
                return ev
        return None
