"""``silica bag --local``'s frame backend: the model in this process.

It takes a :class:`~silica_protocol.ros.frames.Frame` and returns a
:class:`~silica_protocol.ros.frames.FrameOutputs`, as the service's backend through the SDK does
(:class:`silica_client.ros.backend.ServiceBackend`).
"""

from __future__ import annotations

from silica_protocol.maths.frame import process_frame
from silica_protocol.ros.frames import Frame, FrameOutputs


class LocalBackend:
    """The model in this process (``SilicaPipeline``) and ``silica_protocol.maths.frame.process_frame``."""

    def __init__(self, pipeline, *, fusion: str = "replace"):
        self.pipeline, self.fusion = pipeline, fusion

    def __enter__(self) -> "LocalBackend":
        return self

    def __exit__(self, *exc) -> None:
        pass

    def describe(self) -> str:
        return f"local model {self.pipeline.info().get('name')}"

    def process(self, frame: Frame) -> FrameOutputs:
        pred = self.pipeline(frame.rgb)[0]
        res = process_frame(pred.depth_map, pred.mask, frame.depth_m, None, want_points=False,
                            space=pred.depth_kind, fusion=self.fusion)
        return FrameOutputs(pred.mask, res.aligned_depth, res.fused_depth, res.alignment)
