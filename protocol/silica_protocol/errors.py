"""Typed errors raised by silica_core.

Every error carries a stable machine-readable ``code``; the service maps these to HTTP status
codes at its edge (``app/errors.py``). Core code never knows about HTTP.
"""

from __future__ import annotations


class SilicaError(Exception):
    """Base class for every error silica_core raises on purpose."""

    code: str = "silica_error"

    def __init__(self, message: str, *, code: str | None = None):
        super().__init__(message)
        if code is not None:
            self.code = code

    @property
    def message(self) -> str:
        return str(self)


class InputError(SilicaError):
    """The caller's input is invalid (wrong shape, range, dtype, argument)."""

    code = "invalid_input"


class CodecError(InputError):
    """Bytes could not be decoded as the stated format."""

    code = "decode_error"


class TooLargeError(InputError):
    """An input exceeds a configured size limit (pixels, bytes)."""

    code = "too_large"


class UnsupportedFormatError(InputError):
    """An input is of a format that is not accepted."""

    code = "unsupported_format"


class ModelLoadError(SilicaError):
    """A checkpoint could not be found or loaded."""

    code = "model_load_error"


def depth_size_mismatch(depth_hw, image_hw) -> InputError:
    """The one error for a sensor depth map whose size is not its image's (``shape_mismatch``)."""
    return InputError(f"depth is {depth_hw[1]}x{depth_hw[0]} but the image is {image_hw[1]}x{image_hw[0]}; "
                      "send depth registered to the image at the same size", code="shape_mismatch")
