"""silica_protocol.ros.messages on rosbags' own message classes: every encoding read and written, and the errors."""

from __future__ import annotations

import numpy as np
import pytest
import ros_helpers as rh

from silica_protocol.errors import InputError
from silica_protocol.ros import messages as m


@pytest.fixture(scope="module")
def ts():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


@pytest.fixture(scope="module")
def ts1():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC)


@pytest.fixture(scope="module")
def shot(shared_data):
    return rh.cleargrasp(shared_data, "080")


def hdr(ts, ns=1_700_000_000_123_456_789, frame="cam"):
    return rh._header(ts, ns, frame, False)


@pytest.mark.parametrize("kind", ["rgb8", "bgr8", "rgba8", "bgra8"])
def test_colour_images_of_every_channel_order_read_as_rgb(ts, shot, kind):
    msg = rh.color_message(ts, hdr(ts), shot.rgb, kind)
    assert np.array_equal(m.color_to_rgb(msg), shot.rgb)
    if kind == "bgr8":  # the helper pads each bgr8 row by 4 bytes: the step is honoured
        assert msg.step == 160 * 3 + 4


def test_mono8_is_repeated_to_three_channels(ts, shot):
    out = m.color_to_rgb(rh.color_message(ts, hdr(ts), shot.rgb, "mono8"))
    assert out.shape == shot.rgb.shape and np.array_equal(out[..., 2], shot.rgb[..., 0])


def test_compressed_colour_decodes_png_exactly_and_jpeg_closely(ts, shot):
    assert np.array_equal(m.color_to_rgb(rh.color_message(ts, hdr(ts), shot.rgb, "png")), shot.rgb)
    jpeg = m.color_to_rgb(rh.color_message(ts, hdr(ts), shot.rgb, "jpeg"))
    assert jpeg.shape == shot.rgb.shape and np.abs(jpeg.astype(int) - shot.rgb).mean() < 4


def test_bad_colour_inputs_say_what_is_wrong(ts, shot):
    msg = rh.color_message(ts, hdr(ts), shot.rgb, "rgb8")
    with pytest.raises(InputError, match="encoding 'yuv422' is not supported; use one of rgb8"):
        m.color_to_rgb(type(msg)(**{**msg.__dict__, "encoding": "yuv422"}))
    with pytest.raises(InputError, match="step 100 is less than width x bytes per pixel = 160 x 3 = 480"):
        m.color_to_rgb(type(msg)(**{**msg.__dict__, "step": 100}))
    with pytest.raises(InputError, match="data has 43199 bytes but step x height = 480 x 90 = 43200"):
        m.color_to_rgb(type(msg)(**{**msg.__dict__, "data": msg.data[:-1]}))
    with pytest.raises(InputError, match="zero size"):
        m.color_to_rgb(type(msg)(**{**msg.__dict__, "height": 0, "data": msg.data[:0]}))
    cd, _ = rh.depth_message(ts, hdr(ts), shot.depth_mm, "cd16")
    with pytest.raises(InputError, match="colour topic carries compressedDepth"):
        m.color_to_rgb(cd)
    garbage = type(cd)(header=cd.header, format="jpeg", data=np.frombuffer(b"not an image", np.uint8))
    with pytest.raises(InputError, match=r"colour CompressedImage \('jpeg'\)"):
        m.color_to_rgb(garbage)


def test_16uc1_is_millimetres_with_zero_invalid_little_and_big_endian(ts, shot):
    msg, expect = rh.depth_message(ts, hdr(ts), shot.depth_mm, "16UC1")
    metres, enc = m.depth_to_metres(msg)
    assert enc == "16UC1" and metres.dtype == np.float32 and msg.step == 160 * 2 + 2
    assert np.array_equal(metres, expect, equal_nan=True)
    assert np.isnan(metres[shot.depth_mm == 0]).all() and (shot.depth_mm == 0).any()
    big = rh._image(ts, hdr(ts), shot.depth_mm, "16UC1", bigendian=True)
    assert big.data[1] == (shot.depth_mm[0, 0] & 0xFF)  # really stored big-endian
    assert np.array_equal(m.depth_to_metres(big)[0], expect, equal_nan=True)


