"""The web demo in a real headless Chromium (Debian `chromium`, WebGL on SwiftShader) against a real uvicorn
on loopback, with every request off this host refused (browser_helpers.browser_page). Each view is checked
against the service's own arrays, decoded here with silica_protocol.wire from the response the page received:
the depth views' pixels against Turbo at the returned (or sent) depth, the fusion view against the classes
worked out from the sent depth and the returned mask and depth (which must add up to the response's
counts), the hover readout against the depths in metres, the 3D view as a drawn WebGL frame, and the PLY
download against the service's own `points`.

Screenshots: with SILICA_WEB_DEMO_SHOTS=DIR the runs save theirs there (docs/web_demo_*.png came so)."""

from __future__ import annotations

import io
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
from browser_helpers import (
    browser_page,
    canvas_pixels,
    check_depth_colours,
    hover_pixel,
    metres_text,
    sample_pixels,
    wait_done,
    webgl_frame,
)
from service_helpers import make_settings

from app.main import create_app
from app.routes.web import STATIC_DIR
from silica_protocol import wire
from silica_protocol.wire import codecs

EXAMPLES = STATIC_DIR / "examples"
NONE, KEPT, REPLACED, FILLED, DROPPED = range(5)
CLASS_RGB = {REPLACED: (255, 140, 0), FILLED: (30, 144, 255), DROPPED: (230, 0, 126)}
BACKGROUND_3D = (16, 20, 24)  # the 3D view's clear colour, 0x101418


def _outputs(doc: dict) -> dict:
    return {k: wire.decode_output(k, *wire.output_from_json(v)) for k, v in doc["outputs"].items()}


def _sensor_metres(data: bytes, scale: float) -> np.ndarray:
    """The sensor depth as the page reads it: units / scale (float64, then float32), NaN where 0."""
    units = codecs.decode_units_png16(data)
    m = (units.astype(np.float64) / scale).astype(np.float32)
    m[units == 0] = np.nan
    return m


def fusion_classes(sensor: np.ndarray, fused: np.ndarray, mask, mode: str) -> np.ndarray:
    """docs/api.md's fusion rule per pixel: written = the mask's pixels (replace), those without a reading
    (fill), or the sensor's holes (no mask); written with a reading -> replaced / dropped, without -> filled."""
    had = np.isfinite(sensor) & (sensor > 0)
    got = np.isfinite(fused)
    if mask is None:
        written = ~had
    else:
        written = mask & ~had if mode == "fill" else mask.copy()
    cls = np.full(sensor.shape, NONE, np.int8)
    cls[~written & had] = KEPT
    cls[written & had & got] = REPLACED
    cls[written & had & ~got] = DROPPED
    cls[written & ~had & got] = FILLED
    return cls


def _counts(cls: np.ndarray) -> dict:
    return {"kept": int((cls == KEPT).sum()), "replaced": int((cls == REPLACED).sum()),
            "filled": int((cls == FILLED).sum()), "invalidated": int((cls == DROPPED).sum())}


def _scale(page, bar: str) -> tuple[float, float]:
    d = page.evaluate(f"({{...document.getElementById({bar!r}).dataset}})")
    return float(d["lo"]), float(d["hi"])


