"""End-to-end depth values, computed independently of silica_protocol.maths: a glass scene with sensor depth
the default model finds glass in, and plain-numpy expectations of what the service must answer for it
(the alignment by ``np.linalg.lstsq``, the aligned and fused depth, the point cloud and the fusion
counts), from the model's own maps as the service returned them and the inputs that were sent.

Shared by the HTTP, WebSocket and SDK tests (tests/app/, tests/clients/)."""

from __future__ import annotations

import functools

import numpy as np

#: fx, fy, cx, cy for the 120x160 scene: fx != fy and cx != cy on a non-square image, so a swapped
#: pair of them cannot go unnoticed
K = (151.0, 163.0, 83.5, 57.25)


@functools.lru_cache(maxsize=None)
def glass_scene() -> tuple[np.ndarray, np.ndarray]:
    """``(rgb uint8 [120, 160, 3], sensor depth float32 metres [120, 160], NaN = no reading)``: synthetic
    test scene 7, where the embedded default model (at 64 px) marks about a fifth of the frame as glass
    and the fit to the sensor is well posed. Pixels of the rgb image are returned read-only."""
    from silica_core.training.synth import render, split_seed

    s = render(split_seed("test", 7), height=120, width=160, glass=True)
    rgb, sensor = np.ascontiguousarray(s.rgb), np.asarray(s.sensor_depth, np.float32).copy()
    sensor[~np.isfinite(sensor) | (sensor <= 0)] = np.nan
    rgb.setflags(write=False)
    sensor.setflags(write=False)
    return rgb, sensor


def npy_bytes(depth: np.ndarray) -> bytes:
    """Float32 metres as plain ``.npy`` bytes (what the service reads bit for bit)."""
    import io

    buf = io.BytesIO()
    np.save(buf, np.asarray(depth, np.float32))
    return buf.getvalue()


def expected(depth_map: np.ndarray, mask: np.ndarray, sensor: np.ndarray, k=K, *, mode: str = "replace",
             stride: int = 1, min_points: int = 100) -> dict:
    """What the service must answer, from the model's map and mask it returned and the sensor depth sent.

    The fit is ``argmin || s * d + t - 1 / D ||`` over the background pixels with a reading (numpy's least
    squares); aligned depth is ``1 / (s * d + t)`` where that is positive; fusion keeps the sensor outside
    the mask and, inside it, puts aligned depth in place of the readings (``replace``) or only where there
    is none (``fill``); the points back-project the fused depth through ``k`` row by row."""
    d = np.asarray(depth_map, np.float64)
    mask = np.asarray(mask, bool)
    raw = np.asarray(sensor, np.float64)
    has = np.isfinite(raw) & (raw > 0)
    use = has & ~mask & np.isfinite(d)
    n = int(use.sum())
    out = {"points_used": n}
    if n >= min_points:
        a = np.stack([d[use], np.ones(n)], axis=1)
        (s, t), *_ = np.linalg.lstsq(a, 1.0 / raw[use], rcond=None)
        resid = float(np.sqrt(np.mean((a @ [s, t] - 1.0 / raw[use]) ** 2)))
    else:
        s = t = resid = float("nan")
    ok = bool(np.isfinite(s) and s > 0)
    out.update(scale=float(s), shift=float(t), residual_rms=resid, ok=ok)
    with np.errstate(divide="ignore", invalid="ignore"):
        fitted = s * d + t
        aligned = np.where(ok & (fitted > 0), 1.0 / fitted, np.nan)
    write = mask & ~has if mode == "fill" else mask
    fused = np.where(has, raw, np.nan)
    fused[write] = aligned[write]
    good = np.isfinite(aligned)
    out["aligned_depth"], out["fused_depth"] = aligned, fused
    out["counts"] = {"kept": int((has & ~write).sum()), "replaced": int((has & write & good).sum()),
                     "filled": int((~has & write & good).sum()), "invalidated": int((has & write & ~good).sum())}
    fx, fy, cx, cy = k
    rows, cols = np.mgrid[0:fused.shape[0]:stride, 0:fused.shape[1]:stride]
    z = fused[::stride, ::stride]
    keep = np.isfinite(z) & (z > 0)
    z = z[keep]
    out["points"] = np.stack([(cols[keep] - cx) * z / fx, (rows[keep] - cy) * z / fy, z], axis=1)
    return out


def check(got_alignment: dict, got_fusion: dict | None, arrays: dict, sensor: np.ndarray, k=K, *,
          mode: str = "replace", stride: int = 1, depth_tol: float = 1e-4) -> dict:
    """Assert the service's alignment document, fusion counts and metric arrays (those present in
    ``arrays``; ``depth_map`` and ``mask`` are required) against :func:`expected`; returns it.

    ``depth_tol``: relative tolerance of the depth values (float32 on the wire: 1e-4; the millimetre PNG:
    pass 5e-4 / depth and compare in mm yourself)."""
    e = expected(arrays["depth_map"], arrays["mask"], sensor, k, mode=mode, stride=stride)
    assert 0.02 < np.mean(arrays["mask"]) < 0.9, "the scene must show glass and background (pick another scene?)"
    assert e["ok"] and e["counts"]["replaced" if mode == "replace" else "filled"] > 0, \
        "the scene must give a usable fit and readings replaced (or holes filled) inside the glass"
    assert got_alignment["ok"] is True and got_alignment["reason"] is None and got_alignment["space"] == "disparity"
    assert got_alignment["points_used"] == e["points_used"]
    np.testing.assert_allclose([got_alignment["scale"], got_alignment["shift"], got_alignment["residual_rms"]],
                               [e["scale"], e["shift"], e["residual_rms"]], rtol=1e-6)
    if got_fusion is not None:
        assert got_fusion == {"mode": mode, **e["counts"]}
    for name in ("aligned_depth", "fused_depth"):
        if name in arrays:
            got = arrays[name]
            assert got.dtype == np.float32 and got.shape == sensor.shape
            np.testing.assert_array_equal(np.isfinite(got), np.isfinite(e[name]), err_msg=name)
            np.testing.assert_allclose(got[np.isfinite(got)], e[name][np.isfinite(e[name])], rtol=depth_tol,
                                       err_msg=name)
    if "points" in arrays:
        pts = arrays["points"]
        assert pts.dtype == np.float32 and pts.shape == e["points"].shape
        np.testing.assert_allclose(pts, e["points"], rtol=depth_tol, atol=1e-6)
    return e
