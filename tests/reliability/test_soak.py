"""The whole hostile corpus three times against one real ``silica serve`` (silica_harness.corpus_soak): every
case answered as the contract says each time, ``/readyz`` fast throughout, and afterwards the pixels in flight
back to exactly where they were, the open file descriptors within 2 and the RSS within 60 MB of their idle
values (issue 26: leaked pixel budget, fds and memory are what a soak finds that single cases do not)."""

from __future__ import annotations


def test_three_rounds_of_the_corpus_leave_the_server_as_it_was():
    from silica_harness import corpus_soak
    from silica_harness.cluster import Cluster

    with Cluster(replicas=1, with_nginx=False, env=corpus_soak.SERVER_ENV) as c:
        node = c.nodes[0]
        run = corpus_soak.run(node.url, node.port, node.proc.pid, rounds=3, churn=20)
    print(f"\ncorpus soak: {run['rounds']} rounds, {run['cases']} in {run['wall_s']} s; idle {run['idle']}, peak "
          f"{run['peak']}, after {run['after']}; /readyz {run['readyz_ms']}")
    assert not run["wrong"], run["wrong"]
    assert run["settled"], run
    assert run["after"]["pixels_in_flight"] == run["idle"]["pixels_in_flight"] == 0, run
    assert run["readyz_ms"]["probes"] > 20 and run["readyz_ms"]["not_200"] == 0, run["readyz_ms"]
    assert run["readyz_ms"]["max"] < 1000, run["readyz_ms"]  # a loaded 2-core machine: tens of ms, usually