def test_32fc1_is_metres_with_nan_zero_and_negative_invalid(ts, shot):
    depth = shot.depth_m.copy()
    depth[0, :3] = [0.0, -1.0, np.inf]
    msg = rh._image(ts, hdr(ts), depth, "32FC1")
    metres, enc = m.depth_to_metres(msg)
    assert enc == "32FC1" and np.isnan(metres[0, :3]).all()
    assert np.array_equal(metres[1:], shot.depth_m[1:], equal_nan=True)


def test_compressed_depth_16uc1_and_32fc1_decode_like_the_transport(ts, shot):
    msg16, expect16 = rh.depth_message(ts, hdr(ts), shot.depth_mm, "cd16")
    metres, enc = m.depth_to_metres(msg16)
    assert enc == "16UC1" and np.array_equal(metres, expect16, equal_nan=True)
    msg32, expect32 = rh.depth_message(ts, hdr(ts), shot.depth_mm, "cd32")
    metres, enc = m.depth_to_metres(msg32)
    assert enc == "32FC1" and np.allclose(metres, expect32, rtol=1e-6, equal_nan=True)
    ok = shot.depth_mm > 0  # inverse-depth quantisation keeps depth within a few mm at these ranges
    assert np.nanmax(np.abs(metres[ok] - shot.depth_m[ok])) < 0.01


def test_bad_depth_inputs_say_what_is_wrong(ts, shot):
    msg, _ = rh.depth_message(ts, hdr(ts), shot.depth_mm, "16UC1")
    with pytest.raises(InputError, match="depth image encoding 'mono16' is not supported; use 16UC1"):
        m.depth_to_metres(type(msg)(**{**msg.__dict__, "encoding": "mono16"}))
    cd, _ = rh.depth_message(ts, hdr(ts), shot.depth_mm, "cd16")
    make = type(cd)
    with pytest.raises(InputError, match="is not compressedDepth"):
        m.depth_to_metres(make(header=cd.header, format="png", data=cd.data))
    with pytest.raises(InputError, match="'compressedDepth rvl' is not supported: only PNG"):
        m.depth_to_metres(make(header=cd.header, format="16UC1; compressedDepth rvl", data=cd.data))
    with pytest.raises(InputError, match="compressedDepth encoding '8UC1' is not supported"):
        m.depth_to_metres(make(header=cd.header, format="8UC1; compressedDepth png", data=cd.data))
    with pytest.raises(InputError, match="no room for its 12-byte header"):
        m.depth_to_metres(make(header=cd.header, format=cd.format, data=cd.data[:12]))
    with pytest.raises(InputError, match="compressedDepth"):
        m.depth_to_metres(make(header=cd.header, format=cd.format, data=cd.data[:40]))  # truncated PNG


def test_camera_info_gives_k_and_refuses_what_it_cannot_honour(ts, shot):
    info = rh.camera_info(ts, hdr(ts), shot.k, (90, 160))
    k = m.camera_info_to_intrinsics(info, (90, 160))
    assert (k.fx, k.fy, k.cx, k.cy) == shot.k
    zero_rational = rh.camera_info(ts, hdr(ts), shot.k, (90, 160), d=(0.0,) * 8, model="rational_polynomial")
    assert m.camera_info_to_intrinsics(zero_rational, (90, 160)) == k
    distorted = rh.camera_info(ts, hdr(ts), shot.k, (90, 160), d=(0.1, -0.05, 0.0, 0.0, 0.0))
    with pytest.raises(InputError, match="plumb_bob distortion with non-zero coefficients") as err:
        m.camera_info_to_intrinsics(distorted, (90, 160))
    assert err.value.code == "unsupported_distortion" and "--rectified" in str(err.value)
    fisheye = rh.camera_info(ts, hdr(ts), shot.k, (90, 160), d=(0.0,) * 4, model="equidistant")
    with pytest.raises(InputError, match="'equidistant' is not a pinhole"):
        m.camera_info_to_intrinsics(fisheye, (90, 160))
    # rectified images: P is used and D describes the raw camera
    assert m.camera_info_to_intrinsics(distorted, (90, 160), rectified=True) == k
    with pytest.raises(InputError, match="describes a 160x90 image but the colour image is 320x180"):
        m.camera_info_to_intrinsics(info, (180, 320))
    with pytest.raises(InputError, match="not calibrated"):
        m.camera_info_to_intrinsics(rh.camera_info(ts, hdr(ts), (0, 0, 0, 0), (90, 160)), (90, 160))
    with pytest.raises(InputError, match="no camera info") as err:
        m.camera_info_to_intrinsics(None, (90, 160))
    assert err.value.code == "missing_camera_info"


