"""The web demo in a real headless Chromium (Debian `chromium`, installed by scripts/install-system-deps.sh)
against a real uvicorn on loopback: upload a real photo and its depth, wait, check the pictures rendered."""

from __future__ import annotations

import contextlib
import shutil

import pytest
from service_helpers import make_settings

from app.main import create_app

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]

# mean and spread of a canvas's pixels, to tell a drawn picture from a blank one
_CANVAS_STATS = """(id) => {
  const c = document.getElementById(id);
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let n = 0, s = 0, s2 = 0;
  for (let i = 0; i < d.length; i += 4 * 7) { const v = d[i] + d[i + 1] + d[i + 2]; n++; s += v; s2 += v * v; }
  const mean = s / n;
  return {w: c.width, h: c.height, mean, std: Math.sqrt(Math.max(0, s2 / n - mean * mean))};
}"""


@contextlib.contextmanager
def demo_page(url: str):
    """A headless Chromium page on the demo; fails the test if the page raised a JavaScript error."""
    from playwright.sync_api import sync_playwright

    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 1100})
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url + "/")
            yield page
        finally:
            browser.close()
    assert not errors, errors


@pytest.mark.browser
def test_web_demo_renders_a_real_photo(pipeline, loopback, data, tmp_path):
    srv = loopback(create_app(make_settings(), pipeline=pipeline))  # the shipped 256 px setting: a real picture
    photo = data / "glass_gt" / "cleargrasp_130_rgb.jpg"
    depth = data / "glass_gt" / "cleargrasp_130_depth_sensor_mm.png"
    with demo_page(srv.url) as page:
        name = pipeline.info()["name"]
        page.wait_for_function(f"document.getElementById('model').textContent.includes({name!r})")
        assert page.is_visible("#model-warning")  # the toy default is said so on the page
        page.set_input_files("#image", str(photo))
        page.set_input_files("#depth", str(depth))
        page.fill("#intrinsics", "921,921,642,359")
        page.click("#run")
        page.wait_for_function("['done', 'error'].includes(document.body.dataset.state)", timeout=60_000)
        status = page.inner_text("#status")
        assert page.evaluate("document.body.dataset.state") == "done", status
        stats = {cid: page.evaluate(_CANVAS_STATS, cid) for cid in ("c-input", "c-overlay", "c-disparity", "c-depth")}
        for cid, st in stats.items():
            assert (st["w"], st["h"]) == (1280, 720), (cid, st)
            assert st["std"] > 10, (cid, st)  # a picture, not a blank canvas
        facts = page.inner_text("#facts")
        assert "sensor kept" in facts and "sensor dropped" in facts  # what fusion did to the pixels, shown
        glass_pct = float(facts.split("glass")[1].split("%")[0])
        assert glass_pct > 1.0  # this frame gets glass from the shipped model, so the overlay must differ
        assert abs(stats["c-overlay"]["mean"] - stats["c-input"]["mean"]) > 0.5  # the mask is drawn over it
        timings = page.inner_text("#timings")
        for key in ("queue", "compute", "encode"):
            assert key in timings
        links = page.eval_on_selector_all("#downloads a", "as => as.map(a => a.download)")
        assert {"mask.png", "fused_depth_mm.png", "disparity.png", "response.json"} <= set(links)
        with page.expect_download() as dl:
            page.click("#downloads a[download='fused_depth_mm.png']")
        saved = tmp_path / "fused_depth_mm.png"
        dl.value.save_as(saved)
        from silica_protocol.wire.codecs import decode_depth_png16

        assert decode_depth_png16(saved.read_bytes()).shape == (720, 1280)
        shot = tmp_path / "web_demo.png"
        page.screenshot(path=str(shot), full_page=True)
        assert shot.stat().st_size > 20_000


