"""The harnesses' /readyz probe (silica_harness.readyz_probe): it counts every answer that is not 200 and
every probe with no answer, and samples what its caller asks after each probe."""

from __future__ import annotations

import time

from fastapi import FastAPI, Response

from silica_harness.loopback import LoopbackServer
from silica_harness.readyz_probe import ReadyzProbe


def test_the_probe_counts_what_is_not_ready_and_samples_after_each_probe():
    app, state = FastAPI(), {"calls": 0, "ready": True}

    @app.get("/readyz")
    def readyz():
        state["calls"] += 1
        return Response(status_code=200 if state["ready"] else 503)

    sampled = []
    with LoopbackServer(app) as srv:
        with ReadyzProbe(srv.url, every_s=0.02, on_probe=lambda: sampled.append(state["calls"])) as probe:
            end = time.monotonic() + 10
            while len(probe.latencies) < 3 and time.monotonic() < end:
                time.sleep(0.01)
            state["ready"] = False
            n = len(probe.latencies)
            while len(probe.latencies) < n + 3 and time.monotonic() < end:
                time.sleep(0.01)
        s = probe.summary()
    assert s["probes"] == len(sampled) >= 6 and sampled == sorted(sampled) and sampled[-1] >= s["probes"]
    assert 3 <= s["not_200"] <= s["probes"] - 3 and set(probe.bad) == {503}
    assert 0 < s["p50"] <= s["p99"] <= s["max"] < 10_000


def test_a_probe_with_no_server_counts_no_answer_and_summarises_nothing_as_none():
    assert ReadyzProbe("http://127.0.0.1:1").summary() == {"probes": 0, "not_200": 0, "p50": None,
                                                           "p99": None, "max": None}
    with ReadyzProbe("http://127.0.0.1:1", every_s=0.01) as probe:
        end = time.monotonic() + 10
        while not probe.bad and time.monotonic() < end:
            time.sleep(0.01)
    assert probe.bad and set(probe.bad) == {-1} and probe.summary()["not_200"] == len(probe.bad)
