"""``silica bag``: glass mask, repaired depth and a point cloud for every RGB-D pair of a ROS bag, written
as a rosbag2 MCAP (docs/ros2.md)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from silica_core.cli.model_args import add_model_arguments


def configure(p):
    from silica_protocol.ros.bag import COPY_MODES, DEFAULT_ROS_DISTRO, DEFAULT_SLOP_S, ROS_DISTROS
    from silica_protocol.ros.frames import OUTPUT_TYPES, OUTPUTS, POINT_COLORS

    p.add_argument("input", metavar="IN", help="rosbag2 directory (sqlite3 or MCAP), .mcap file, or ROS 1 .bag")
    p.add_argument("output", metavar="OUT", help="new rosbag2 directory to write (MCAP); must not exist")
    p.add_argument("--color", required=True, help="colour topic: sensor_msgs/Image or CompressedImage")
    p.add_argument("--depth", required=True,
                   help="depth topic registered to the colour: Image 16UC1 (mm) / 32FC1 (m), or compressedDepth")
    p.add_argument("--info", required=True, help="the colour camera's sensor_msgs/CameraInfo topic")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--url", help="the service (e.g. http://127.0.0.1:8000), streamed through the SDK")
    where.add_argument("--local", action="store_true", help="run the model in this process (the default)")
    p.add_argument("--api-key", default=os.environ.get("SILICA_API_KEY"), help="service API key (env SILICA_API_KEY)")
    p.add_argument("--slop", type=float, default=DEFAULT_SLOP_S,
                   help=f"largest colour / depth stamp difference paired, seconds (default {DEFAULT_SLOP_S})")
    p.add_argument("--outputs", default=",".join(OUTPUTS),
                   help=f"comma list of {', '.join(OUTPUT_TYPES)} (default {','.join(OUTPUTS)})")
    p.add_argument("--depth-encoding", choices=["input", "16UC1", "32FC1"], default="input",
                   help="encoding of fused / aligned depth (default: the input depth's)")
    p.add_argument("--copy", choices=COPY_MODES, default="inputs",
                   help="input topics copied to OUT: the three inputs (default), all, or none")
    p.add_argument("--prefix", default="/silica", help="namespace of the output topics (default /silica)")
    p.add_argument("--ros-distro", choices=ROS_DISTROS, default=DEFAULT_ROS_DISTRO,
                   help="the ros2 bag that reads OUT: humble (default; rosbag2 metadata version 5, which Jazzy and "
                        "Kilted read too) or jazzy / kilted (version 9)")
    p.add_argument("--rectified", action="store_true",
                   help="images are rectified: use CameraInfo P instead of K (distortion then does not apply)")
    p.add_argument("--point-stride", type=int, default=1, help="keep every N-th row and column in the point cloud")
    p.add_argument("--point-color", choices=POINT_COLORS, default="none",
                   help="a packed rgb field in the point cloud: from the overlay (the paper's node) or the image")
    p.add_argument("--fusion", choices=["replace", "fill"], default="replace",
                   help="inside glass: replace the sensor's readings (the paper's) or fill its holes only")
    p.add_argument("--image-encoding", choices=["png", "jpeg"], default="png",
                   help="how colour frames travel to the service (default png: lossless)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the service per frame")
    p.add_argument("--summary", help="also write the run's counts as JSON to this file")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_model_arguments(p)


def _backend(args, outputs):
    if args.url:
        from silica_client.ros.backend import ServiceBackend

        return ServiceBackend(args.url, api_key=args.api_key, outputs=outputs, fusion=args.fusion,
                              image_encoding=args.image_encoding, timeout=args.timeout)
    from silica_core.cli.model_args import load_pipeline
    from silica_core.local_backend import LocalBackend

    if args.no_progress:
        _quiet_loading()
    return LocalBackend(load_pipeline(args), fusion=args.fusion)


def _quiet_loading() -> None:
    """No loading bars from the libraries the model loads with (transformers' "Loading weights", diffusers')."""
    os.environ["HF_HUB_DISABLE_PROGRESS_BARS"] = "1"
    for name in ("transformers", "diffusers"):
        try:
            __import__(f"{name}.utils.logging", fromlist=["disable_progress_bar"]).disable_progress_bar()
        except ImportError:
            pass


def run(args) -> int:
    from silica_protocol.errors import InputError
    from silica_protocol.ros.bag import BagJob, BagOptions
    from silica_protocol.ros.frames import check_outputs

    outputs = check_outputs(args.outputs)
    if args.point_stride < 1:
        raise InputError("--point-stride must be >= 1", code="bad_parameter")
    opts = BagOptions(args.color, args.depth, args.info, slop_s=args.slop, outputs=outputs,
                      depth_encoding=None if args.depth_encoding == "input" else args.depth_encoding,
                      copy=args.copy, prefix=args.prefix, rectified=args.rectified, point_stride=args.point_stride,
                      point_color=args.point_color, progress=not args.no_progress, ros_distro=args.ros_distro)
    with BagJob(args.input, args.output, opts) as job:  # the input is checked before a model loads
        with _backend(args, outputs) as backend:
            print(f"silica bag: {args.input} -> {args.output} with the {backend.describe()}")
            summary = job.run(backend)
    for line in summary.lines():
        print(line)
    if args.summary:
        Path(args.summary).write_text(json.dumps(summary.to_dict(), indent=2) + "\n")
    if summary.processed == 0:
        print(f"silica bag: no frame was processed; {args.output} was not written")
        return 1
    if summary.failed:
        print(f"silica bag: {args.output} is partial: {sum(summary.failed.values())} of {summary.paired} paired frames "
              "failed (custom_data silica.partial in its metadata)")
    return 1 if summary.failed else 0
