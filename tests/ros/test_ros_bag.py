"""``silica bag`` end to end on small recordings made from the real shared RGB-D frames.

Each output is read back with ``mcap`` + ``mcap-ros2-support`` (not rosbags) and checked field by field:
encodings, step, stamps, frame ids, bag times, fused depth equal to the sensor outside the glass mask and
to the aligned depth inside it, the PointCloud2 layout and every point against the published depth.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import ros_helpers as rh
import yaml
from ros_helpers import PROCESSING

from silica_client.ros.backend import ServiceBackend
from silica_core.cli import main
from silica_core.local_backend import LocalBackend
from silica_protocol.errors import InputError
from silica_protocol.ros.bag import BagOptions, process_bag

OUT = ("glass_mask", "fused_depth", "aligned_depth", "points", "camera_info")
TOPIC_ARGS = ["--color", rh.COLOR, "--depth", rh.DEPTH, "--info", rh.INFO]


@pytest.fixture(scope="module")
def shots169(shared_data):
    """Two ClearGrasp frames, 160x90 (at PROCESSING px the model calls 130 all glass, 080 none)."""
    return [rh.cleargrasp(shared_data, "130"), rh.cleargrasp(shared_data, "080")]


@pytest.fixture(scope="module")
def shots43(shared_data):
    """TUM (partly glass, with an accepted fit) and NYU, 160x120."""
    return [rh.tum(shared_data), rh.nyu(shared_data)]


def expected_raw(sensor_m: np.ndarray, encoding: str) -> np.ndarray:
    """The sensor depth as a REP 118 image holds it."""
    if encoding == "16UC1":
        return np.where(np.isfinite(sensor_m), np.rint(np.nan_to_num(sensor_m) * 1000.0), 0).astype(np.uint16)
    return sensor_m.astype(np.float32)


def to_metres(raw: np.ndarray, encoding: str) -> np.ndarray:
    if encoding == "16UC1":
        z = raw.astype(np.float32) / np.float32(1000.0)
        z[raw == 0] = np.nan
        return z
    return raw


def check_output(rec: rh.Recording, out_dir, encoding: str, *, copied=(rh.COLOR, rh.DEPTH, rh.INFO), sensor_m=None,
                 model: str = "plumb_bob", n_d: int = 5, undecided=None, glass_needed: bool = True) -> list:
    """Check every output message of a run against the recording; returns (mask, fused raw, number of glass
    pixels given model depth) per frame. ``sensor_m``: the sensor depth as the outputs see it (undistorted),
    per frame, with ``undecided`` pixels (nearest source too close to call) left out of the comparison."""
    got = rh.read_mcap(out_dir)
    n = len(rec.shots)
    schemas = {"glass_mask": "sensor_msgs/msg/Image", "fused_depth": "sensor_msgs/msg/Image",
               "aligned_depth": "sensor_msgs/msg/Image", "points": "sensor_msgs/msg/PointCloud2",
               "camera_info": "sensor_msgs/msg/CameraInfo"}
    for name, schema in schemas.items():
        assert [s for _, s, _ in got[f"/silica/{name}"]] == [schema] * n, name
    frames, glass_seen, clear_seen = [], 0, 0
    for i, shot in enumerate(rec.shots):
        msgs = {name: got[f"/silica/{name}"][i] for name in OUT}
        for name, (log_time, _, msg) in msgs.items():  # stamps, frame ids and bag times are the colour frame's
            assert (log_time, rh.stamp_ns(msg), msg.header.frame_id) == (rec.bag_times[i], rec.color_stamps[i],
                                                                       rh.OPTICAL), name
        h, w = shot.depth_mm.shape
        mask_msg = msgs["glass_mask"][2]
        assert (mask_msg.encoding, mask_msg.height, mask_msg.width, mask_msg.step, mask_msg.is_bigendian) == (
            "mono8", h, w, w, 0)
        mask = rh.image_array(mask_msg)
        assert set(np.unique(mask)) <= {0, 255}
        glass = mask == 255
        depth = {}
        for name in ("fused_depth", "aligned_depth"):
            msg = msgs[name][2]
            size = 2 if encoding == "16UC1" else 4
            assert (msg.encoding, msg.height, msg.width, msg.step, msg.is_bigendian) == (encoding, h, w, w * size, 0)
            depth[name] = rh.image_array(msg)
        fused, aligned = depth["fused_depth"], depth["aligned_depth"]
        seen = rec.sensor_m[i] if sensor_m is None else sensor_m[i]
        sensor = expected_raw(seen, encoding)
        valid = np.isfinite(seen)
        if undecided is not None:
            valid &= ~undecided[i]
        outside = ~glass & valid
        assert np.array_equal(fused[outside], sensor[outside])  # the sensor, untouched, outside the glass
        blind = ~glass & ~np.isfinite(seen)  # no reading and no glass: still invalid (0 / NaN)
        if undecided is not None:
            blind &= ~undecided[i]
        assert (fused[blind] == 0).all() if encoding == "16UC1" else np.isnan(fused[blind]).all()
        assert np.array_equal(fused[glass], aligned[glass], equal_nan=True)  # the model's depth inside it
        glass_seen += int(glass.any())
        clear_seen += int(outside.any())
        # the cloud: x y z float32, dense, one point per valid fused pixel, row-major, from K
        pc = msgs["points"][2]
        layout = [(f.name, f.offset, f.datatype, f.count) for f in pc.fields]
        assert layout in ([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)],
                          [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("rgb", 12, 7, 1)])
        step = 4 * len(layout)
        z = to_metres(fused, encoding)
        keep = np.isfinite(z) & (z > 0)
        assert (pc.height, pc.width, pc.point_step, pc.row_step, pc.is_bigendian, pc.is_dense) == (
            1, int(keep.sum()), step, step * int(keep.sum()), False, True)
        pts = np.frombuffer(bytes(pc.data), "<f4").reshape(-1, len(layout))[:, :3]
        assert len(bytes(pc.data)) == pc.row_step
        fx, fy, cx, cy = shot.k
        v, u = np.nonzero(keep)
        assert np.array_equal(pts[:, 2], z[keep])
        assert np.allclose(pts[:, 0], (u - cx) * z[keep] / fx, rtol=1e-5, atol=1e-6)
        assert np.allclose(pts[:, 1], (v - cy) * z[keep] / fy, rtol=1e-5, atol=1e-6)
        info = msgs["camera_info"][2]
        assert list(info.k) == [fx, 0, cx, 0, fy, cy, 0, 0, 1] and (info.height, info.width) == (h, w)
        assert info.distortion_model == model and list(info.d) == [0.0] * n_d  # zero: the outputs' geometry
        assert list(info.r) == [1, 0, 0, 0, 1, 0, 0, 0, 1] and list(info.p) == [fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0]
        repaired = int((fused[glass] > 0).sum()) if encoding == "16UC1" else int(np.isfinite(fused[glass]).sum())
        frames.append((glass, fused, repaired))
    assert glass_seen and clear_seen or not glass_needed, "no glass, or only glass: these checks would be vacuous"
    for topic in copied:  # copied through: every message, same bag times and stamps
        times = [t for t, _, _ in got[topic]]
        assert times == sorted(times) and len(times) >= n
        assert {rh.stamp_ns(msg) for _, _, msg in got[topic]} >= set(rec.color_stamps if topic != rh.DEPTH
                                                                       else rec.depth_stamps)
    return frames


def test_cli_local_on_a_sqlite3_bag_of_raw_images(tmp_path, shots169, ros_pipeline):
    rec = rh.write_recording(tmp_path / "in", shots169, storage="sqlite3", color="rgb8", depth="16UC1",
                             unpaired=True)
    summary = tmp_path / "summary.json"
    rc = main(["bag", str(rec.path), str(tmp_path / "out"), *TOPIC_ARGS, "--local", "--processing-resolution",
               str(PROCESSING), "--summary", str(summary), "--no-progress"])
    assert rc == 0
    frames = check_output(rec, tmp_path / "out", "16UC1")
    s = json.loads(summary.read_text())
    assert (s["color_frames"], s["depth_frames"], s["paired"], s["processed"], s["unused_depth"]) == (3, 3, 2, 2, 1)
    assert s["skipped"] == {"no depth frame within 0.05 s of the colour stamp": 1} and s["failed"] == {}
    got = rh.read_mcap(tmp_path / "out")
    assert len(got[rh.COLOR]) == 3 and len(got[rh.DEPTH]) == 3  # unpaired frames are still copied
    assert np.array_equal(rh.image_array(got[rh.DEPTH][0][2]), shots169[0].depth_mm)  # byte for byte
    # the same model in-process gives the same masks (the CLI loaded its own copy)
    local = process_bag(rec.path, tmp_path / "again", LocalBackend(ros_pipeline), BagOptions(
        rh.COLOR, rh.DEPTH, rh.INFO, progress=False))
    assert local.processed == 2
    for (glass, fused, _), (glass2, fused2, _) in zip(frames, check_output(rec, tmp_path / "again", "16UC1")):
        assert np.array_equal(glass, glass2) and np.array_equal(fused, fused2)


def test_cli_url_streams_a_compressed_mcap_through_the_service_without_torch(tmp_path, shots169, served,
                                                                             ros_pipeline):
    rec = rh.write_recording(tmp_path / "in", shots169, color="jpeg", depth="cd16")
    code = ("import sys; from silica_core.cli import main; rc = main(sys.argv[1:]); "
            "print('torch imported:', 'torch' in sys.modules); sys.exit(rc)")
    run = subprocess.run([sys.executable, "-c", code, "bag", str(rec.path), str(tmp_path / "out"), *TOPIC_ARGS,
                          "--url", served.url, "--no-progress"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "torch imported: False" in run.stdout and "2 paired, 0 skipped, 2 processed, 0 failed" in run.stdout
    remote = check_output(rec, tmp_path / "out", "16UC1")
    # the service and the local pipeline agree on the same decoded frames
    process_bag(rec.path, tmp_path / "local", LocalBackend(ros_pipeline), BagOptions(rh.COLOR, rh.DEPTH, rh.INFO,
                                                                                     progress=False))
    for (glass, fused, _), (glass2, fused2, _) in zip(remote, check_output(rec, tmp_path / "local", "16UC1")):
        assert (glass == glass2).mean() > 0.995
        same = glass == glass2
        assert np.array_equal(fused[same & ~glass], fused2[same & ~glass])


def test_32fc1_bgr8_mcap_keeps_metres_and_copies_every_topic(tmp_path, shots43, ros_pipeline):
    rec = rh.write_recording(tmp_path / "in", shots43, color="bgr8", depth="32FC1", chatter=True)
    s = process_bag(rec.path, tmp_path / "out", LocalBackend(ros_pipeline),
                    BagOptions(rh.COLOR, rh.DEPTH, rh.INFO, copy="all", progress=False))
    assert (s.paired, s.processed, dict(s.failed)) == (2, 2, {})
    assert sum(r for _, _, r in check_output(rec, tmp_path / "out", "32FC1")) > 100  # glass given model depth
    got = rh.read_mcap(tmp_path / "out")
    assert [msg.data for _, _, msg in got["/chatter"]] == ["frame 0", "frame 1"]
    assert s.copied["/chatter"] == 2
    # the output as input (a bare .mcap file): its /silica/* topics are replaced, never doubled
    s = process_bag(tmp_path / "out" / "out.mcap", tmp_path / "again", LocalBackend(ros_pipeline),
                    BagOptions(rh.COLOR, rh.DEPTH, rh.INFO, copy="all", progress=False))
    assert s.processed == 2 and set(s.not_copied) == {f"/silica/{n}" for n in OUT}
    check_output(rec, tmp_path / "again", "32FC1")


def test_service_backend_on_compressed_32fc1_depth_and_a_16uc1_override(tmp_path, shots43, served):
    rec = rh.write_recording(tmp_path / "in", shots43, color="png", depth="cd32", storage="sqlite3")
    with ServiceBackend(served.url) as backend:
        s = process_bag(rec.path, tmp_path / "out", backend, BagOptions(rh.COLOR, rh.DEPTH, rh.INFO, progress=False))
        assert (s.processed, dict(s.failed)) == (2, {})
        frames = check_output(rec, tmp_path / "out", "32FC1")  # the input's encoding, exact outside the glass
        assert sum(r for _, _, r in frames) > 100
        s = process_bag(rec.path, tmp_path / "mm", backend, BagOptions(rh.COLOR, rh.DEPTH, rh.INFO, copy="none",
                                                                       depth_encoding="16UC1", progress=False))
    assert s.processed == 2
    check_output(rec, tmp_path / "mm", "16UC1", copied=())
    assert not set(rh.read_mcap(tmp_path / "mm")) & {rh.COLOR, rh.DEPTH, rh.INFO}  # --copy none


def test_ros1_bag_in_gives_a_ros2_mcap_out(tmp_path, shots169, ros_pipeline):
    rec = rh.write_recording(tmp_path / "in.bag", shots169, ros1=True, color="rgba8", depth="16UC1")
    s = process_bag(rec.path, tmp_path / "out", LocalBackend(ros_pipeline),
                    BagOptions(rh.COLOR, rh.DEPTH, rh.INFO, progress=False))
    assert (s.processed, dict(s.failed), s.not_copied) == (2, {}, {})
    check_output(rec, tmp_path / "out", "16UC1")
    info = rh.read_mcap(tmp_path / "out")[rh.INFO][0][2]  # ROS 1's K is ROS 2's k in the copy
    assert list(info.k)[:3] == [shots169[0].k[0], 0, shots169[0].k[2]]


@pytest.mark.parametrize("model, d", [("plumb_bob", rh.D435_PLUMB_BOB), ("rational_polynomial", rh.RATIONAL)])
def test_a_distorted_camera_is_undistorted_and_described(tmp_path, shots169, model, d):
    import cv2

    rec = rh.write_recording(tmp_path / "in", shots169, info_kwargs={"d": d, "model": model})
    rc = main(["bag", str(rec.path), str(tmp_path / "out"), *TOPIC_ARGS, "--local", "--processing-resolution",
               str(PROCESSING), "--no-progress", "--outputs", ",".join(OUT + ("overlay",)), "--point-color", "overlay"])
    assert rc == 0
    # the depth through the undistortion with nearest-neighbour, from the distortion model written out in the test
    seen, undecided = zip(*(rh.undistorted_depth(sensor, shot.k, d) for sensor, shot in zip(rec.sensor_m, shots169)))
    assert all(u.mean() < 0.01 for u in undecided)
    frames = check_output(rec, tmp_path / "out", "16UC1", sensor_m=seen, undecided=undecided, model=model, n_d=len(d))
    got = rh.read_mcap(tmp_path / "out")
    for i, (shot, (glass, fused, _)) in enumerate(zip(shots169, frames)):
        fx, fy, cx, cy = shot.k
        kk = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        undistorted = cv2.undistort(shot.rgb, kk, np.array(d))  # what the paper's node feeds its model
        ov = got["/silica/overlay"][i][2]
        assert (ov.encoding, ov.height, ov.width, ov.step, rh.stamp_ns(ov)) == ("rgb8", 90, 160, 480,
                                                                                rec.color_stamps[i])
        shown = np.frombuffer(bytes(ov.data), np.uint8).reshape(90, 160, 3)
        assert np.array_equal(shown, rh.tinted(undistorted, glass))
        pc = got["/silica/points"][i][2]  # coloured from the overlay, packed rgb at offset 12
        assert [(f.name, f.offset) for f in pc.fields] == [("x", 0), ("y", 4), ("z", 8), ("rgb", 12)]
        assert pc.point_step == 16 and pc.row_step == 16 * pc.width
        rows = np.frombuffer(bytes(pc.data), "<f4").reshape(-1, 4)
        keep = fused > 0
        assert np.array_equal(rh.unpack_rgb(rows[:, 3]), shown[keep])
        assert np.array_equal(rows[:, 2], fused[keep].astype(np.float32) / np.float32(1000.0))
    # the input camera info is copied as it came (distorted): only the outputs' own is undistorted
    assert list(got[rh.INFO][0][2].d) == list(d)


def test_fisheye_is_refused_with_the_reason_and_rectified_images_use_p(tmp_path, shots169, served, capsys):
    rec = rh.write_recording(tmp_path / "in", shots169, info_kwargs={"d": (0.1, 0.0, 0.0, 0.0),
                                                                     "model": "equidistant"})
    rc = main(["bag", str(rec.path), str(tmp_path / "out"), *TOPIC_ARGS, "--url", served.url, "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 1
    assert "failed 2: unsupported_distortion: camera info has equidistant distortion with non-zero" in out
    assert "no frame was processed" in out and "wrote nothing" in out
    assert not (tmp_path / "out").exists()  # no output bag of copied inputs only
    # the same recording as rectified images: P is used and every frame goes through
    assert main(["bag", str(rec.path), str(tmp_path / "rect"), *TOPIC_ARGS, "--url", served.url, "--rectified",
                 "--no-progress"]) == 0


def test_bad_inputs_are_refused_before_any_model_or_stream(tmp_path, shots169, capsys):
    rec = rh.write_recording(tmp_path / "in", shots169[:1])
    nowhere = ["--url", "http://127.0.0.1:9", "--timeout", "1"]  # nothing listens there

    def err(*args):
        assert main(["bag", *map(str, args), *nowhere, "--no-progress"]) == 1
        return capsys.readouterr().err

    e = err(rec.path, tmp_path / "o1", "--color", "/camera/rgb", "--depth", rh.DEPTH, "--info", rh.INFO)
    assert "colour topic '/camera/rgb' is not in the bag; it has /camera/aligned_depth_to_color/image_raw " \
           "(sensor_msgs/msg/Image)" in e
    e = err(rec.path, tmp_path / "o2", "--color", rh.INFO, "--depth", rh.DEPTH, "--info", rh.COLOR)
    assert "colour topic /camera/color/camera_info is sensor_msgs/msg/CameraInfo, expected sensor_msgs/msg/Image or " \
           "sensor_msgs/msg/CompressedImage" in e
    no_info = rh.write_recording(tmp_path / "noinfo", shots169[:1], info_messages=False)
    e = err(no_info.path, tmp_path / "o3", *TOPIC_ARGS)
    assert "camera info topic /camera/color/camera_info has no messages" in e
    e = err(rec.path, rec.path, *TOPIC_ARGS)
    assert "exists; choose a new output path" in e
    (tmp_path / "junk").mkdir()
    e = err(tmp_path / "junk", tmp_path / "o4", *TOPIC_ARGS)
    assert "cannot read" in e and "as a bag" in e
    e = err(rec.path, tmp_path / "o5", *TOPIC_ARGS, "--outputs", "mask,points")
    assert "unknown outputs ['mask']" in e
    broken = rh.write_recording(tmp_path / "broken", shots169[:1], corrupt=True)
    e = err(broken.path, tmp_path / "o6", *TOPIC_ARGS)
    assert "cannot decode the sensor_msgs/msg/Image on /camera/color/image_raw at bag time" in e
    assert not any((tmp_path / f"o{i}").exists() for i in range(1, 7))
    # a well-formed recording does reach the backend, and the dead service is reported as such
    e = err(rec.path, tmp_path / "o7", *TOPIC_ARGS)
    assert "cannot open a stream to http://127.0.0.1:9" in e and not (tmp_path / "o7").exists()


def test_process_bag_refuses_bad_options(tmp_path, shots169, ros_pipeline):
    rec = rh.write_recording(tmp_path / "in", shots169[:1])
    with pytest.raises(InputError, match="copy must be one of inputs, all, none"):
        process_bag(rec.path, tmp_path / "o", LocalBackend(ros_pipeline), BagOptions(rh.COLOR, rh.DEPTH, rh.INFO,
                                                                                     copy="some"))
    with pytest.raises(InputError, match="slop must be >= 0"):
        process_bag(rec.path, tmp_path / "o", LocalBackend(ros_pipeline), BagOptions(rh.COLOR, rh.DEPTH, rh.INFO,
                                                                                     slop_s=-1))


@pytest.mark.parametrize("lag, paired", [(50_000_000, 2), (50_000_001, 0), (-50_000_000, 2), (-50_000_001, 0)])
def test_bag_pairing_at_both_edges_of_the_slop(tmp_path, shots169, lag, paired):
    from silica_protocol.ros.bag import BagJob

    rec = rh.write_recording(tmp_path / "in", shots169, depth_lag=lag, period=500_000_000)
    with BagJob(rec.path, tmp_path / "out", BagOptions(rh.COLOR, rh.DEPTH, rh.INFO, slop_s=0.05)) as job:
        s = job.summary
    assert (s.paired, s.unused_depth, sum(s.skipped.values())) == (paired, 2 - paired, 2 - paired)


def test_colour_depth_and_info_must_be_three_topics(tmp_path, shots169, capsys):
    rec = rh.write_recording(tmp_path / "in", shots169[:1])
    for args in (["--color", rh.COLOR, "--depth", rh.COLOR, "--info", rh.INFO],
                 ["--color", rh.COLOR, "--depth", rh.DEPTH, "--info", rh.DEPTH]):
        assert main(["bag", str(rec.path), str(tmp_path / "out"), *args, "--local", "--no-progress"]) == 1
        err = capsys.readouterr().err
        assert "name the same topic" in err and "three topics" in err
        assert not (tmp_path / "out").exists()  # refused before anything was written: a rerun is not output_exists


def test_a_partial_run_is_marked_and_reported(tmp_path, shared_data, capsys):
    good = rh.cleargrasp(shared_data, "130")
    unregistered = rh.Shot(good.rgb, rh.tum(shared_data).depth_mm, good.k)  # 160x120 depth for a 160x90 image
    rec = rh.write_recording(tmp_path / "in", [good, unregistered])
    rc = main(["bag", str(rec.path), str(tmp_path / "out"), *TOPIC_ARGS, "--local", "--processing-resolution",
               str(PROCESSING), "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 1 and "1 processed, 1 failed" in out and "failed 1: shape_mismatch" in out
    assert "is partial: 1 of 2 paired frames failed" in out
    meta = yaml.safe_load((tmp_path / "out" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["custom_data"]["silica.partial"] == "1 of 2 paired frames failed"
    assert json.loads(meta["custom_data"]["silica.summary"])["failed"] == {out.split("failed 1: ")[1].split("\n")[0]: 1}


def test_transforms_are_copied_with_the_inputs(tmp_path, shots169, ros_pipeline):
    rec = rh.write_recording(tmp_path / "in", shots169, tf=True, chatter=True)
    s = process_bag(rec.path, tmp_path / "out", LocalBackend(ros_pipeline), BagOptions(rh.COLOR, rh.DEPTH, rh.INFO,
                                                                                       progress=False))
    got = rh.read_mcap(tmp_path / "out")
    assert s.copied["/tf_static"] == 1 and s.copied["/tf"] == 2 and "/chatter" not in got
    static = got["/tf_static"][0][2].transforms[0]
    assert (static.header.frame_id, static.child_frame_id) == ("camera_link", rh.OPTICAL)
    assert got["/tf"][0][1] == "tf2_msgs/msg/TFMessage"
    s = process_bag(rec.path, tmp_path / "none", LocalBackend(ros_pipeline), BagOptions(
        rh.COLOR, rh.DEPTH, rh.INFO, copy="none", progress=False))
    assert "/tf" not in rh.read_mcap(tmp_path / "none")


@pytest.mark.parametrize("distro, version", [(None, 5), ("humble", 5), ("jazzy", 9), ("kilted", 9)])
def test_the_output_metadata_is_what_the_chosen_distro_reads(tmp_path, shots169, ros_pipeline, distro, version):
    from rosbags.highlevel import AnyReader

    rec = rh.write_recording(tmp_path / "in", shots169[:1])
    opts = BagOptions(rh.COLOR, rh.DEPTH, rh.INFO, progress=False, **({"ros_distro": distro} if distro else {}))
    process_bag(rec.path, tmp_path / "out", LocalBackend(ros_pipeline), opts)
    meta = yaml.safe_load((tmp_path / "out" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == version and meta["storage_identifier"] == "mcap"
    assert meta["relative_file_paths"] == ["out.mcap"] and meta["files"][0]["path"] == "out.mcap"
    for t in meta["topics_with_message_count"]:
        qos = t["topic_metadata"]["offered_qos_profiles"]
        if version == 5:  # as Humble writes it: a YAML string of numeric policies, no type hashes
            assert isinstance(qos, str) and "type_description_hash" not in t["topic_metadata"]
            assert "ros_distro" not in meta
            for profile in yaml.safe_load(qos) or []:
                assert all(isinstance(profile[k], int) for k in ("history", "reliability", "durability"))
        else:  # Jazzy's: a list of profiles with named policies
            assert isinstance(qos, list)
    with AnyReader([tmp_path / "out"]) as reader:  # and an independent reader takes it
        assert {c.topic for c in reader.connections} >= {"/silica/fused_depth", rh.COLOR}
        assert sum(1 for _ in reader.messages()) == meta["message_count"]
    check_output(rec, tmp_path / "out", "16UC1", glass_needed=False)


def test_local_with_no_progress_prints_no_loading_bar(tmp_path, shots169, capsys):
    rec = rh.write_recording(tmp_path / "in", shots169[:1])
    assert main(["bag", str(rec.path), str(tmp_path / "out"), *TOPIC_ARGS, "--local", "--processing-resolution",
                 str(PROCESSING), "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "Loading" not in captured.err and "it/s" not in captured.err, captured.err
    assert "1 paired, 0 skipped, 1 processed, 0 failed" in captured.out