def test_camera_info_binning_and_roi_are_applied(ts):
    info = rh.camera_info(ts, hdr(ts), (400.0, 400.0, 320.0, 240.0), (480, 640))
    info.binning_x = info.binning_y = 2
    k = m.camera_info_to_intrinsics(info, (240, 320))
    assert (k.fx, k.fy, k.cx, k.cy) == (200.0, 200.0, 160.0, 120.0)
    info.binning_x = info.binning_y = 1
    info.roi.x_offset, info.roi.y_offset, info.roi.width, info.roi.height = 200, 150, 200, 100
    k = m.camera_info_to_intrinsics(info, (100, 200))
    assert (k.fx, k.cx, k.cy) == (400.0, 120.0, 90.0)
    with pytest.raises(InputError, match="principal point"):  # a ROI that leaves the centre outside the image
        info.roi.x_offset = 400
        m.camera_info_to_intrinsics(info, (100, 200))


def test_ros1_camera_info_upper_case_fields_are_read(ts1, shot):
    info = rh.camera_info(ts1, rh._header(ts1, 5, "cam", True), shot.k, (90, 160), ros1=True)
    assert m.camera_info_to_intrinsics(info, (90, 160)).fx == shot.k[0]
    fields = m.camera_info_fields(m.Header(1, 2, "cam"), info)
    assert list(fields["k"]) == list(info.K) and fields["distortion_model"] == "plumb_bob"


def test_outputs_are_rep118_images_and_a_dense_xyz_cloud():
    h = m.Header(12, 34, "cam")
    mask = np.array([[True, False, True]])
    f = m.mask_fields(h, mask)
    assert (f["encoding"], f["step"], list(f["data"])) == ("mono8", 3, [255, 0, 255])
    depth = np.array([[1.2344, np.nan, 70.0, -1.0]], np.float32)
    f16 = m.depth_fields(h, depth, "16UC1")
    assert (f16["encoding"], f16["step"], f16["is_bigendian"]) == ("16UC1", 8, 0)
    assert np.frombuffer(f16["data"].tobytes(), "<u2").tolist() == [1234, 0, 0, 0]  # >65.535 m is invalid too
    f32 = m.depth_fields(h, depth, "32FC1")
    v = np.frombuffer(f32["data"].tobytes(), "<f4")
    assert f32["step"] == 16 and v[0] == np.float32(1.2344) and v[2] == 70.0 and np.isnan(v[[1, 3]]).all()
    with pytest.raises(InputError, match="16UC1 or 32FC1"):
        m.depth_fields(h, depth, "8UC1")
    pts = np.array([[1, 2, 3], [4, 5, 6]], np.float32)
    pc = m.pointcloud_fields(h, pts)
    assert [(x["name"], x["offset"], x["datatype"], x["count"]) for x in pc["fields"]] == [
        ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)]
    assert (pc["height"], pc["width"], pc["point_step"], pc["row_step"], pc["is_dense"]) == (1, 2, 12, 24, True)
    assert np.array_equal(np.frombuffer(pc["data"].tobytes(), "<f4").reshape(2, 3), pts)
    with pytest.raises(InputError, match=r"points must be \[N, 3\]"):
        m.pointcloud_fields(h, pts[:, :2])


def test_header_stamp_arithmetic(ts):
    h = m.Header.of(hdr(ts, 1_700_000_000_123_456_789, "x"))
    assert (h.sec, h.nanosec, h.frame_id, h.ns) == (1_700_000_000, 123_456_789, "x", 1_700_000_000_123_456_789)
    assert abs(h.seconds - 1_700_000_000.123456789) < 1e-6


