"""The SILICA protocol: what the robot and the service share, numpy only (no torch, no HTTP, no SDK, no model).

- :mod:`.wire`: the output encodings, the binary container, the request options and the result document;
- :mod:`.maths`: alignment, fusion, back-projection, map resizing, per-frame post-processing, the metrics;
- :mod:`.errors`: the typed errors with their stable codes; :mod:`.jit`: the optional numba kernels;
- :mod:`.ros`: ``sensor_msgs`` conversions, colour / depth pairing, bags (with ``rosbags``).

Its own distribution, ``silica-protocol`` (``protocol/pyproject.toml``): the SDK (``silica-client``) and the
service (``silica``) both depend on it. docs/architecture.md draws the rooms and the imports they may make.
"""

__version__ = "0.1.0"
