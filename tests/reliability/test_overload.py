"""Overload a real ``silica serve`` replica at 4x its measured saturation rate (silica_harness.overload,
what bench/overload.py runs; a short run): excess requests are refused at once with 503 + Retry-After, every accepted one is
answered 200 within its deadline, nothing else comes back, and RSS stays flat."""

from __future__ import annotations

DEADLINE_MS = 5000


def test_overload_sheds_at_once_and_keeps_every_deadline():
    from silica_harness.cluster import Cluster
    from silica_harness.corpus import jpeg
    from silica_harness.overload import run

    with Cluster(replicas=1, with_nginx=False, processing_resolution=128,
                 env={"SILICA_MAX_QUEUE": "4", "SILICA_MAX_BATCH_SIZE": "4"}) as c:
        node = c.nodes[0]
        res = run(node.url, node.proc.pid, factor=4.0, seconds=5.0, deadline_ms=DEADLINE_MS, concurrency=4,
                  probe_s=2.0, image=jpeg(240, 320))
    summary = {k: v for k, v in res.items() if k != "rss_samples"}
    assert res["other"] == 0, summary  # only 200 and 503: no 5xx, no 504, no transport errors
    assert res["rejected_503"] >= res["requests"] * 0.3, summary  # the overload was real
    assert res["rejected_codes"] == ["queue_full"] and res["rejected_without_retry_after"] == 0, summary
    assert res["ok"] > 0 and res["ok_over_deadline"] == 0, summary
    assert res["reject_latency_ms"]["p50"] < 100 and res["reject_latency_ms"]["p99"] < 500, summary
    assert res["rss_mb"]["second_half_max"] - res["rss_mb"]["first_half_max"] < 40, summary
    print(f"\noverload 4x ({res['offered_rate']} req/s offered, saturation {res['saturation_rps']}): "
          f"{res['requests']} requests, {res['ok']} ok (p99 {res['ok_latency_ms']['p99']} ms, deadline "
          f"{DEADLINE_MS}), {res['rejected_503']} rejected (p50 {res['reject_latency_ms']['p50']} ms, p99 "
          f"{res['reject_latency_ms']['p99']} ms), RSS {res['rss_mb']}")
