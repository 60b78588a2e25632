"""The node's parameters without rclpy: their defaults (config/silica.yaml lists the same), the paper authors'
node's parameter names mapped onto them (config/params.yaml is that node's file plus the service URL), the
QoS choices, the output topics, and the options the SDK stream is opened with.

``resolve(values, paper)`` turns the declared values into the settings the node runs with, or raises
``ValueError`` saying which parameter is wrong; tests/ros test it alone.
"""

from __future__ import annotations

from silica_protocol.ros.frames import OUTPUT_TYPES, OUTPUTS, POINT_COLORS

#: the SDK stream's own options, in one place (``silica_client`` ``SilicaClient.stream(...)``); the node's
#: parameters add the rest (outputs, image_encoding, deadline_ms, fusion)
STREAM_OPTIONS: dict = {}

RELIABILITY = ("reliable", "best_effort")
DURABILITY = ("volatile", "transient_local")
COLOR_TRANSPORTS = ("raw", "compressed")
DEPTH_TRANSPORTS = ("raw", "compressedDepth")
DEPTH_ENCODINGS = ("input", "16UC1", "32FC1")

#: parameter -> default (config/silica.yaml lists the same; nested YAML keys are the dotted names)
PARAMETERS = {
    "url": "http://127.0.0.1:8000",
    "api_key": "",
    "color_topic": "/camera/color/image_raw",
    "color_transport": "raw",
    "depth_topic": "/camera/aligned_depth_to_color/image_raw",
    "depth_transport": "raw",
    "info_topic": "/camera/color/camera_info",
    "outputs": list(OUTPUTS),
    "output_prefix": "/silica",
    **{f"topics.{name}": "" for name in OUTPUT_TYPES},
    "depth_encoding": "input",
    "rectified": False,
    "point_stride": 1,
    "point_color": "none",
    "slop": 0.1,
    "queue_size": 10,
    "input_qos.reliability": "reliable",
    "input_qos.depth": 10,
    "input_qos.durability": "volatile",
    "output_qos.reliability": "reliable",
    "output_qos.depth": 10,
    "output_qos.durability": "volatile",
    "image_encoding": "jpeg",
    "deadline_ms": 500,
    "fusion": "replace",
    "diagnostics_period": 1.0,
    "max_result_age": 1.0,
    "expect.mask_threshold": 0.0,
    "expect.processing_resolution": 0,
    "expect.timestep": -1,
}

#: the paper authors' node's parameters -> this node's (None: the service's business, accepted and reported)
PAPER = {
    "rgb_topic_in": "color_topic",
    "depth_topic_in": "depth_topic",
    "camera_info_topic": "info_topic",
    "rgb_topic_out": "topics.overlay",
    "depth_topic_out": "topics.fused_depth",
    "pointcloud_topic_out": "topics.points",
    "pc_step": "point_stride",
    "threshold": "expect.mask_threshold",
    "processing_res": "expect.processing_resolution",
    "timestep": "expect.timestep",
    "pretrained_model_name_or_path": None,
    "enable_xformers": None,
    "seed": None,
}
#: the paper's output topic parameters and the output each names
PAPER_OUTPUTS = {"rgb_topic_out": "overlay", "depth_topic_out": "fused_depth", "pointcloud_topic_out": "points"}
#: what the service's /v1/info model facts are compared with
EXPECTED = {"expect.mask_threshold": "mask_threshold", "expect.processing_resolution": "processing_resolution",
            "expect.timestep": "timestep"}


def _choice(s: dict, name: str, options) -> None:
    if s[name] not in options:
        raise ValueError(f"parameter {name} must be one of {', '.join(options)}, not {s[name]!r}")


