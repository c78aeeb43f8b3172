"""`AppState`: what the app holds while it serves (``app.state``), typed. The app factory
(`app.main.create_app`) makes it with what exists before start-up; the lifespan sets the rest
(`app.main._startup`) and clears it at shutdown; the dependencies (`app.api.deps`) read it and
answer 503 for a part that is still None."""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

from sqlalchemy import Engine
from starlette.datastructures import State

if TYPE_CHECKING:  # types only: the model loads torch
    from app.core.config import Settings
    from app.eval.self_eval.learn import BackgroundLearner
    from app.index import PanoramaIndex
    from app.services.admission import MemoryBudget, QueryGate
    from app.services.index_refresher import IndexRefresher
    from app.services.learned_state import LearnedHolder
    from app.services.metrics import Metrics
    from app.services.model import VisionModel
    from app.services.readiness import ReadinessMonitor
    from app.services.reconcile import Reconciler
    from app.services.views import PanoramaCache, RenderSlots
    from app.storage import DescriptorStore, ImageStore
    from workers.ingest import Worker

#: The parts the lifespan sets (None before start-up and after shutdown).
STARTED_PARTS = ("engine", "readiness", "image_store", "descriptor_store", "view_cache",
                 "view_slots", "model", "index", "refresher", "reconciler", "learned",
                 "learner", "worker", "worker_stop", "worker_thread")


class AppState(State):
    """``app.state`` of a panoloc app: Starlette's attribute bag with its fields declared."""

    settings: Settings
    metrics: Metrics
    memory_budget: MemoryBudget
    query_gate: QueryGate
    engine: Engine | None
    readiness: ReadinessMonitor | None
    image_store: ImageStore | None
    descriptor_store: DescriptorStore | None
    view_cache: PanoramaCache | None
    view_slots: RenderSlots | None
    model: VisionModel | None
    index: PanoramaIndex | None
    refresher: IndexRefresher | None
    reconciler: Reconciler | None
    learned: LearnedHolder | None
    learner: BackgroundLearner | None
    worker: Worker | None
    worker_stop: threading.Event | None
    worker_thread: threading.Thread | None

    def __init__(self, settings: Settings, metrics: Metrics, memory_budget: MemoryBudget,
                 query_gate: QueryGate):
        super().__init__()
        self.settings, self.metrics = settings, metrics
        self.memory_budget, self.query_gate = memory_budget, query_gate
        for name in STARTED_PARTS:
            setattr(self, name, None)
