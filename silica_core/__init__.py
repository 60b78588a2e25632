"""SILICA core: the single-step glass segmentation + depth model and its maths. No HTTP here.

``import silica_core`` loads nothing but this file: the public names below are imported on first use,
so the client distribution (``silica-client``, which carries only ``wire/`` and ``maths/``) can import
it without the model's code, and the service's start-up stays fast.
"""

__version__ = "0.1.0"

#: public name -> the module that defines it
_PUBLIC = {
    "SilicaConfig": "silica_core.model.config",
    "SilicaError": "silica_core.errors", "InputError": "silica_core.errors", "CodecError": "silica_core.errors",
    "TooLargeError": "silica_core.errors", "UnsupportedFormatError": "silica_core.errors",
    "ModelLoadError": "silica_core.errors",
    "Alignment": "silica_core.maths.geometry", "Intrinsics": "silica_core.maths.geometry",
    "SilicaPipeline": "silica_core.model.pipeline", "SilicaOutput": "silica_core.model.pipeline",
    "Prediction": "silica_core.model.pipeline", "PreparedImage": "silica_core.model.pipeline",
}
__all__ = list(_PUBLIC)


def __getattr__(name):
    if name in _PUBLIC:
        import importlib

        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'silica_core' has no attribute {name!r}")