@pytest.mark.browser
def test_web_demo_with_a_depth_only_checkpoint(loopback, data, tmp_path):
    """A Marigold-layout checkpoint: the page asks only for what the model has and says it has no mask."""
    from silica_core.model.factory import build_marigold_checkpoint
    from silica_core.model.pipeline import SilicaPipeline

    pipe = SilicaPipeline.from_pretrained(build_marigold_checkpoint(tmp_path / "m", prediction_type="depth"), device="cpu",
                                          processing_resolution=64)
    srv = loopback(create_app(make_settings(), pipeline=pipe))
    with demo_page(srv.url) as page:
        page.wait_for_function("document.getElementById('model').textContent.includes('depth only')")
        page.set_input_files("#image", str(data / "glass_gt" / "cleargrasp_130_rgb.jpg"))
        page.set_input_files("#depth", str(data / "glass_gt" / "cleargrasp_130_depth_sensor_mm.png"))
        page.click("#run")
        page.wait_for_function("['done', 'error'].includes(document.body.dataset.state)", timeout=60_000)
        assert page.evaluate("document.body.dataset.state") == "done", page.inner_text("#status")
        assert "no glass head" in page.inner_text("#facts")
        for cid in ("c-disparity", "c-depth"):
            st = page.evaluate(_CANVAS_STATS, cid)
            assert (st["w"], st["h"]) == (1280, 720) and st["std"] > 10, (cid, st)
        links = set(page.eval_on_selector_all("#downloads a", "as => as.map(a => a.download)"))
        assert {"depth_map.png", "fused_depth_mm.png"} <= links and "mask.png" not in links


@pytest.mark.browser
def test_web_demo_first_load_shows_no_empty_results_and_an_error_clears_the_last_run(small_pipeline, loopback,
                                                                                     data, tmp_path):
    srv = loopback(create_app(make_settings(), pipeline=small_pipeline))
    not_an_image = tmp_path / "notes.jpg"
    not_an_image.write_bytes(b"this is not a JPEG at all")
    with demo_page(srv.url) as page:
        # first load: no empty black canvases, no empty cards (the grid rules used to override `hidden`)
        for sel in ("#results", "#details", "#c-overlay", "#c-disparity"):
            assert not page.is_visible(sel), sel
        page.set_input_files("#image", str(data / "glass_gt" / "cleargrasp_080_rgb.jpg"))
        page.click("#run")
        page.wait_for_function("['done', 'error'].includes(document.body.dataset.state)", timeout=60_000)
        assert page.evaluate("document.body.dataset.state") == "done", page.inner_text("#status")
        assert page.is_visible("#results") and page.is_visible("#details")
        assert page.eval_on_selector_all("#downloads a", "as => as.length") > 0
        # then a failing run: the error is shown, and the previous run's pictures and figures are gone
        page.set_input_files("#image", str(not_an_image))
        page.click("#run")
        page.wait_for_function("document.body.dataset.state === 'error'", timeout=60_000)
        assert "415" in page.inner_text("#status") or "unsupported" in page.inner_text("#status")
        assert not page.is_visible("#results") and not page.is_visible("#details")
        assert page.eval_on_selector_all("#downloads a", "as => as.length") == 0


def test_docs_page_references_only_assets_the_service_serves(small_pipeline):
    """/docs (Swagger UI) loads its JS, CSS and icon from this service, never a CDN: every src/href in the
    page is local and answered 200 with the right type."""
    import re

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
    from urllib.parse import urlsplit

    from playwright.sync_api import sync_playwright

    srv = loopback(create_app(make_settings(), pipeline=small_pipeline))
    refused: list[str] = []
    errors: list[str] = []

    def only_local(route):
        if urlsplit(route.request.url).hostname == "127.0.0.1":
            route.continue_()
        else:
            refused.append(route.request.url)
            route.abort()

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            context = browser.new_context()
            context.route("**/*", only_local)
            page = context.new_page()
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(srv.url + "/docs")
            page.wait_for_selector(".opblock-summary-path", timeout=30_000)
            paths = page.eval_on_selector_all(".opblock-summary-path", "es => es.map(e => e.textContent.trim())")
        finally:
            browser.close()
    assert {"/v1/predict", "/v1/info", "/healthz", "/readyz"} <= {p.replace("\u200b", "") for p in paths}, paths
    assert not refused, refused
    assert not errors, errors
