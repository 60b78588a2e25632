"""The embedded default pipelines, loaded once per process (imported as a plain module, so it outlives
a pytest session).

A normal test run is one session, so this changes nothing there: the ``pipeline`` and ``small_pipeline``
fixtures (tests/conftest.py) load each pipeline once. A mutation run (``make mutation``,
scripts/mutation.py) forks one short pytest session per mutant from a process that ran the selected
tests once; each fork finds the pipelines that process loaded here instead of loading them again
(about 6 s each on this machine's CPU)."""

from __future__ import annotations

_PIPELINES: dict = {}


def default_pipeline(processing_resolution: int | None = None):
    """The embedded default model on CPU (at ``processing_resolution`` if given), loaded once per process."""
    if processing_resolution not in _PIPELINES:
        from silica_core.model.pipeline import SilicaPipeline

        kw = {} if processing_resolution is None else {"processing_resolution": processing_resolution}
        _PIPELINES[processing_resolution] = SilicaPipeline.from_pretrained(device="cpu", **kw)
    return _PIPELINES[processing_resolution]
