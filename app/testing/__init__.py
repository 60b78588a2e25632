"""Test and bench support for the SILICA service, like ``fastapi.testclient``: what the test suite and the
bench scripts share, importable from the (editable) install with no import-path edits.

- :mod:`app.testing.corpus`: the hostile / broken / valid-but-unusual input corpus for
  ``POST /v1/predict`` and ``WS /v1/stream``, with the contract answer of each case;
- :mod:`app.testing.rawhttp`: HTTP over raw sockets (half-closes, unfinished heads and bodies, oversized
  heads, many slow clients at once), for the corpus's raw-socket cases and the connection tests;
- :mod:`app.testing.schemathesis_hooks`: real images for schemathesis to upload (``schemathesis.toml``);
- :mod:`app.testing.loopback`: the real app under a real uvicorn on 127.0.0.1 in a background thread;
- :mod:`app.testing.pipeline_proxy`: the real pipeline with knobs on ``forward`` (delay, poison, OOM);
- :mod:`app.testing.cluster`: N ``silica serve`` replicas behind a real nginx on loopback
  (``python scripts/cluster.py`` is its command line);
- :mod:`app.testing.overload`: saturation probe and open-loop offer (``bench/overload.py``, the
  overload and memory tests), and the large-frame memory mix (``bench/soak.py --large-frames``).

Nothing here imports pytest, and importing this package imports none of its modules: each is loaded
when asked for, so ``import app.testing.cluster`` costs no numpy or torch.
"""
