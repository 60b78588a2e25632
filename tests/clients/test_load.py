"""silica-load against the real app on loopback: open loop, closed loop, WebSocket, sweep, outputs."""

from __future__ import annotations

import asyncio

import numpy as np
import orjson
import pytest

from silica_client.load import LoadConfig, Sample, _meets, find_images, main, percentiles, run_once, summarise


def _read(path):
    return orjson.loads(path.read_bytes())


def test_open_loop_http_report_and_plot(served, data_dir, tmp_path, capsys):
    out = tmp_path / "run.json"
    rc = main([served.url, "--images", str(data_dir / "nyu" / "nyu_bookstore_160x120_rgb.jpg"),
               str(data_dir / "rgbd" / "tum_color.png"), "--rate", "8", "--duration", "2", "--outputs", "mask",
               "--out", str(out), "--no-progress"])
    assert rc == 0
    rep = _read(out)
    c = rep["status_counts"]
    assert set(c) >= {"200", "503", "504", "other"} and sum(c.values()) == rep["completed"] == rep["issued"]
    # the report is its samples, summarised: counts, rates and percentiles recomputed from them
    samples = rep["samples"]
    assert len(samples) == rep["issued"] and c["200"] == sum(1 for s in samples if s[2] == "200") > 0
    assert rep["offered_rate"] == pytest.approx(rep["issued"] / 2.0) and rep["window_s"] == 2.0
    sends = [s[0] for s in samples]
    assert all(0 <= t < 2.0 + 0.5 for t in sends)  # the Poisson schedule lies in the window
    assert 4 <= rep["issued"] <= 40  # Poisson at 8/s for 2 s: 16 expected, outside this once in 10^5 runs
    ok_lat = np.array([s[1] for s in samples if s[2] == "200"])
    lat = rep["latency_ms"]
    for q in (50, 90, 95, 99):
        assert lat[f"p{q}"] == pytest.approx(np.percentile(ok_lat, q), abs=0.01)
    assert lat["max"] == pytest.approx(ok_lat.max(), abs=0.01)
    in_window = sum(1 for t, ms, st in samples if st == "200" and t + ms / 1000.0 <= 2.0)
    assert rep["achieved_rate"] == pytest.approx(in_window / 2.0, abs=1 / 2.0)  # sends / latencies are rounded
    srv = rep["server"]
    assert 0 < srv["compute_ms"]["p50"] <= srv["server_total_ms"]["p50"] and srv["queue_ms"]["p50"] >= 0
    assert out.with_suffix(".png").stat().st_size > 10_000
    assert "achieved" in capsys.readouterr().out


def test_closed_loop_keeps_n_in_flight(served, data_dir):
    cfg = LoadConfig(url=served.url, images=[data_dir / "nyu" / "nyu_bookstore_160x120_rgb.jpg"], mode="closed",
                     concurrency=2, duration=1.5, outputs="mask", progress=False)
    rep = asyncio.run(run_once(cfg))
    assert rep["status_counts"]["200"] == rep["completed"] >= 2
    assert rep["achieved_rate"] > 0
    # two clients back to back: a client sends its next request when its previous answer is in, so at any
    # send time at most two requests are out
    spans = [(t, t + ms / 1000.0) for t, ms, _ in rep["samples"]]
    for t, _ in spans:  # (5 ms of slack: the report rounds send times and latencies)
        assert sum(1 for a, b in spans if a <= t < b - 0.005) <= 2, spans


def test_websocket_open_loop(served, data_dir, tmp_path):
    out = tmp_path / "ws.json"
    main([served.url, "--images", str(data_dir / "rgbd" / "tum_color.png"), "--transport", "ws", "--rate", "20",
          "--streams", "2", "--duration", "1.5", "--outputs", "mask", "--out", str(out), "--no-progress"])
    rep = _read(out)
    c = rep["status_counts"]
    assert c.get("result", 0) > 0
    # every frame offered is accounted for: a result, or superseded / expired / dropped
    assert sum(c.values()) == rep["issued"]


def test_sweep_finds_a_rate_under_the_bound(served, data_dir, tmp_path):
    out = tmp_path / "sweep.json"
    main([served.url, "--images", str(data_dir / "nyu" / "nyu_bookstore_160x120_rgb.jpg"), "--sweep", "--rate", "2",
          "--rate-max", "8", "--step-duration", "1", "--bisect", "1", "--p99-max", "60000", "--outputs", "mask",
          "--out", str(out), "--no-progress"])
    rep = _read(out)
    assert rep["sweep"] and rep["p99_bound_ms"] == 60000
    # doubling from 2 up to the 8 allowed; one bisection step (6) only if a step fell short
    nominal = sorted(s["config"]["rate"] for s in rep["steps"])
    assert nominal in ([2.0, 4.0, 8.0], [2.0, 4.0, 6.0, 8.0]), nominal
    for s in rep["steps"]:  # each step judged by the rule, on its own numbers
        assert s["meets_bound"] == _meets(s, 60000, rep["max_error"]), s
    met = [s for s in rep["steps"] if s["meets_bound"]]
    assert met and rep["max_rate_under_bound"] == max(s["offered_rate"] for s in met)
    assert rep["max_rate_under_bound"] >= 1.5  # realised, about 2 at least: the toy model serves ~10/s
    assert out.with_suffix(".png").stat().st_size > 10_000