def resolve(values: dict, paper: dict) -> tuple[dict, list[str]]:
    """``values``: every parameter of :data:`PARAMETERS` as declared; ``paper``: the paper's parameters that
    were given. Returns the settings and notes for the log; a paper name and this node's own name given
    different values is an error (the paper's name wins over this node's default)."""
    s = dict(values)
    notes = []
    unknown = set(paper) - set(PAPER)
    if unknown:
        raise ValueError(f"not parameters of the paper's node: {sorted(unknown)}")
    for name, value in paper.items():
        ours = PAPER[name]
        if ours is None:
            notes.append(f"{name}={value!r} is the service's choice (its model and settings); not used here")
            continue
        want = type(PARAMETERS[ours])(value)
        if s[ours] != PARAMETERS[ours] and s[ours] != want:
            raise ValueError(f"parameter {name}={value!r} (the paper's node) and {ours}={s[ours]!r} disagree: give one")
        s[ours] = want
        notes.append(f"{name} -> {ours}={want!r}")
    named = [out for p, out in PAPER_OUTPUTS.items() if p in paper]
    if named and list(s["outputs"]) == PARAMETERS["outputs"]:
        s["outputs"] = named + ["camera_info"]
        notes.append(f"outputs of the paper's node: {', '.join(s['outputs'])}")
    if "pointcloud_topic_out" in paper and s["point_color"] == PARAMETERS["point_color"]:
        s["point_color"] = "overlay"
    _choice(s, "color_transport", COLOR_TRANSPORTS)
    _choice(s, "depth_transport", DEPTH_TRANSPORTS)
    _choice(s, "depth_encoding", DEPTH_ENCODINGS)
    _choice(s, "point_color", POINT_COLORS)
    for side in ("input_qos", "output_qos"):
        _choice(s, f"{side}.reliability", RELIABILITY)
        _choice(s, f"{side}.durability", DURABILITY)
        if s[f"{side}.depth"] < 1:
            raise ValueError(f"parameter {side}.depth must be >= 1, not {s[f'{side}.depth']}")
    bad = [o for o in s["outputs"] if o not in OUTPUT_TYPES]
    if bad or not s["outputs"]:
        raise ValueError(f"parameter outputs: unknown {bad or 'empty list'}; choose from {', '.join(OUTPUT_TYPES)}")
    if s["point_stride"] < 1:
        raise ValueError(f"parameter point_stride must be >= 1, not {s['point_stride']}")
    if not s["slop"] >= 0 or s["queue_size"] < 1:
        raise ValueError(f"slop must be >= 0 and queue_size >= 1, not {s['slop']} and {s['queue_size']}")
    return s, notes


def topic(s: dict, name: str) -> str:
    """The topic of output ``name``: ``topics.<name>`` when set (relative names resolve in the node's
    namespace, as the paper's node's do), else ``<output_prefix>/<name>``."""
    return s[f"topics.{name}"] or f"{s['output_prefix'].rstrip('/')}/{name}"


def qos(s: dict, side: str) -> dict:
    """``{"reliability", "depth", "durability"}`` of ``input_qos`` or ``output_qos`` (history is keep-last)."""
    return {k: s[f"{side}.{k}"] for k in ("reliability", "depth", "durability")}


def bridge_options(s: dict, api_key_env: str | None = None) -> dict:
    """Keyword arguments of ``silica_client.ros.live.LiveBridge`` for these settings (the stream's options)."""
    return dict(api_key=s["api_key"] or api_key_env or None, outputs=tuple(s["outputs"]),
                depth_encoding=None if s["depth_encoding"] == "input" else s["depth_encoding"],
                rectified=s["rectified"], point_stride=s["point_stride"], point_color=s["point_color"],
                image_encoding=s["image_encoding"], deadline_ms=s["deadline_ms"] or None, fusion=s["fusion"],
                max_age_s=s["max_result_age"], stream_options=dict(STREAM_OPTIONS))


def model_mismatches(s: dict, model: dict) -> list[str]:
    """What the service's model (``/v1/info``'s ``model``) does differently from the ``expect.*`` settings."""
    out = []
    unset = {"expect.mask_threshold": 0.0, "expect.processing_resolution": 0, "expect.timestep": -1}
    for name, key in EXPECTED.items():
        want, have = s[name], model.get(key)
        if want != unset[name] and have is not None and have != want:
            out.append(f"the service's model has {key} {have}, not {want} ({name}): the service decides it")
    return out
