"""SILICA core: the single-step glass segmentation + depth model and its maths. No HTTP here."""

from silica_core.errors import (
    CodecError,
    InputError,
    ModelLoadError,
    SilicaError,
    TooLargeError,
    UnsupportedFormatError,
)
from silica_core.maths.geometry import Alignment, Intrinsics
from silica_core.model.config import SilicaConfig

__all__ = [
    "SilicaConfig", "SilicaError", "InputError", "CodecError", "TooLargeError", "UnsupportedFormatError",
    "ModelLoadError", "Alignment", "Intrinsics", "SilicaPipeline", "SilicaOutput", "Prediction",
]
__version__ = "0.1.0"


def __getattr__(name):  # keep `import silica_core` light: torch/diffusers load on first use
    if name in ("SilicaPipeline", "SilicaOutput", "Prediction", "PreparedImage"):
        from .model import pipeline

        return getattr(pipeline, name)
    raise AttributeError(name)