def check_repair_views(page, doc: dict, sensor: np.ndarray, rng) -> tuple[dict, np.ndarray]:
    """The three repair views and the model's depth view against the arrays; returns (outputs, classes)."""
    out = _outputs(doc)
    fused, mask = out["fused_depth"], out.get("mask")
    h, w = fused.shape
    lo, hi = _scale(page, "cb-fused")
    assert _scale(page, "cb-sensor") == (lo, hi)  # one colour scale for both
    assert 0 <= lo < hi < 20
    cls = fusion_classes(sensor, fused, mask, doc["fusion"]["mode"])
    assert _counts(cls) == {k: doc["fusion"][k] for k in ("kept", "replaced", "filled", "invalidated")}
    uv = sample_pixels(rng, (h, w), 400, *(cls == c for c in (NONE, KEPT, REPLACED, FILLED, DROPPED)),
                       ~np.isfinite(sensor))
    us, vs = uv[:, 0], uv[:, 1]
    check_depth_colours(canvas_pixels(page, "c-sensor", uv), sensor[vs, us], lo, hi, what="sensor view")
    check_depth_colours(canvas_pixels(page, "c-fused", uv), fused[vs, us], lo, hi, what="fused view")
    if doc["alignment"]["ok"]:
        check_depth_colours(canvas_pixels(page, "c-model", uv), out["aligned_depth"][vs, us], lo, hi,
                            what="aligned view")
    drawn = canvas_pixels(page, "c-fusion", uv)
    c = cls[vs, us]
    assert (drawn[c == NONE] == 0).all()
    kept = drawn[c == KEPT]
    assert (kept[:, 0] == kept[:, 1]).all() and (kept[:, 1] == kept[:, 2]).all()  # the photo, in grey
    assert ((kept[:, 0] >= 40) & (kept[:, 0] <= 155)).all()
    for k, rgb in CLASS_RGB.items():
        assert (drawn[c == k] == rgb).all(), (k, drawn[c == k][:3])
    legend = page.evaluate("[...document.querySelectorAll('#legend li')].map(li => [li.dataset.class, "
                           "+li.dataset.count, +li.dataset.drawn])")
    assert {k: (n, d) for k, n, d in legend} == {k: (doc["fusion"][k],) * 2 for k in _counts(cls)}
    assert page.get_attribute("#legend-check", "data-agrees") == "true"
    return out, cls


def check_readout(page, canvas_id: str, u: int, v: int, sensor, out, doc) -> None:
    r = hover_pixel(page, canvas_id, u, v)
    assert r["px"] == f"pixel ({u}, {v})"
    assert r["sensor"] == metres_text(sensor[v, u]), r
    assert r["fused"] == metres_text(out["fused_depth"][v, u]), r
    aligned = metres_text(out["aligned_depth"][v, u]) if doc["alignment"]["ok"] else "none (fit refused)"
    assert r["aligned"] == aligned, r
    if "glass_prob" in out:
        assert r["glass"].startswith(f"{out['glass_prob'][v, u]:.2f}"), r


def _shots_dir() -> Path | None:
    d = os.environ.get("SILICA_WEB_DEMO_SHOTS")
    return Path(d) if d else None


def save_shot(page, selector: str, name: str, hover: tuple[str, int, int] | None = None) -> None:
    """An element's screenshot into SILICA_WEB_DEMO_SHOTS (if set), with the pointer on pixel ``hover``
    ``(view, u, v)`` (its readout and crosshairs shown)."""
    d = _shots_dir()
    if d is None:
        return
    page.eval_on_selector(selector, "e => e.scrollIntoView({block: 'center'})")
    if hover:
        hover_pixel(page, *hover)
    from PIL import Image

    png = page.screenshot(clip=page.locator(selector).bounding_box())
    # 256 colours, dithered: a quarter of the bytes, no difference a reader sees
    im = Image.open(io.BytesIO(png)).convert("RGB").quantize(256, method=Image.Quantize.FASTOCTREE,
                                                             dither=Image.Dither.FLOYDSTEINBERG)
    im.save(d / name, optimize=True)


def _service_points(url: str, image: bytes, depth: bytes, scale: float, intrinsics: str) -> np.ndarray:
    import httpx

    r = httpx.post(url + "/v1/predict", files={"image": ("rgb.png", image, "image/png"), "depth": ("d.png", depth, "image/png")},
                   data={"depth_scale": str(scale), "intrinsics": intrinsics, "outputs": "points",
                         "formats": "points:f32.zst"}, timeout=60)
    assert r.status_code == 200, r.text
    return _outputs(r.json())["points"]


def _read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    blob = path.read_bytes()
    end = blob.index(b"end_header\n") + len(b"end_header\n")
    header = blob[:end].decode("ascii")
    n = int(re.search(r"element vertex (\d+)", header).group(1))
    assert header.startswith("ply\nformat binary_little_endian 1.0\n") and "property uchar red" in header
    rec = np.frombuffer(blob, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")],
                        count=n, offset=end)
    assert end + 15 * n == len(blob)
    return np.stack([rec["x"], rec["y"], rec["z"]], 1), np.stack([rec["r"], rec["g"], rec["b"]], 1)


