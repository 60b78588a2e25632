"""The rclpy node for real: ``silica_node`` (its console entry point, a subprocess in .venv-ros, ROS 2 Kilted
wheels) against the real app on loopback, fed recorded RGB-D triples (real TUM and ClearGrasp frames, VGA)
at 15 Hz over DDS by a second process (tests/ros/ros2_camera.py), on a DDS domain of this run's own,
localhost only. Every output's content is checked: the mask, fused depth bit-equal to the sensor outside
it, the overlay, the points against K, the camera info, the headers; the diagnostics, the delivery and
the result age. Skipped, with the reason, only where PyPI has no ROS 2 wheel for the platform.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import random
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
import ros_helpers as rh
import yaml
from PIL import Image as PILImage

ROOT = Path(__file__).resolve().parents[2]
VENV = Path(os.environ.get("SILICA_ROS_VENV", ROOT / ".venv-ros"))
CAMERA = Path(__file__).with_name("ros2_camera.py")
PKG = ROOT / "clients" / "ros2"
RATE_HZ, COUNT = 15.0, 45
DELIVERY = 0.95  # of the triples published, at least this share reaches the synchroniser with the defaults
OUTPUT_DELIVERY = 0.7  # of the results, the share each output topic delivers at least (docs/ros2.md: measured)
CAMERA_QOS = {"reliability": "reliable", "depth": 10, "durability": "volatile"}  # a camera driver's usual
FRAME = "camera_color_optical_frame"
MAX_RESULT_AGE = 5.0  # seconds: the diagnostics stay OK on a loaded 2-core machine


def _ros_python() -> Path:
    unavailable = VENV / "UNAVAILABLE"
    if unavailable.exists():
        pytest.skip(f"ROS 2 wheels cannot be installed here: {unavailable.read_text().strip()}")
    python = VENV / "bin" / "python"
    if not (python.exists() and (VENV / "bin" / "silica_node").exists()):
        if os.environ.get("CI"):
            pytest.fail(f"{VENV} is missing: make test installs it (scripts/install-ros2.sh)")
        pytest.skip(f"{VENV} is not installed: make install-ros2")
    return python


@pytest.fixture(scope="module")
def ros_env(tmp_path_factory):
    yield from ros_environment(tmp_path_factory.mktemp("ros_log"))


def ros_environment(log_dir: Path):
    """The environment of every ROS process of this module: a DDS domain no other run on this machine holds
    (a lock file per domain), discovery on localhost only, logs in ``log_dir``."""
    python = _ros_python()
    domains = list(range(120, 230))
    random.Random(os.getpid()).shuffle(domains)
    for domain in domains:
        lock = open(f"/tmp/silica-ros2-domain-{domain}.lock", "w")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            lock.close()
    else:
        pytest.fail("every DDS domain 120-229 is held by another test run")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")
           and not k.startswith(("ROS_", "RMW_", "_ROS_", "FASTDDS_", "FASTRTPS_"))}
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_LOCALHOST_ONLY="1",
               RMW_IMPLEMENTATION="rmw_fastrtps_cpp", ROS_LOG_DIR=str(log_dir),
               PYTHONUNBUFFERED="1")
    yield python, env
    lock.close()


@pytest.fixture(scope="module")
def vga_frames(shared_data, tmp_path_factory):
    return vga_streams(shared_data, tmp_path_factory.mktemp("frames"))


def vga_streams(shared_data: Path, folder: Path) -> dict:
    """Real VGA RGB-D streams, one camera each (one K): 640x480 crops of the two ClearGrasp D435 frames (pixels
    as recorded, K shifted with the crop), and the TUM Kinect frame. ``name -> (npz, rgb, depth_mm, K)``."""
    out = {}
    rgb, depth = [], []
    for frame in ("130", "080"):
        c = np.asarray(PILImage.open(shared_data / f"glass_gt/cleargrasp_{frame}_rgb.jpg").convert("RGB"))
        d = np.asarray(PILImage.open(shared_data / f"glass_gt/cleargrasp_{frame}_depth_sensor_mm.png"), np.uint16)
        rgb.append(np.ascontiguousarray(c[120:600, 320:960]))
        depth.append(np.ascontiguousarray(d[120:600, 320:960]))
    out["cleargrasp"] = (np.stack(rgb), np.stack(depth), (921.0, 921.0, 642.0 - 320, 359.0 - 120))
    raw = np.asarray(PILImage.open(shared_data / "rgbd/tum_depth_x5000.png"), dtype=np.float64)
    out["tum"] = (np.asarray(PILImage.open(shared_data / "rgbd/tum_color.png").convert("RGB"))[None],
                  np.rint(raw / 5.0).astype(np.uint16)[None], (525.0, 525.0, 319.5, 239.5))
    for name, (rgb, depth, k) in out.items():
        np.savez(folder / f"{name}.npz", rgb=rgb, depth_mm=depth, k=np.array([k] * len(rgb)))
        out[name] = (folder / f"{name}.npz", rgb, depth, k)
    return out


@contextlib.contextmanager
def node(ros_env, log: Path, *args: str):
    """``silica_node --ros-args ARGS`` (the console entry point); stopped with SIGINT, its log kept."""
    python, env = ros_env
    with open(log, "w") as out:
        proc = subprocess.Popen([str(python.parent / "silica_node"), "--ros-args", *args], env=env, stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True)
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)


def camera(ros_env, tmp_path: Path, frames: Path = None, *, topics: dict, outputs: dict, hardware_id: str, d=(0.0,) * 5,
           model="plumb_bob", output_qos=None, camera_qos=CAMERA_QOS, keep=4, count=COUNT,
           ready_timeout_s=60.0) -> dict:
    """Run ros2_camera.py: publish ``count`` triples at 15 Hz, record the outputs; its summary and messages."""
    python, env = ros_env
    out = tmp_path / "camera"
    cfg = {"frames": str(frames), "count": count, "rate_hz": RATE_HZ, "depth_lag_ns": 3_000_000, "topics": topics,
           "outputs": outputs, "hardware_id": hardware_id, "camera_qos": camera_qos,
           "output_qos": output_qos or {"reliability": "reliable", "depth": 20, "durability": "volatile"},
           "d": list(d), "model": model, "keep": keep, "frame_id": FRAME, "out": str(out),
           "ready_timeout_s": ready_timeout_s, "drain_s": 30.0}
    (tmp_path / "camera.json").write_text(json.dumps(cfg))
    run = subprocess.run([str(python), str(CAMERA), str(tmp_path / "camera.json")], env=env, capture_output=True,
                         text=True, timeout=180)
    assert run.returncode == 0, run.stdout + run.stderr
    summary = json.loads((out / "summary.json").read_text())
    summary["messages"] = {}
    for f in out.glob("*.npz"):
        name, stamp = f.stem.rsplit("-", 1)
        with np.load(f) as z:
            summary["messages"].setdefault(int(stamp), {})[name] = {k: z[k][()] if z[k].ndim == 0 else z[k]
                                                                    for k in z.files}
    return summary


def image(msg) -> np.ndarray:
    dt = {"mono8": "u1", "rgb8": "u1", "16UC1": "<u2", "32FC1": "<f4"}[str(msg["encoding"])]
    ch = 3 if str(msg["encoding"]) == "rgb8" else 1
    arr = msg["data"].view(dt).reshape(int(msg["height"]), int(msg["width"]), ch)
    return arr[..., 0] if ch == 1 else arr


def cloud(msg) -> tuple[list, np.ndarray]:
    layout = [tuple(x) for x in json.loads(str(msg["fields"]))]
    rows = msg["data"].view("<f4").reshape(-1, int(msg["point_step"]) // 4)
    return layout, rows


def final(summary) -> dict:
    """The last diagnostics status (after every result)."""
    assert summary["diagnostics"], "no diagnostics received"
    return summary["diagnostics"][-1]


def complete(summary, outputs) -> dict:
    """The recorded results that every output topic delivered (at least two)."""
    got = {s: m for s, m in summary["messages"].items() if set(m) == set(outputs)}
    assert len(got) >= 2, {s: sorted(m) for s, m in summary["messages"].items()}
    return got


def check_points(msg, fused_mm: np.ndarray, k, stride: int, colors=None) -> None:
    layout, rows = cloud(msg)
    names = ["x", "y", "z"] + (["rgb"] if colors is not None else [])
    assert layout == [(n, 4 * i, 7, 1) for i, n in enumerate(names)]
    assert (int(msg["height"]), int(msg["point_step"]), bool(msg["is_dense"])) == (1, 4 * len(names), True)
    z = fused_mm[::stride, ::stride].astype(np.float32) / np.float32(1000.0)
    keep = fused_mm[::stride, ::stride] > 0
    v, u = np.nonzero(keep)
    v, u = v * stride, u * stride
    fx, fy, cx, cy = k
    assert int(msg["width"]) == int(keep.sum()) == len(rows)
    assert np.array_equal(rows[:, 2], z[keep])
    assert np.allclose(rows[:, 0], (u - cx) * z[keep] / fx, rtol=1e-5, atol=1e-6)
    assert np.allclose(rows[:, 1], (v - cy) * z[keep] / fy, rtol=1e-5, atol=1e-6)
    if colors is not None:
        assert np.array_equal(rh.unpack_rgb(rows[:, 3]), colors[::stride, ::stride][keep])


def check_delivery_and_age(summary, published: int) -> dict:
    """The counts of the measured triples (the last diagnostics less those before them), the delivery and the
    result age; returns the last diagnostics values."""
    diag = final(summary)
    v, before = diag["values"], summary["baseline"]["values"]
    n = {k: int(v[k]) - int(before[k]) for k in ("color_in", "depth_in", "info_in", "synced", "invalid", "error",
                                                   "no_camera_info", "published")}
    assert v["connected"] == "True" and v["session_id"] not in ("None", "")
    for k in ("color_in", "depth_in", "synced"):  # synced: the triples taken (each with the nearest camera info)
        assert n[k] >= DELIVERY * published, (k, n, v)
    assert n["info_in"] > 0  # a camera info sent between two VGA images is often late or lost: the nearest serves
    assert n["invalid"] == n["error"] == n["no_camera_info"] == 0, (n, v)
    results = {s for arrivals in summary["arrivals"].values() for s, _ in arrivals}
    assert len(results) >= 3 and n["published"] >= len(results), (n, v)
    for name, arrivals in summary["arrivals"].items():  # each output topic delivers most results
        assert len(arrivals) >= OUTPUT_DELIVERY * len(results), (name, len(arrivals), len(results))
    # the result age: the node's clock at publish minus the colour stamp; the recorder sees it a little later
    ages = [(arrived - stamp) * 1e-9 for arrivals in summary["arrivals"].values() for stamp, arrived in arrivals]
    last, mean = float(v["last_age_s"]), float(v["mean_age_s"])
    assert 0 < last <= max(ages) and 0 < mean < max(ages), (last, mean, max(ages))
    assert mean < float(MAX_RESULT_AGE) and float(np.median(ages)) < 2.0, (mean, ages)  # (a DDS repair can be late)
    return v


def run_delivered(ros_env, tmp_path: Path, node_args: list, **camera_args) -> tuple[dict, str]:
    """The node with ``node_args`` and the camera; the delivery and the result age checked. On this shared
    2-core machine another job's CPU spike can starve the executors for a second, so a run that misses
    the delivery target is run once more: the test fails when both miss it (both runs' counts said)."""
    misses = []
    for attempt in range(2):
        run = tmp_path / f"run{attempt}"
        run.mkdir()
        with node(ros_env, run / "node.log", *node_args) as proc:
            summary = camera(ros_env, run, **camera_args)
            assert proc.poll() is None, (run / "node.log").read_text()
        log = (run / "node.log").read_text()
        assert proc.returncode in (0, -2), log
        try:
            check_delivery_and_age(summary, len(summary["published"]))
            return summary, log
        except AssertionError as exc:
            misses.append(f"run {attempt}: {exc}")
    raise AssertionError("\n".join(misses))


def test_the_node_on_real_rclpy_publishes_every_output_right_at_15hz(ros_env, served, vga_frames, tmp_path):
    frames, rgb, depth, k = vga_frames["cleargrasp"]
    ns = "/silica_test"
    topics = {"color": f"{ns}/camera/color/image_raw", "depth": f"{ns}/camera/aligned_depth_to_color/image_raw",
              "info": f"{ns}/camera/color/camera_info"}
    params = {"silica": {"ros__parameters": {
        "url": served.url, "color_topic": topics["color"], "depth_topic": topics["depth"], "info_topic": topics["info"],
        "output_prefix": f"{ns}/silica", "outputs": list(rh_outputs()), "point_stride": 2, "point_color": "image",
        "deadline_ms": 5000, "max_result_age": MAX_RESULT_AGE}}}  # QoS, slop, queue: the defaults under test
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    outputs = {n: (f"{ns}/silica/{n}", t) for n, t in rh_outputs().items()}
    summary, log = run_delivered(ros_env, tmp_path, ["--params-file", str(tmp_path / "params.yaml")],
                                 frames=frames, topics=topics, outputs=outputs, hardware_id=served.url)
    assert final(summary)["level"] == 0, final(summary)  # OK
    published = {s: i for i, s in enumerate(summary["published"])}
    for name, arrivals in summary["arrivals"].items():  # every output under a published colour stamp
        assert all(stamp in published for stamp, _ in arrivals), name
    glass_seen = clear_seen = 0
    for stamp, msgs in complete(summary, rh_outputs()).items():
        j = published[stamp] % len(rgb)
        for m in msgs.values():
            assert (int(m["stamp"]), str(m["frame_id"])) == (stamp, FRAME)
        mask = image(msgs["glass_mask"])
        assert str(msgs["glass_mask"]["encoding"]) == "mono8" and set(np.unique(mask)) <= {0, 255}
        glass = mask == 255
        fused, aligned = image(msgs["fused_depth"]), image(msgs["aligned_depth"])
        assert str(msgs["fused_depth"]["encoding"]) == "16UC1" and int(msgs["fused_depth"]["step"]) == 1280
        sensor = depth[j]
        assert np.array_equal(fused[~glass], sensor[~glass])  # bit for bit outside the glass (0 where blind)
        assert np.array_equal(fused[glass], aligned[glass])
        glass_seen += int(glass.any())
        clear_seen += int((~glass & (sensor > 0)).any())
        overlay = image(msgs["overlay"])
        assert np.array_equal(overlay, rh.tinted(rgb[j], glass))
        check_points(msgs["points"], fused, k, 2, colors=rgb[j])
        info = msgs["camera_info"]
        fx, fy, cx, cy = k
        assert list(info["k"]) == [fx, 0, cx, 0, fy, cy, 0, 0, 1] and list(info["d"]) == [0.0] * 5
        assert (int(info["width"]), int(info["height"]), str(info["distortion_model"])) == (640, 480, "plumb_bob")
    assert glass_seen and clear_seen, "the model found no glass, or only glass: the checks above would be vacuous"


def rh_outputs() -> dict:
    return {"glass_mask": "Image", "fused_depth": "Image", "aligned_depth": "Image", "points": "PointCloud2",
            "camera_info": "CameraInfo", "overlay": "Image"}


def test_a_user_of_the_papers_node_switches_with_the_url_added(ros_env, served, vga_frames, tmp_path):
    """config/params.yaml (the paper's parameter names and values) under that node's name, as
    launch/paper.launch.py starts it, on a RealSense-like colour camera with non-zero plumb_bob distortion."""
    import cv2

    frames, rgb, depth, k = vga_frames["tum"]
    paper = yaml.safe_load((PKG / "config" / "params.yaml").read_text())["/silica_node"]["ros__parameters"]
    topics = {"color": paper["rgb_topic_in"], "depth": paper["depth_topic_in"], "info": paper["camera_info_topic"]}
    outputs = {"overlay": ("/" + paper["rgb_topic_out"], "Image"), "fused_depth": ("/" + paper["depth_topic_out"], "Image"),
               "points": ("/" + paper["pointcloud_topic_out"], "PointCloud2"),
               "camera_info": ("/silica/camera_info", "CameraInfo")}
    d = rh.D435_PLUMB_BOB
    args = ["-r", "__node:=silica_node", "--params-file", str(PKG / "config" / "params.yaml"), "-p", f"url:={served.url}"]
    summary, log = run_delivered(ros_env, tmp_path, args, frames=frames, topics=topics, outputs=outputs,
                                 hardware_id=served.url, d=d)
    diag = final(summary)  # the service's toy model is not the paper's: the node says what differs
    assert diag["level"] == 1 and "processing_resolution 80, not 512" in diag["message"], diag
    assert "pc_step -> point_stride=4" in log and "pretrained_model_name_or_path" in log
    published = {s: i for i, s in enumerate(summary["published"])}
    green = np.array([0, 255, 0], np.uint8)
    for stamp, msgs in complete(summary, outputs).items():
        j = published[stamp] % len(rgb)
        fx, fy, cx, cy = k
        kk = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        und = cv2.undistort(rgb[j], kk, np.array(d))  # the paper's node's own undistortion of the colour
        overlay = image(msgs["overlay"])
        assert str(msgs["overlay"]["encoding"]) == "rgb8"
        # the glass, read back from the overlay: tinted pixels (a pure red pixel looks the same either way)
        tint = (0.6 * und.astype(np.float64) + 0.4 * np.array([255.0, 0, 0])).astype(np.uint8)
        decided = (tint != und).any(-1)
        glass = decided & (overlay == tint).all(-1)
        assert np.array_equal(overlay, rh.tinted(und, glass))
        assert glass.any() and (~glass & decided & ~(overlay == green).all(-1)).any()
        fused = image(msgs["fused_depth"])
        assert str(msgs["fused_depth"]["encoding"]) == "16UC1"
        seen, undecided = rh.undistorted_depth(depth[j].astype(np.float32), k, d)
        sensor = np.nan_to_num(seen).astype(np.uint16)
        clear = ~glass & decided & ~undecided
        assert np.array_equal(fused[clear], sensor[clear])  # the undistorted sensor, bit for bit, outside glass
        check_points(msgs["points"], fused, k, 4, colors=overlay)
        info = msgs["camera_info"]  # the geometry the outputs are in: undistorted, same K
        assert list(info["d"]) == [0.0] * 5 and list(info["k"]) == list(kk.reshape(-1))
        assert list(info["p"]) == [fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0]