def test_a_bound_no_step_meets_stops_the_sweep_at_its_first_step(served, data_dir, tmp_path, capsys):
    out = tmp_path / "sweep.json"
    main([served.url, "--images", str(data_dir / "nyu" / "nyu_bookstore_160x120_rgb.jpg"), "--sweep", "--rate", "2",
          "--rate-max", "8", "--step-duration", "1", "--bisect", "2", "--p99-max", "0.001", "--outputs", "mask",
          "--out", str(out), "--no-progress"])
    rep = _read(out)
    (step,) = rep["steps"]  # over the bound at once: no doubling, nothing to bisect between
    assert step["meets_bound"] is False and step["latency_ms"]["p99"] > 0.001
    assert rep["max_rate_under_bound"] is None and rep["max_nominal_rate_under_bound"] is None
    assert rep["first_rate_over_bound"] == step["offered_rate"]
    assert "none of the steps" in capsys.readouterr().out


def test_summary_statistics_and_bound_logic():
    cfg = LoadConfig(url="http://x", images=[], duration=10.0)
    samples = [Sample(i * 0.1, float(i + 1), "200", 1.0, 2.0, 3.0) for i in range(100)]
    samples += [Sample(0.0, 1.0, "503"), Sample(0.0, 9.0, "504"), Sample(0.0, 1.0, "422"),
                Sample(0.0, 1.0, "error:ConnectError")]
    rep = summarise(cfg, samples, issued=104, client_dropped=0, elapsed=10.0)
    assert rep["status_counts"] == {"200": 100, "503": 1, "504": 1, "other": 2}
    assert rep["other_statuses"] == {"422": 1, "error:ConnectError": 1}
    assert rep["offered_rate"] == pytest.approx(10.4)
    # sample i is sent at 0.1 i s and takes (i + 1) ms: all 100 complete inside the 10 s window
    assert rep["achieved_rate"] == pytest.approx(10.0) and rep["ok_per_s_incl_drain"] == pytest.approx(10.0)
    late = summarise(cfg, [Sample(9.99, 500.0, "200")], issued=1, client_dropped=0, elapsed=10.5)
    assert late["achieved_rate"] == 0.0 and late["ok_per_s_incl_drain"] == pytest.approx(1 / 10.5)
    assert rep["latency_ms"]["p50"] == pytest.approx(np.percentile(np.arange(1, 101), 50))
    assert rep["latency_ms"]["max"] == 100.0
    assert _meets(rep, 100.0, 0.05) and not _meets(rep, 50.0, 0.05) and not _meets(rep, 100.0, 0.01)
    assert percentiles([])["p99"] is None


def test_find_images_skips_depth_and_masks(data_dir):
    found = find_images([str(data_dir / "glass_gt")])
    assert [p.name for p in found] == ["cleargrasp_080_rgb.jpg", "cleargrasp_130_rgb.jpg"]
    with pytest.raises(SystemExit):
        find_images([str(data_dir / "nope")])


def test_a_step_that_falls_behind_its_offered_rate_is_not_sustained():
    """The sweep used to call a step sustained at 5.0/s while it achieved 3.9/s (its queue was growing)."""
    step = {"latency_ms": {"p99": 1500.0}, "completed": 40, "client_dropped": 0, "status_counts": {"200": 40},
            "offered_rate": 5.0, "achieved_rate": 3.9, "window_s": 8.0}
    assert not _meets(step, 2000.0, 0.01)
    assert _meets({**step, "achieved_rate": 4.9}, 2000.0, 0.01)
    assert _meets({**step, "completed": 5, "status_counts": {"200": 5}}, 2000.0, 0.01)  # too few to judge


def test_the_sweep_summary_speaks_in_realised_rates(served, data_dir, tmp_path, capsys):
    out = tmp_path / "sweep.json"
    main([served.url, "--images", str(data_dir / "nyu" / "nyu_bookstore_160x120_rgb.jpg"), "--sweep", "--rate", "2",
          "--rate-max", "4", "--step-duration", "1", "--bisect", "0", "--p99-max", "60000", "--outputs", "mask",
          "--out", str(out), "--no-progress"])
    rep = _read(out)
    met = [s for s in rep["steps"] if s["meets_bound"]]
    assert rep["max_rate_under_bound"] == max(s["offered_rate"] for s in met)  # a realised rate, from a step
    assert all(s["achieved_rate"] >= 0.95 * s["offered_rate"] - 1 / s["window_s"] for s in met if s["issued"] >= 20)
    assert "highest sustained rate" in capsys.readouterr().out
