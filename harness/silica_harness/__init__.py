"""Test and bench support for the SILICA service, like ``fastapi.testclient``: what the test suite, the
bench scripts and ``scripts/`` share. A distribution of its own (``harness/pyproject.toml``,
``silica-harness``), installed editable by ``make install-test`` and never into the service's image: the
service does not import it (tests/test_architecture.py holds it to that).

- :mod:`silica_harness.corpus`: the hostile / broken / valid-but-unusual input corpus for
  ``POST /v1/predict`` and ``WS /v1/stream``, with the contract answer of each case;
- :mod:`silica_harness.rawhttp`: HTTP over raw sockets (half-closes, unfinished heads and bodies, oversized
  heads, many slow clients at once), for the corpus's raw-socket cases and the connection tests;
- :mod:`silica_harness.schemathesis_hooks`: real images for schemathesis to upload (``schemathesis.toml``);
- :mod:`silica_harness.loopback`: the real app under a real uvicorn on 127.0.0.1 in a background thread;
- :mod:`silica_harness.pipeline_proxy`: the real pipeline with knobs on ``forward`` (delay, poison, OOM);
- :mod:`silica_harness.cluster`: N ``silica serve`` replicas behind a real nginx on loopback
  (``python scripts/cluster.py`` is its command line);
- :mod:`silica_harness.overload`: saturation probe and open-loop offer (``bench/overload.py``, the
  overload and memory tests), and the large-frame memory mix (``bench/soak.py --large-frames``).

Nothing here imports pytest, and importing this package imports none of its modules: each is loaded
when asked for, so ``import silica_harness.cluster`` costs no numpy or torch.
"""