def test_read_frame_undistorts_both_images_and_describes_the_result(ts, shot):
    import cv2

    from silica_protocol.ros.frames import read_frame

    h = hdr(ts)
    color = rh.color_message(ts, h, shot.rgb, "rgb8")
    depth, sensor = rh.depth_message(ts, h, shot.depth_mm, "16UC1")
    info = rh.camera_info(ts, h, shot.k, (90, 160), d=rh.D435_PLUMB_BOB)
    frame = read_frame(color, depth, info)
    fx, fy, cx, cy = shot.k
    kk = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    assert np.array_equal(frame.rgb, cv2.undistort(shot.rgb, kk, np.array(rh.D435_PLUMB_BOB)))  # bit for bit
    want, undecided = rh.undistorted_depth(sensor, shot.k, rh.D435_PLUMB_BOB)
    assert np.array_equal(frame.depth_m[~undecided], want[~undecided], equal_nan=True)
    assert not np.array_equal(frame.depth_m, sensor, equal_nan=True)  # the coefficients did something
    assert list(frame.info.d) == [0.0] * 5 and list(frame.info.k) == list(kk.reshape(-1))
    assert (frame.intrinsics.fx, frame.intrinsics.cx) == (fx, cx)
    # rectified: nothing is undone, P is used
    assert np.array_equal(read_frame(color, depth, info, rectified=True).rgb, shot.rgb)


def test_undistortion_refuses_what_it_cannot_do(ts, shot):
    from silica_protocol.ros.undistort import undistortion

    h = hdr(ts)
    assert undistortion(rh.camera_info(ts, h, shot.k, (90, 160)), (90, 160)) is None  # zero: nothing to undo
    assert undistortion(rh.camera_info(ts, h, shot.k, (90, 160), d=(0.1,) * 4, model="equidistant"), (90, 160)) is None
    binned = rh.camera_info(ts, h, shot.k, (90, 160), d=rh.D435_PLUMB_BOB)
    binned.binning_x = 2
    with pytest.raises(InputError, match="binned or ROI") as err:
        undistortion(binned, (90, 160))
    assert err.value.code == "unsupported_distortion"
    with pytest.raises(InputError, match="3 plumb_bob coefficients"):
        undistortion(rh.camera_info(ts, h, shot.k, (90, 160), d=(0.1, 0.0, 0.0)), (90, 160))
    with pytest.raises(InputError, match="non-finite"):
        undistortion(rh.camera_info(ts, h, shot.k, (90, 160), d=(np.nan, 0.0, 0.0, 0.0, 0.0)), (90, 160))
    with pytest.raises(InputError, match="describes a 160x90 image"):
        undistortion(rh.camera_info(ts, h, shot.k, (90, 160), d=rh.D435_PLUMB_BOB), (180, 320))


def test_overlay_rgb8_and_a_coloured_cloud():
    from silica_protocol.ros.overlay import overlay

    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    glass = np.zeros((30, 40), bool)
    glass[10:14, 0:6] = True
    assert np.array_equal(overlay(rgb, glass), rh.tinted(rgb, glass))
    f = m.image_fields(m.Header(1, 2, "cam"), rgb, "rgb8")
    assert (f["encoding"], f["step"], f["height"], f["width"]) == ("rgb8", 120, 30, 40)
    with pytest.raises(InputError, match=r"rgb8 image array must be \[H, W, 3\]"):
        m.image_fields(m.Header(1, 2, "cam"), rgb[..., 0], "rgb8")
    colors = np.array([[255, 0, 0], [1, 2, 3]], np.uint8)
    pc = m.pointcloud_fields(m.Header(1, 2, "cam"), np.ones((2, 3)), colors)
    assert pc["point_step"] == 16 and [x["name"] for x in pc["fields"]] == ["x", "y", "z", "rgb"]
    rows = pc["data"].view("<f4").reshape(2, 4)
    assert np.array_equal(rh.unpack_rgb(rows[:, 3]), colors)
    assert rows[1, 3:].view("<u4")[0] == 0x010203