@pytest.mark.browser
def test_an_example_in_one_click_shows_the_repair_in_2d_and_3d(pipeline, loopback, tmp_path, rng):
    """First visit, no files of one's own: one click on the shipped TUM frame (the embedded model finds
    "glass" there and its fit holds, so pixels are kept, replaced and filled); every view, the readout, the
    3D view, the PLY download and the replace/fill toggle."""
    from PIL import Image

    srv = loopback(create_app(make_settings(), pipeline=pipeline))
    image, depth = (EXAMPLES / "tum_color.png").read_bytes(), (EXAMPLES / "tum_depth_x5000.png").read_bytes()
    sensor = _sensor_metres(depth, 5000)
    photo = np.asarray(Image.open(io.BytesIO(image)).convert("RGB"))
    with browser_page(srv.url, viewport=(1280, 1000)) as page:
        assert not page.is_visible("#repair") and not page.is_visible("#cloud-card")
        with page.expect_response(lambda r: r.url.endswith("/v1/predict")) as answer:
            page.click("button.example[data-example=tum_office]")
        wait_done(page)
        resp = answer.value
        sent = resp.request.post_data_buffer
        for field, value in (("intrinsics", b"525,525,319.5,239.5"), ("depth_scale", b"5000"), ("fusion", b"replace")):
            assert b'name="%s"\r\n\r\n%s\r\n' % (field.encode(), value) in sent, field
        doc = resp.json()
        assert doc["alignment"]["ok"] and doc["fusion"]["mode"] == "replace"
        assert doc["fusion"]["kept"] and doc["fusion"]["replaced"] and doc["fusion"]["filled"]
        assert "TUM RGB-D" in page.inner_text("#example-credit")  # the frame's source, said on the page
        out, cls = check_repair_views(page, doc, sensor, rng)
        fused = out["fused_depth"]

        # hover: the readout under the pointer, on any depth view, for pixels of each kind
        for c in (KEPT, REPLACED, FILLED, NONE):
            vs, us = np.nonzero(cls == c)
            k = int(rng.integers(us.size))
            check_readout(page, "c-fused" if c != NONE else "c-sensor", int(us[k]), int(vs[k]), sensor, out, doc)
        check_readout(page, "c-model", 300, 200, sensor, out, doc)
        assert page.is_visible("#readout") and page.is_visible(".cross")
        vs, us = np.nonzero(cls == REPLACED)
        save_shot(page, "#repair", "web_demo_tum_repair.png", ("c-fused", int(us[us.size // 2]), int(vs[us.size // 2])))
        page.mouse.move(5, 5)
        assert not page.is_visible("#readout")

        # 3D: a drawn WebGL frame of the fused cloud, decimated as promised; the sensor's cloud switchable
        cloud = page.locator("#c-3d")
        cloud.scroll_into_view_if_needed()
        ds = page.evaluate("({...document.getElementById('c-3d').dataset})")
        s = int(ds["stride"])
        assert s == math.ceil(math.sqrt(640 * 480 / 310_000))
        assert int(ds["points"]) == int(np.isfinite(fused[::s, ::s]).sum())
        assert int(ds["sensorPoints"]) == int(np.isfinite(sensor[::s, ::s]).sum())
        frames = {}
        for which in ("fused", "sensor", "both"):
            page.check(f"input[name=cloud][value={which}]")
            frames[which] = webgl_frame(page)
        f = frames["fused"]
        drawn = (np.abs(f - BACKGROUND_3D).max(axis=2) > 8).mean()
        assert drawn > 0.05, drawn  # points, not an empty frame
        assert len(np.unique(f.reshape(-1, 3), axis=0)) > 500  # the photo's colours
        assert np.abs(frames["sensor"] - f).max(axis=2).mean() > 1  # another cloud
        yellow = (frames["both"][..., 0] > 200) & (frames["both"][..., 1] > 170) & (frames["both"][..., 2] < 60)
        assert yellow.mean() > 0.01  # the sensor's cloud beside the fused one
        page.check("input[name=cloud][value=fused]")
        before, n0 = webgl_frame(page), int(cloud.get_attribute("data-frames"))
        box = cloud.bounding_box()
        page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        page.mouse.down()
        page.mouse.move(box["x"] + box["width"] / 2 + 150, box["y"] + box["height"] / 2 + 40, steps=6)
        # while it moves, a quarter of the points (every other drawn row and column), then all of them again
        assert int(cloud.get_attribute("data-drawn")) == int(np.isfinite(fused[::2 * s, ::2 * s]).sum())
        page.mouse.up()
        assert int(cloud.get_attribute("data-drawn")) == int(ds["points"])
        assert int(cloud.get_attribute("data-frames")) > n0  # orbiting re-renders
        assert np.abs(webgl_frame(page) - before).max(axis=2).mean() > 1
        page.click("#view-oblique")
        save_shot(page, "#cloud-card", "web_demo_tum_3d.png")

        # the PLY download: every valid pixel, as the service's own `points` (within the PNG's millimetres)
        with page.expect_download() as dl:
            page.click("#downloads a[download='fused_points.ply']")
        dl.value.save_as(tmp_path / "fused.ply")
        pts, cols = _read_ply(tmp_path / "fused.ply")
        # the service's own PLY reader takes it as it is
        assert np.array_equal(wire.decode_output("points", {"encoding": "ply"}, (tmp_path / "fused.ply").read_bytes()), pts)
        theirs = _service_points(srv.url, image, depth, 5000, "525,525,319.5,239.5")
        assert pts.shape == theirs.shape
        assert np.abs(pts - theirs).max() < 1e-3
        valid = np.isfinite(fused)
        assert np.abs(cols.astype(int) - photo[valid].astype(int)).max() <= 2
        links = set(page.eval_on_selector_all("#downloads a", "as => as.map(a => a.download)"))
        assert {"fused_depth_mm.png", "aligned_depth_mm.png", "sensor_points.ply", "mask.png", "glass_prob.png",
                "disparity.png", "response.json"} <= links

        # the toggle: fill re-runs the request; no reading is replaced any more
        with page.expect_response(lambda r: r.url.endswith("/v1/predict")) as answer:
            page.check("input[name=fusion][value=fill]")
        wait_done(page)
        doc2 = answer.value.json()
        assert b'name="fusion"\r\n\r\nfill\r\n' in answer.value.request.post_data_buffer
        assert doc2["fusion"]["mode"] == "fill" and doc2["fusion"]["replaced"] == 0
        assert doc2["fusion"]["filled"] == doc["fusion"]["filled"]
        check_repair_views(page, doc2, sensor, rng)
        assert "fusion = fill" in page.inner_text("#fused-caption")


@pytest.mark.browser
def test_dropped_files_npy_depth_and_a_pasted_camera_info(pipeline, loopback, data, tmp_path, rng):
    """A ClearGrasp frame as a user brings it: photo and depth (.npy of float metres) dropped together, the
    intrinsics as a pasted `ros2 topic echo` CameraInfo; then a uint16 .npy picked with the file input."""
    srv = loopback(create_app(make_settings(), pipeline=pipeline))
    g = data / "glass_gt"
    jpeg = (g / "cleargrasp_130_rgb.jpg").read_bytes()
    sensor = _sensor_metres((g / "cleargrasp_130_depth_sensor_mm.png").read_bytes(), 1000)
    npy_m = tmp_path / "depth_m.npy"
    np.save(npy_m, sensor)  # float32 metres, NaN = no reading
    npy_mm = tmp_path / "depth_mm.npy"
    np.save(npy_mm, codecs.decode_units_png16((g / "cleargrasp_130_depth_sensor_mm.png").read_bytes()))
    camera_info = "\n".join([
        "header:", "  stamp:", "    sec: 1700000000", "    nanosec: 0", "  frame_id: camera_color_optical_frame",
        "height: 720", "width: 1280", "distortion_model: plumb_bob", "d:", *["- 0.0"] * 5,
        "k:", *[f"- {v}" for v in (921.0, 0.0, 642.0, 0.0, 921.0, 359.0, 0.0, 0.0, 1.0)],
        "r:", *[f"- {v}" for v in (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)],
        "p:", *[f"- {v}" for v in (921.0, 0.0, 642.0, 0.0, 0.0, 921.0, 359.0, 0.0, 0.0, 0.0, 1.0, 0.0)],
        "binning_x: 0", "binning_y: 0", "roi:", "  x_offset: 0", "  y_offset: 0", "  height: 0", "  width: 0",
        "  do_rectify: false", "---"])
    with browser_page(srv.url) as page:
        drop_files(page, "#drop", [("cleargrasp_130_rgb.jpg", "image/jpeg", jpeg), ("depth_m.npy", "", npy_m.read_bytes())])
        page.wait_for_function("document.getElementById('depth-name').textContent.includes('depth_m.npy') && "
                               "document.getElementById('image-name').textContent.includes('cleargrasp_130_rgb.jpg')")
        page.fill("#intrinsics", camera_info)
        page.wait_for_function("document.getElementById('intrinsics-parsed').textContent === "
                               "'fx 921.0, fy 921.0, cx 642.0, cy 359.0 (from CameraInfo k)'", timeout=5_000)
        with page.expect_response(lambda r: r.url.endswith("/v1/predict")) as answer:
            page.click("#run")
        wait_done(page)
        assert b'name="intrinsics"\r\n\r\n921,921,642,359\r\n' in answer.value.request.post_data_buffer
        doc = answer.value.json()
        out, cls = check_repair_views(page, doc, sensor, rng)
        if not doc["alignment"]["ok"]:  # the embedded model's fit is refused here: the page says what that did
            assert (cls == DROPPED).sum() == doc["fusion"]["invalidated"] > 0
            assert "refused" in page.inner_text("#model-caption")
        vs, us = np.nonzero(np.isfinite(sensor))
        check_readout(page, "c-sensor", int(us[7]), int(vs[7]), sensor, out, doc)
        vs, us = np.nonzero(cls == (DROPPED if (cls == DROPPED).any() else KEPT))
        k = int(np.argsort(us)[us.size // 2])  # a pixel in the middle of what fusion dropped (for the screenshot)
        check_readout(page, "c-fused", int(us[k]), int(vs[k]), sensor, out, doc)
        save_shot(page, "#repair", "web_demo_cleargrasp_repair.png", ("c-fused", int(us[k]), int(vs[k])))
        save_shot(page, "#model-views", "web_demo_cleargrasp_model.png")
        assert page.get_attribute("#c-3d", "data-state") == "drawn"

        # the same depth as a uint16 .npy of millimetres, picked with the file input: the same repair
        page.set_input_files("#depth", str(npy_mm))
        with page.expect_response(lambda r: r.url.endswith("/v1/predict")) as answer:
            page.click("#run")
        wait_done(page)
        assert answer.value.json()["fusion"] == doc["fusion"]
        check_repair_views(page, answer.value.json(), sensor, rng)


def drop_files(page, selector: str, files: list[tuple[str, str, bytes]]) -> None:
    """Drops files on an element as a drag and drop from the desktop does (a DataTransfer with Files)."""
    import base64

    handle = page.evaluate_handle("""(files) => {
      const dt = new DataTransfer();
      for (const [name, type, b64] of files) {
        const bin = atob(b64), bytes = new Uint8Array(bin.length);
        for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
        dt.items.add(new File([bytes], name, { type }));
      }
      return dt;
    }""", [[n, t, base64.b64encode(b).decode()] for n, t, b in files])
    page.dispatch_event(selector, "drop", {"dataTransfer": handle})


@pytest.mark.browser
def test_intrinsics_from_what_people_paste_or_drop_and_the_npy_files_the_service_reads(small_pipeline, loopback,
                                                                                       data):
    """fx,fy,cx,cy, a rosbridge JSON CameraInfo, camera_calibration's YAML for a smaller size (scaled), the
    ClearGrasp camera file dropped as a file (flat fx/fy/cx/cy); another aspect ratio or a zero matrix is
    refused with a message, and Run says so instead of sending. The page's .npy reader gives numpy's values
    for the dtypes, byte orders, layouts and shapes the service takes."""
    import base64

    srv = loopback(create_app(make_settings(), pipeline=small_pipeline))
    with browser_page(srv.url) as page:
        a = np.arange(12, dtype=np.float64).reshape(3, 4) * 0.25 + 0.5
        for arr in (a.astype(">f8"), np.asfortranarray(a), a.astype(np.float16), a.astype(np.float32),
                    (a * 1000).astype(np.uint16), (a * 1000).astype(">u2"), (a * 10).astype(np.int16),
                    (a * 10).astype(np.uint8)[..., None], (a * 1000).astype(np.uint32)):
            buf = io.BytesIO()
            np.save(buf, arr)
            got = page.evaluate("""async (b64) => { const { decodeNpy } = await import('/static/decode.js');
              const bin = atob(b64), bytes = new Uint8Array(bin.length);
              for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
              const d = decodeNpy(bytes); return [d.width, d.height, Array.from(d.data)]; }""",
                                base64.b64encode(buf.getvalue()).decode())
            assert got[:2] == [4, 3], (arr.dtype, got[:2])
            assert np.array_equal(np.asarray(got[2]).reshape(3, 4), arr.reshape(3, 4).astype(np.float64)), arr.dtype
        page.set_input_files("#image", str(data / "glass_gt" / "cleargrasp_080_rgb.jpg"))  # 1280x720
        cases = {
            "921 921 642 359": "fx 921.0, fy 921.0, cx 642.0, cy 359.0 (from fx,fy,cx,cy)",
            '{"header": {"frame_id": "cam"}, "height": 720, "width": 1280, "K": [921, 0, 642, 0, 921, 359, 0, 0, 1]}':
                "fx 921.0, fy 921.0, cx 642.0, cy 359.0 (from CameraInfo k)",
            "image_width: 640\nimage_height: 360\ncamera_name: d435\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
            "  data: [460.5, 0, 321, 0, 460.5, 179.5, 0, 0, 1]\n":
                "fx 921.0, fy 921.0, cx 642.0, cy 359.0 (from CameraInfo k; scaled from 640x360 to the photo's 1280x720)",
        }
        for text, shown in cases.items():
            page.fill("#intrinsics", text)
            page.wait_for_function(f"document.getElementById('intrinsics-parsed').textContent === {shown!r}",
                                   timeout=5_000)
        for text, says in (("width: 640\nheight: 480\nk: [500, 0, 320, 0, 500, 240, 0, 0, 1]", "another aspect ratio"),
                           ("k: [0, 0, 0, 0, 0, 0, 0, 0, 0]", "not calibrated"), ("921,921", "no camera matrix")):
            page.fill("#intrinsics", text)
            page.wait_for_function(f"document.getElementById('intrinsics-parsed').textContent.includes({says!r})",
                                   timeout=5_000)
            assert "error" in page.get_attribute("#intrinsics-parsed", "class")
        page.click("#run")
        page.wait_for_function("document.body.dataset.state === 'error'", timeout=30_000)
        assert "no camera matrix" in page.inner_text("#status")
        yaml_file = data / "glass_gt" / "cleargrasp_d435_camera_intrinsics.yaml"
        drop_files(page, "#drop", [(yaml_file.name, "", yaml_file.read_bytes())])
        page.wait_for_function("document.getElementById('intrinsics-parsed').textContent === "
                               "'fx 921.0, fy 921.0, cx 642.0, cy 359.0 (from fx, fy, cx, cy)'", timeout=5_000)


@pytest.mark.browser
def test_web_demo_with_a_depth_only_checkpoint(loopback, data, tmp_path, rng):
    """A Marigold-layout checkpoint: the page asks only for what the model has, says it has no mask, and
    draws fusion's holes-only rule (mode fill) from the returned depth."""
    from silica_core.model.factory import build_marigold_checkpoint
    from silica_core.model.pipeline import SilicaPipeline

    pipe = SilicaPipeline.from_pretrained(build_marigold_checkpoint(tmp_path / "m", prediction_type="depth"), device="cpu",
                                          processing_resolution=64)
    srv = loopback(create_app(make_settings(), pipeline=pipe))
    depth = (data / "glass_gt" / "cleargrasp_130_depth_sensor_mm.png").read_bytes()
    with browser_page(srv.url) as page:
        page.wait_for_function("document.getElementById('model').textContent.includes('depth only')")
        assert page.is_disabled("input[name=fusion][value=replace]")
        page.set_input_files("#image", str(data / "glass_gt" / "cleargrasp_130_rgb.jpg"))
        page.set_input_files("#depth", str(data / "glass_gt" / "cleargrasp_130_depth_sensor_mm.png"))
        with page.expect_response(lambda r: r.url.endswith("/v1/predict")) as answer:
            page.click("#run")
        wait_done(page)
        doc = answer.value.json()
        assert set(doc["outputs"]) == {"depth_map", "aligned_depth", "fused_depth"} and doc["fusion"]["mode"] == "fill"
        assert "no glass head" in page.inner_text("#facts")
        check_repair_views(page, doc, _sensor_metres(depth, 1000), rng)
        links = set(page.eval_on_selector_all("#downloads a", "as => as.map(a => a.download)"))
        assert {"depth_map.png", "fused_depth_mm.png"} <= links and "mask.png" not in links
        assert not page.is_visible("#cloud-card") and "intrinsics" in page.inner_text("#cloud-missing")


@pytest.mark.browser
def test_first_load_shows_no_empty_results_a_photo_alone_and_an_error_clears_the_last_run(small_pipeline, loopback,
                                                                                           data, tmp_path):
    srv = loopback(create_app(make_settings(), pipeline=small_pipeline))
    not_an_image = tmp_path / "notes.jpg"
    not_an_image.write_bytes(b"this is not a JPEG at all")
    with browser_page(srv.url) as page:
        page.wait_for_selector("button.example[data-example=cleargrasp_130]")  # the shipped examples, offered
        # first load: no empty black canvases, no empty cards
        for sel in ("#repair", "#model-views", "#details", "#cloud-card", "#readout"):
            assert not page.is_visible(sel), sel
        page.set_input_files("#image", str(data / "glass_gt" / "cleargrasp_080_rgb.jpg"))
        with page.expect_response(lambda r: r.url.endswith("/v1/predict")) as answer:
            page.click("#run")
        wait_done(page)
        out = _outputs(answer.value.json())
        # a photo alone: the model's views, no repair, no 3D, the readout gives what there is
        assert page.is_visible("#model-views") and not page.is_visible("#repair") and not page.is_visible("#cloud-card")
        assert "sensor's depth" in page.inner_text("#cloud-missing")
        r = hover_pixel(page, "c-model", 100, 50)
        assert r["sensor"] is None and r["fused"] is None
        assert r["map"] == f"{out['disparity'][50, 100]:.3f}" and r["glass"].startswith(f"{out['glass_prob'][50, 100]:.2f}")
        assert page.eval_on_selector_all("#downloads a", "as => as.length") > 0
        # then a failing run: the error is shown, and the previous run's pictures and figures are gone
        page.set_input_files("#image", str(not_an_image))
        page.click("#run")
        page.wait_for_function("document.body.dataset.state === 'error'", timeout=60_000)
        assert "415" in page.inner_text("#status") or "unsupported" in page.inner_text("#status")
        assert not page.is_visible("#model-views") and not page.is_visible("#details")
        assert page.eval_on_selector_all("#downloads a", "as => as.length") == 0


def test_docs_page_references_only_assets_the_service_serves(small_pipeline):
    """/docs (Swagger UI) loads its JS, CSS and icon from this service, never a CDN: every src/href in the
    page is local and answered 200 with the right type."""
    from fastapi.testclient import TestClient

    with TestClient(create_app(make_settings(), pipeline=small_pipeline)) as c:
        html = c.get("/docs").text
        urls = re.findall(r'(?:src|href)="([^"]+)"', html) + re.findall(r"url: '([^']+)'", html)
        assert urls and all(u.startswith("/") and not u.startswith("//") for u in urls), urls
        assert "http://" not in html and "https://" not in html, html
        kinds = {}
        for u in urls:
            r = c.get(u)
            assert r.status_code == 200 and r.content, u
            kinds[u.rsplit(".", 1)[-1]] = r.headers["content-type"]
        assert "javascript" in kinds["js"] and "css" in kinds["css"] and "json" in kinds["json"], kinds


@pytest.mark.browser
def test_docs_render_the_operations_without_internet(small_pipeline, loopback):
    """Swagger UI at /docs in headless Chromium with every request off this host refused: it renders the
    operations list (it used to be a blank page without internet: its files came from a CDN)."""
    srv = loopback(create_app(make_settings(), pipeline=small_pipeline))
    with browser_page(srv.url, "/docs") as page:
        page.wait_for_selector(".opblock-summary-path", timeout=30_000)
        paths = page.eval_on_selector_all(".opblock-summary-path", "es => es.map(e => e.textContent.trim())")
    assert {"/v1/predict", "/v1/info", "/healthz", "/readyz"} <= {p.replace("\u200b", "") for p in paths}, paths
