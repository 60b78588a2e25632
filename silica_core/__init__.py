"""SILICA core: the single-step glass segmentation + depth model, its training and its evaluation. No HTTP here.

What the robot and the service share (the wire format, the request options, the maths, the errors, the ROS
conversions) is the protocol's: :mod:`silica_protocol`, a distribution of its own (``protocol/``).

``import silica_core`` loads nothing but this file: the public names below are imported on first use, so
the service's start-up and the ``silica`` command stay fast.
"""

__version__ = "0.1.0"

#: public name -> the module that defines it
_PUBLIC = {
    "SilicaConfig": "silica_core.model.config",
    "SilicaPipeline": "silica_core.model.pipeline", "SilicaOutput": "silica_core.model.pipeline",
    "Prediction": "silica_core.model.pipeline", "PreparedImage": "silica_core.model.pipeline",
}
__all__ = list(_PUBLIC)


def __getattr__(name):
    if name in _PUBLIC:
        import importlib

        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'silica_core' has no attribute {name!r}")
