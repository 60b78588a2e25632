"""The process's life cycle: preflight, background model load and warm-up, readiness, drain, stop.

Phases: ``starting`` -> ``loading`` -> ``warming`` -> ``ready`` -> ``draining`` -> ``stopped``
(or ``failed`` when the model cannot be loaded). ``/readyz`` is 200 only in ``ready``.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import time
from typing import Annotated, Callable, Optional

from fastapi import Depends, Request

from .errors import ServiceError
from .metrics import Metrics
from .service import Service
from .settings import Settings

log = logging.getLogger("app.runtime")


def preflight(settings: Settings) -> None:
    """Checks that fail fast, before any weights are read (model source, device, dtype)."""
    from silica_core.model.pipeline import check_load_args

    check_load_args(settings.model, settings.device, settings.dtype, settings.model_family)


class Runtime:
    """Owns the :class:`Service` once the model is loaded; routes reach it through ``app.state.runtime``."""

    def __init__(self, settings: Settings, metrics: Metrics, pipeline=None):
        self.settings = settings
        self.metrics = metrics
        self._given_pipeline = pipeline
        self.phase = "starting"
        self.error: Optional[str] = None
        self.service: Optional[Service] = None
        self.model_info: dict = {}
        self.warmup_s: Optional[float] = None
        self._frozen = False  # gc.freeze() was called once the model was ready
        self.sessions: set = set()
        #: WebSocket handshakes accepted and waiting for their config: they count against SILICA_MAX_STREAMS
        self.stream_handshakes = 0
        self.inflight = 0
        self.started_at = time.time()
        #: called with the exception when the background load fails (the CLI exits non-zero)
        self.on_fatal: Optional[Callable[[BaseException], None]] = None
        self._load_task: Optional[asyncio.Task] = None
        self._drain_task: Optional[asyncio.Task] = None

    # --- what is being answered: HTTP requests and stream sessions

    @contextlib.contextmanager
    def request(self):
        """Count an HTTP request as in flight (draining waits for it) while the block runs."""
        self.inflight += 1
        self.metrics.inflight.inc()
        try:
            yield
        finally:
            self.inflight -= 1
            self.metrics.inflight.dec()

    @contextlib.contextmanager
    def session(self, session):
        """Count a stream session as open while the block runs (draining closes it, waits for it)."""
        self.sessions.add(session)
        self.metrics.streams.inc()
        try:
            yield
        finally:
            self.leave(session)

    def leave(self, session) -> bool:
        """Forget a session (once: False when it had left already)."""
        if session not in self.sessions:
            return False
        self.sessions.discard(session)
        self.metrics.streams.dec()
        return True

    # --- readiness

    @property
    def ready(self) -> bool:
        return self.phase == "ready"

    def require_ready(self) -> Service:
        """The service, or a 503 that says why there is none."""
        if self.phase == "ready" and self.service is not None:
            return self.service
        if self.phase in ("draining", "stopped"):
            self.metrics.on_reject("shutting_down")
            raise ServiceError("shutting_down", "the service is shutting down; retry on another instance")
        self.metrics.on_reject("not_ready")
        why = f" ({self.error})" if self.error else ""
        raise ServiceError("not_ready", f"the model is not ready yet: {self.phase}{why}")

    def status(self) -> dict:
        return {"status": "ready" if self.ready else self.phase, "phase": self.phase, "error": self.error,
                "warmup_s": self.warmup_s}

    # --- startup

    async def startup(self) -> None:
        """Preflight (raises on a broken model path), then load and warm up in the background."""
        if self._given_pipeline is None:
            await asyncio.to_thread(preflight, self.settings)
        self._load_task = asyncio.create_task(self._load(), name="silica-model-load")

    async def wait_ready(self, timeout: float | None = None) -> bool:
        if self._load_task is not None:
            try:
                async with asyncio.timeout(timeout):
                    await asyncio.shield(self._load_task)
            except TimeoutError:
                return False
        return self.ready

    async def _load(self) -> None:
        try:
            self.phase = "loading"
            pipe = self._given_pipeline
            if pipe is None:
                from silica_core.model.pipeline import SilicaPipeline

                t0 = time.perf_counter()
                s = self.settings
                pipe = await asyncio.to_thread(SilicaPipeline.from_pretrained, s.model, s.device, s.dtype,
                                               family=s.model_family, variant=s.model_variant,
                                               processing_resolution=s.processing_resolution)
                log.info("loaded %s in %.1f s", self.settings.model or "the embedded default model",
                         time.perf_counter() - t0)
            self.model_info = pipe.info()
            self.service = Service(self.settings, pipe, self.metrics)
            await self.service.start()
            if self.settings.warmup:
                self.phase = "warming"
                self.warmup_s = await self.service.warmup()
                log.info("warm-up took %.2f s", self.warmup_s)
            if self.settings.gc_freeze and not self._frozen:
                # the model, the modules and the app live as long as the process: out of the collector's sight
                await asyncio.to_thread(gc.collect)
                gc.freeze()
                self._frozen = True
            if self.phase == "warming" or self.phase == "loading":
                self.phase = "ready"
                self.metrics.ready.set(1)
                log.info("ready: %s on %s (%s)", self.model_info.get("name"), self.model_info.get("device"),
                         self.model_info.get("dtype"))
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            self.phase = "failed"
            self.error = f"{type(exc).__name__}: {exc}"
            log.error("the model failed to load: %s", self.error, exc_info=exc)
            if self.on_fatal is not None:
                self.on_fatal(exc)

    # --- drain and stop

    def begin_drain(self) -> asyncio.Task:
        """Start draining (idempotent); returns the drain task."""
        if self._drain_task is None:
            self._drain_task = asyncio.create_task(self._drain(), name="silica-drain")
        return self._drain_task

    async def drain(self) -> bool:
        return await asyncio.shield(self.begin_drain())

    async def _drain(self) -> bool:
        """Refuse new work, answer everything queued and in flight, close the streams.

        Returns True when all of it finished within ``drain_timeout_s``.
        """
        prior = self.phase
        self.phase = "draining"
        self.metrics.ready.set(0)
        log.info("draining (up to %.1f s): %d queued, %d in flight, %d streams", self.settings.drain_timeout_s,
                 self.service.queued if self.service else 0, self.inflight, len(self.sessions))
        if self._load_task is not None and prior in ("starting", "loading", "warming"):
            self._load_task.cancel()
        deadline = time.monotonic() + self.settings.drain_timeout_s
        # New work is refused at the door (phase "draining": require_ready -> 503, sessions take no new
        # frames). The scheduler stays open until then: a request accepted before the signal may still
        # be decoding and must be able to queue its frame, or it would get a 503 instead of its answer.
        for session in list(self.sessions):
            session.begin_drain()

        async def everything_answered():
            if self.service is not None:
                await self.service.wait_idle()
            while self.inflight or self.sessions:
                await asyncio.sleep(0.02)

        try:
            async with asyncio.timeout(max(0.0, deadline - time.monotonic())):
                await everything_answered()
            clean = True
        except TimeoutError:
            clean = False
            log.warning("drain timed out: %d queued, %d in flight, %d streams left",
                        self.service.queued if self.service else 0, self.inflight, len(self.sessions))
        if self.service is not None:
            self.service.close_queue()
        log.info("drained (%s)", "clean" if clean else "timed out")
        return clean

    async def shutdown(self) -> None:
        """Lifespan end: drain if nobody did, then stop the worker and the pools."""
        try:
            async with asyncio.timeout(self.settings.drain_timeout_s + 5):
                await self.drain()
        except TimeoutError:
            pass
        for session in list(self.sessions):
            await session.abort()
        if self._load_task is not None and not self._load_task.done():
            self._load_task.cancel()
        if self.service is not None:
            await self.service.stop()
        if self._frozen:  # what this runtime held may be collected again (several apps in one test process)
            gc.unfreeze()
            self._frozen = False
        self.phase = "stopped"
        self.metrics.ready.set(0)


# async: FastAPI runs a plain ``def`` dependency in its thread pool, one hop per request for a getattr
async def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


#: FastAPI dependencies for the routes: ``async def route(rt: RuntimeDep, settings: SettingsDep)``
RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
