"""The app factory: routers, error handlers, middleware, and the lifespan that loads the
model and the index.

Lifespan, in order: migrate the DB, load the vision model, load (or rebuild) the FAISS index
from the stored descriptors, then start a background thread that every
``settings.index_refresh_s`` brings the index up to date with the DB (new ``ready``
panoramas become searchable; panoramas deleted by another process disappear) and writes a
snapshot shortly after the index changed. On shutdown the thread stops and a final
snapshot is written. A second thread runs the reconcile (`app.services.reconcile`: files
without a row removed, ready rows without descriptors requeued) at start and every
``settings.reconcile_interval_s``. ``with_worker=True`` also runs an ingestion worker in a thread (its
metrics are the app's). A `ReadinessMonitor` thread pings the DB for ``/readyz``; a `QueryGate`
bounds the queries waiting for the model (``max_pending_queries``) and a `MemoryBudget` the
bytes that queries and views hold at once (``memory_budget_mb``).

OpenAPI operation ids are the route functions' names (``upload_panorama``, ``query``), so a
client generated from ``/openapi.json`` has stable, readable method names.

Settings reach the routes one way: ``create_app(settings)`` keeps them on ``app.state``, where
`app.api.deps.SettingsDep` reads them.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.routing import APIRoute
from fastapi_offline import FastAPIOffline

from app.api.docs import install_redoc
from app.api.errors import install_exception_handlers
from app.api.middleware import install_middleware
from app.api.routes import api_router
from app.api.state import AppState
from app.core.config import Settings, get_settings
from app.core.db import make_engine, ping, run_migrations
from app.index import PanoramaIndex
from app.services.admission import MIB, MemoryBudget, QueryGate
from app.services.index_refresher import IndexRefresher
from app.services.learned_state import LearnedHolder, LearnedStore
from app.services.metrics import Metrics, status_counts
from app.services.model import VisionModel
from app.services.readiness import ReadinessMonitor
from app.services.reconcile import Reconciler
from app.services.storage_check import storage_status
from app.services.views import PanoramaCache, RenderSlots
from app.storage import DescriptorStore, ImageStore

logger = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent / "static"


# --- the app ---------------------------------------------------------------------------------


def _startup(app: FastAPI, settings: Settings, with_worker: bool) -> None:
    state: AppState = app.state
    if settings.api_key is None:
        logger.warning("PANOLOC_API_KEY is not set: anyone who can reach this service can "
                       "upload and delete panoramas, and any web page its users open can "
                       "upload (see the README)")
    if settings.read_api_key is None and (settings.api_key or settings.query_api_key):
        logger.warning("PANOLOC_READ_API_KEY is not set: listings, views and /metrics are "
                       "public although writes or queries need a key (see the README)")
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    settings.uploads_tmp_dir.mkdir(parents=True, exist_ok=True)
    settings.spool_dir.mkdir(parents=True, exist_ok=True)
    state.engine = engine = make_engine(settings)
    run_migrations(settings, engine)
    checks = {
        "database": lambda: "ok" if ping(engine) else "not reachable (see the server log)",
        # Uploads and extraction need it (queries do not, but a probe is about the instance).
        "storage": lambda: storage_status(settings.uploads_tmp_dir),
    }
    if settings.spool_dir != settings.uploads_tmp_dir:  # else "storage" probes it already
        checks["upload_spool"] = lambda: storage_status(settings.spool_dir)
    state.readiness = ReadinessMonitor(checks)
    state.readiness.check_now()
    state.readiness.start()
    state.image_store = ImageStore(settings.data_dir)
    state.descriptor_store = DescriptorStore(settings.data_dir)
    state.view_cache = PanoramaCache(state.image_store, max_bytes=settings.view_cache_mb * MIB,
                                     max_pixels=settings.max_panorama_pixels)
    state.view_slots = RenderSlots(max(1, (os.cpu_count() or 2) // 2))
    started = time.perf_counter()
    state.model = VisionModel.from_settings(settings)
    logger.info("model %s loaded in %.2f s", state.model.name, time.perf_counter() - started)
    started = time.perf_counter()
    state.index = index = PanoramaIndex(settings, state.model.fingerprint_hash)
    how = index.load_or_rebuild(engine)
    logger.info("index %s: %d panoramas, %d windows (%.2f s)", how, index.n_panoramas,
                len(index), time.perf_counter() - started)

    def index_size() -> tuple[int, int]:  # read at scrape time: the index may be gone by then
        current = state.index
        return (0, 0) if current is None else (len(current), int(current.n_panoramas))

    state.metrics.bind_state(lambda: status_counts(engine), index_size)
    state.refresher = IndexRefresher(index, engine, settings.index_refresh_s)
    state.refresher.start()
    state.reconciler = Reconciler(settings, engine, settings.reconcile_interval_s)
    state.reconciler.start()
    state.learned = LearnedHolder(LearnedStore(settings.data_dir), settings.learned_whitening)
    state.learned.refresh()
    if settings.learned_whitening != "off" and settings.learned_check_s > 0:
        from app.eval.self_eval.learn import BackgroundLearner

        state.learner = BackgroundLearner(settings, engine, state.model, lambda: state.index,
                                          state.learned)
        state.learner.start()
    if with_worker:
        from workers.ingest import Worker

        state.worker_stop = threading.Event()
        state.worker = Worker(settings, engine=engine, model=state.model,
                              metrics=state.metrics.ingest)
        state.worker_thread = threading.Thread(
            target=state.worker.run_forever, args=(state.worker_stop,),
            name="panoloc-worker", daemon=True)
        state.worker_thread.start()
        logger.info("in-process ingestion worker started")


def _shutdown(app: FastAPI) -> None:
    state: AppState = app.state
    if state.worker_stop is not None:
        state.worker_stop.set()
        state.worker_thread.join(timeout=60)
    if state.refresher is not None:
        state.refresher.stop()
    if state.learner is not None:
        state.learner.stop()
    if state.reconciler is not None:
        state.reconciler.stop()
    if state.readiness is not None:
        state.readiness.stop()
    if state.engine is not None:
        state.engine.dispose()
    for name in ("model", "index", "engine"):
        setattr(state, name, None)


def operation_id(route: APIRoute) -> str:
    """A route's OpenAPI operationId: its function's name (FastAPI's default adds the path
    and the method: ``upload_panorama_panoramas_post``)."""
    return route.name


def create_app(settings: Settings | None = None, *, with_worker: bool = False) -> FastAPI:
    """A new app; ``settings`` default to the environment (``get_settings()``)."""
    settings = settings or get_settings()
    logging.getLogger("app").setLevel(settings.log_level.upper())

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        _startup(app, settings, with_worker)
        try:
            yield
        finally:
            _shutdown(app)

    app = FastAPIOffline(
        title="panoloc",
        version="0.1.0",
        description=(
            "Geolocate a perspective photo against a database of GPS-tagged 360° "
            "equirectangular panoramas: sliding windows on each panorama's CNN feature map "
            "give the position and the compass heading (Orhan & Baştanlar, ICCV-W 2021). "
            "Errors are `{\"detail\": \"...\"}`. Write endpoints need `X-API-Key` when "
            "PANOLOC_API_KEY is set (the Authorize button). Every response carries an "
            "`X-Request-ID` (yours, when you send a sane one), also in the server's log lines."
        ),
        lifespan=lifespan,
        generate_unique_id_function=operation_id,
        redoc_url=None,  # app.api.docs: its script without the CDN logo
    )
    install_redoc(app)
    budget = MemoryBudget(settings.memory_budget_mb * MIB)
    # The parts the lifespan loads are None until then (the dependencies answer 503 meanwhile).
    app.state = AppState(settings, Metrics(), budget,
                         QueryGate(settings.max_pending_queries, budget))
    app.state.metrics.bind_query_gate(app.state.query_gate)

    install_exception_handlers(app)
    app.include_router(api_router)
    install_middleware(app, settings, app.state.metrics)
    if STATIC_DIR.is_dir():
        from fastapi.staticfiles import StaticFiles

        # Mounted last: the API routes above take precedence over the page's files.
        app.mount("/", StaticFiles(directory=STATIC_DIR, html=True), name="static")
    return app


def refresh_index(app: FastAPI) -> bool:
    """Bring the app's index up to date with the DB now (instead of waiting for the thread)."""
    return app.state.refresher.refresh_now()
