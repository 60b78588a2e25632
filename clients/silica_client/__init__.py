"""SILICA client side: the Python SDK (sync, async, robot stream) and the ``silica-load`` tool.

Needs only numpy, Pillow, zstandard, orjson, httpx (and websockets for streams); never torch,
diffusers or ``app``::

    from silica_client import SilicaClient
    with SilicaClient("http://127.0.0.1:8000") as c:
        r = c.predict("photo.jpg", depth="depth_mm.png", intrinsics=(921, 921, 642, 359))
        r.mask            # bool [H, W]
        r.fused_depth     # float32 [H, W] metres, NaN invalid
        r.points          # float32 [N, 3] metres
"""

from .errors import (
                     APIError,
                     AuthError,
                     BadRequestError,
                     ConnectionFailed,
                     DeadlineExceeded,
                     ServiceUnavailable,
                     SilicaClientError,
)
from .results import Alignment, FrameInfo, PredictResult, StreamEvent, Timings
from .retry import RetryPolicy
from .sdk import AsyncSilicaClient, SilicaClient

__all__ = [
    "SilicaClient", "AsyncSilicaClient", "RetryPolicy", "PredictResult", "Alignment", "Timings", "FrameInfo",
    "StreamEvent", "SilicaClientError", "APIError", "BadRequestError", "AuthError", "ServiceUnavailable",
    "DeadlineExceeded", "ConnectionFailed",
]
