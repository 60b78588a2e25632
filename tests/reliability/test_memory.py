"""Memory bombs leave no memory behind: a real replica answers a burst of decompression / zstd / npy
bombs with 413 or 4xx and its RSS comes back to where it was (a refused payload must not stay
referenced, e.g. by an exception traceback cycle waiting for the cyclic GC)."""

from __future__ import annotations

import time

import httpx

BOMBS = ("depth_zstd_bomb", "depth_zstd_bomb_right_shape", "image_decompression_bomb_64mpx", "depth_npy_header_lies",
         "image_huge_dimensions_header")


def test_bombs_leave_no_memory_behind():
    from app.testing.cluster import Cluster
    from app.testing.corpus import CORPUS_MAX_UPLOAD, check_response, http_cases, png, send_case
    from app.testing.overload import rss_mb

    cases = [c for c in http_cases() if c.name in BOMBS]
    assert len(cases) == len(BOMBS)
    with Cluster(replicas=1, with_nginx=False, env={"SILICA_MAX_UPLOAD_BYTES": str(CORPUS_MAX_UPLOAD)}) as c:
        node = c.nodes[0]
        with httpx.Client(base_url=node.url, timeout=60) as http:
            for _ in range(3):  # warm: allocator pools, thread stacks, lazy imports
                http.post("/v1/predict", files={"image": ("a.png", png(), "image/png")})
            base = rss_mb(node.proc.pid)
            after = []
            for _ in range(4):
                for case in cases:
                    assert not check_response(case, send_case(http, case)), case.name
                    after.append(round(rss_mb(node.proc.pid) - base, 1))
            time.sleep(0.5)
            end = rss_mb(node.proc.pid) - base
            assert http.post("/v1/predict", files={"image": ("a.png", png(), "image/png")}).status_code == 200
    print(f"\nRSS growth after each of {len(after)} bombs (MB): {after}; at the end {end:.1f} MB")
    assert max(after) < 400, after  # one bomb's transient buffer at most, never several held at once
    assert end < 60, after
