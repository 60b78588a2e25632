"""Helpers of the browser tests: headless Debian Chromium with WebGL on software GL (SwiftShader), every
request off this host refused and recorded, and readers of what the demo drew (canvas pixels, the WebGL
frame) next to the colours the page should have drawn from the service's own arrays."""

from __future__ import annotations

import base64
import contextlib
import io
import shutil
from urllib.parse import urlsplit

import numpy as np

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
# WebGL in headless Chromium without a GPU: ANGLE on SwiftShader (the 3D view's test reads its frame)
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
LOCAL_HOSTS = {"127.0.0.1", "localhost"}


@contextlib.contextmanager
def browser_page(url: str, path: str = "/", viewport=(1280, 1000)):
    """A headless Chromium page on ``url + path``. Every request to a host other than this one is aborted and
    fails the test, as does a JavaScript error on the page; ``page.refused`` lists the refused URLs."""
    from playwright.sync_api import sync_playwright

    errors: list[str] = []
    refused: list[str] = []

    def only_local(route):
        if urlsplit(route.request.url).hostname in LOCAL_HOSTS:
            route.continue_()
        else:
            refused.append(route.request.url)
            route.abort()

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            context = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]}, accept_downloads=True)
            context.route("**/*", only_local)
            page = context.new_page()
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.refused = refused
            page.goto(url + path)
            yield page
        finally:
            browser.close()
    assert not refused, f"requests off this host: {refused}"
    assert not errors, errors


def wait_done(page, timeout: float = 90_000) -> None:
    page.wait_for_function("['done', 'error'].includes(document.body.dataset.state)", timeout=timeout)
    assert page.evaluate("document.body.dataset.state") == "done", page.inner_text("#status")


# ----------------------------------------------------------------------------------------------
# what the page drew


def canvas_pixels(page, canvas_id: str, uv: np.ndarray) -> np.ndarray:
    """RGB ``[N, 3]`` of a 2-D canvas at pixels ``uv`` ``[N, 2]`` (column, row)."""
    got = page.evaluate("""([id, uv]) => {
      const c = document.getElementById(id);
      const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
      return uv.map(([u, v]) => { const k = 4 * (v * c.width + u); return [d[k], d[k + 1], d[k + 2]]; });
    }""", [canvas_id, np.asarray(uv).tolist()])
    return np.asarray(got, dtype=np.int32)


def webgl_frame(page, canvas_id: str = "c-3d") -> np.ndarray:
    """The WebGL canvas's current frame as RGB ``[H, W, 3]`` (the page keeps its drawing buffer)."""
    from PIL import Image

    url = page.evaluate(f"document.getElementById({canvas_id!r}).toDataURL('image/png')")
    png = base64.b64decode(url.split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int32)


def turbo_lut() -> np.ndarray:
    """Turbo's polynomial approximation at 256 entries (what app/static/colour.js tabulates), uint8 [256, 3]."""
    t = np.arange(256) / 255.0
    r = 34.61 + t * (1172.33 + t * (-10793.56 + t * (33300.12 + t * (-38394.49 + t * 14825.05))))
    g = 23.31 + t * (557.33 + t * (1225.33 + t * (-3574.96 + t * (1073.77 + t * 707.56))))
    b = 27.2 + t * (3211.1 + t * (-15327.97 + t * (27814 + t * (-22569.18 + t * 6838.66))))
    return np.clip(np.rint(np.stack([r, g, b], 1)), 0, 255).astype(np.int32)


def check_depth_colours(drawn: np.ndarray, values: np.ndarray, lo: float, hi: float, *, near_is_warm: bool = True,
                        what: str = "") -> None:
    """Each drawn pixel is Turbo at its value on [lo, hi] (near = warm), within one entry of the table
    (float32 against float64 rounding at an entry's edge); no value (NaN) is black."""
    lut = turbo_lut()
    values = np.asarray(values, dtype=np.float64)
    invalid = ~np.isfinite(values)
    assert (drawn[invalid] == 0).all(), f"{what}: pixels without a value are not black"
    t = np.clip((values[~invalid] - lo) / max(hi - lo, 1e-9), 0, 1)
    idx = np.rint(255 * ((1 - t) if near_is_warm else t)).astype(int)
    near = np.stack([lut[np.clip(idx + k, 0, 255)] for k in (-1, 0, 1)])  # [3, N, 3]
    ok = (np.abs(near - drawn[~invalid][None]).max(axis=2) <= 1).any(axis=0)
    assert ok.all(), (f"{what}: {int((~ok).sum())} of {ok.size} pixels off the colour scale, e.g. drawn "
                      f"{drawn[~invalid][~ok][:3].tolist()} for {values[~invalid][~ok][:3].tolist()} on [{lo}, {hi}]")


def sample_pixels(rng: np.random.Generator, shape: tuple[int, int], n: int, *masks: np.ndarray) -> np.ndarray:
    """``n`` random pixels ``[N, 2]`` (u, v) of the frame, plus up to ``n // 4`` from each mask given (so a
    small class is checked too)."""
    h, w = shape
    picks = [np.stack([rng.integers(0, w, n), rng.integers(0, h, n)], 1)]
    for m in masks:
        vs, us = np.nonzero(m)
        if us.size:
            k = rng.choice(us.size, size=min(us.size, max(1, n // 4)), replace=False)
            picks.append(np.stack([us[k], vs[k]], 1))
    return np.concatenate(picks)


def hover_pixel(page, canvas_id: str, u: int, v: int) -> dict:
    """Moves the pointer onto pixel (u, v) of a view and returns the readout: pixel and texts by row."""
    loc = page.locator(f"#{canvas_id}")
    loc.scroll_into_view_if_needed()
    box = loc.bounding_box()
    w, h = page.evaluate(f"[document.getElementById({canvas_id!r}).width, document.getElementById({canvas_id!r}).height]")
    page.mouse.move(box["x"] + (u + 0.5) * box["width"] / w, box["y"] + (v + 0.5) * box["height"] / h)
    page.wait_for_function(f"document.getElementById('readout').dataset.u === '{u}' && "
                           f"document.getElementById('readout').dataset.v === '{v}'", timeout=5_000)
    return page.evaluate("""() => { const r = {}; for (const id of ['ro-px', 'ro-sensor', 'ro-aligned', 'ro-fused',
      'ro-class', 'ro-glass', 'ro-map']) { const e = document.getElementById(id);
      r[id.slice(3)] = e.closest('tr') && e.closest('tr').hidden ? null : e.textContent; } return r; }""")


def metres_text(v: float) -> str:
    """What the readout says for a depth: 3 decimals and the unit, or that there is none."""
    return f"{v:.3f} m" if np.isfinite(v) else "no reading"
