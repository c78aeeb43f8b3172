"""Learn the database's whitening and let the self-evaluation decide whether it is used
(issue 19): ``panoloc eval learn`` and the API's background learner call `learn`.

0. Also: the confidence calibrated on the database (`calibrate`), from the same run.
1. Mine matching window pairs of neighbouring panoramas from the stored descriptors
   (`app.services.learned.mine_pairs`, in the index's search space) and fit
   `LearnedWhitening` (``learned_shrinkage``, ``learned_dim``). Fewer than
   ``learned_min_pairs`` pairs: no fit, today's ranking stays, and the state says why.
2. Run the self-evaluation with two variants on the same crops: ``default`` (the service's
   ranking) and ``learned`` (the same with the fit blended into the window stage,
   ``learned_weight``), the fit re-made WITHOUT each held-out panorama for its crops (a fit
   must not grade itself on its own pairs).
3. `decide` (the paired sign test per kind: wins beyond noise on cross-time or cross-position,
   loses on none beyond noise, same-capture by at most 1 crop in 100), then
   `LearnedStore.commit`: the new fit is used only when it won; otherwise the fit in use
   stays (none: today's ranking). The decision, its numbers and the date are in
   ``learned/state.json`` (read by `/readyz`, `/stats/accuracy`) and logged.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
from dataclasses import asdict, dataclass, replace

import numpy as np
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from app.common.clock import utc_now_iso
from app.core.config import Settings
from app.eval.self_eval.report import SelfEvalReport, write_report
from app.eval.self_eval.run import SelfEvalConfig, run_self_eval
from app.eval.self_eval.sampling import ABSENT_PLACE, HeldOut
from app.eval.self_eval.variants import (
    RankingVariant,
    VariantContext,
    register_variant,
    service_rank_options,
    service_variant,
)
from app.exceptions import StorageError
from app.index import PanoramaIndex
from app.models import Panorama, PanoramaStatus
from app.services.learned import PairSet, PanoramaPosition, mine_pairs
from app.services.learned_state import LearnedState, LearnedStore
from app.services.model import VisionModel
from app.vision.learned_whitening import LearnedWhitening
from app.vision.ranking.confidence import DEFAULT_CALIBRATION, Calibration, calibration_to_dict
from app.vision.ranking.confidence_fit import refit

logger = logging.getLogger(__name__)

LEARNED_VARIANT = "learned"


def ready_positions(engine: Engine, indexed: set[int]) -> list[PanoramaPosition]:
    """The ready, indexed panoramas' positions and capture dates (id order)."""
    with Session(engine) as session:
        rows = session.execute(
            select(Panorama.id, Panorama.lat, Panorama.lon, Panorama.captured_at)
            .where(Panorama.status == PanoramaStatus.READY.value).order_by(Panorama.id)).all()
    return [PanoramaPosition(int(i), float(lat), float(lon), cap)
            for i, lat, lon, cap in rows if int(i) in indexed]


def mine_database_pairs(settings: Settings, engine: Engine, index: PanoramaIndex) -> PairSet | None:
    """`mine_pairs` over the ready panoramas, their windows in the index's search space."""

    def load_windows(pid: int):
        try:
            windows = index.descriptor_cache.load(pid).windows
        except StorageError as exc:
            logger.warning("panorama %d left out of the learned whitening: %s", pid, exc.message)
            return None
        return replace(windows, descriptors=index.to_search_space(windows.descriptors))

    points = ready_positions(engine, set(index.panorama_ids))
    return mine_pairs(points, load_windows, settings.learned_radius_m, settings.learned_pairs,
                      settings.learned_max_panorama_pairs, settings.self_eval_seed)


def learned_variant(model: VisionModel, options, pairs: PairSet, settings: Settings,
                    fit: LearnedWhitening) -> RankingVariant:
    """The service's ranking with ``fit`` blended in; for a held-out panorama, with the fit
    re-made without it (None when too few pairs are left: then the service's ranking)."""
    def ranking(lw: LearnedWhitening | None):
        return lambda query, candidates: model.rank(query, candidates, options,
                                                    learned_whitening=lw)

    def leave_out(held: HeldOut):
        return ranking(pairs.fit_for(settings, frozenset({held.panorama_id})))

    blob = repr((pairs.n_pairs, pairs.n_panorama_pairs, sorted(pairs.panoramas),
                 float(np.sum(pairs.diffs, dtype=np.float64)), settings.learned_shrinkage,
                 settings.learned_dim, settings.learned_min_pairs,
                 options.learned_weight)).encode()
    return RankingVariant(LEARNED_VARIANT, ranking(fit), leave_out,
                          fingerprint=hashlib.sha256(blob).hexdigest()[:12])


def _learned_factory(context: VariantContext) -> RankingVariant:
    """``panoloc eval self --variants default learned``: a fit of the database as it is."""
    settings = context.settings
    pairs = mine_database_pairs(settings, context.engine, context.index)
    fit = None if pairs is None else pairs.fit_for(settings)
    if fit is None:
        raise ValueError("too few neighbour pairs for a learned whitening "
                         f"(PANOLOC_LEARNED_MIN_PAIRS={settings.learned_min_pairs}, "
                         f"PANOLOC_LEARNED_RADIUS_M={settings.learned_radius_m:g})")
    return learned_variant(context.model, context.options, pairs, settings, fit)


register_variant(LEARNED_VARIANT, _learned_factory)


@dataclass
class LearnOutcome:
    """What `learn` did: the state written, the self-evaluation's report (the baseline
    alone when there was no fit to compare)."""

    state: LearnedState
    report: SelfEvalReport
    n_pairs: int


def learn(settings: Settings, engine: Engine, model: VisionModel, index: PanoramaIndex,
          config: SelfEvalConfig | None = None, progress: bool = False) -> LearnOutcome:
    """Fit, evaluate with and without, decide and record (the module docstring)."""
    store = LearnedStore(settings.data_dir)
    n_ready = index.n_panoramas
    pairs = mine_database_pairs(settings, engine, index)
    n_pairs = 0 if pairs is None else pairs.n_pairs
    fit = None if pairs is None else pairs.fit_for(settings)
    if fit is None:
        reason = (f"{n_pairs} matching window pairs of neighbouring panoramas (within "
                  f"{settings.learned_radius_m:g} m, {settings.learned_pairs}), fewer than "
                  f"{settings.learned_min_pairs}: today's ranking kept")
        logger.info("learned whitening: %s", reason)
        report = run_self_eval(settings, engine, model, index, config, progress=progress)
        write_report(report, settings.data_dir)
        calibration = calibrate(report, report.variants[0], settings.confidence_prior_present)
        state = store.commit(None, {"reason": reason, "use_learned": False, "n_pairs": n_pairs,
                                    "decided_at": utc_now_iso()}, use_new=False, n_ready=n_ready,
                             calibration=calibration_to_dict(calibration))
        return LearnOutcome(state, report, n_pairs)
    with Session(engine) as session:
        options = service_rank_options(model, session)
    context = VariantContext(model, index, options, settings, engine)
    variants = [service_variant(context), learned_variant(model, options, pairs, settings, fit)]
    report = run_self_eval(settings, engine, model, index, config, variants=variants,
                           progress=progress)
    write_report(report, settings.data_dir)
    decision = report.decisions[0]
    fit_id = store.save_fit(fit)
    record = {**asdict(decision), "use_learned": bool(decision.use_variant), "n_pairs": n_pairs,
              "fit_provenance": fit.provenance}
    in_use = LEARNED_VARIANT if decision.use_variant else report.variants[0]
    calibration = calibrate(report, in_use, settings.confidence_prior_present)
    state = store.commit(fit_id, record, use_new=bool(decision.use_variant), n_ready=n_ready,
                         calibration=calibration_to_dict(calibration))
    logger.info("learned whitening decision: %s (fit %s %s)", decision.reason, fit_id,
                "in use" if state.active_fit == fit_id else "not used")
    return LearnOutcome(state, report, n_pairs)


def calibrate(report: SelfEvalReport, variant: str, prior_present: float) -> Calibration:
    """The confidence calibrated on this database (`app.vision.ranking.confidence_fit.refit`, the
    built-in fit as the prior): the coefficients on the top results of ``variant``'s crops of
    places the database holds (every kind but absent-place), the background and presence
    factor on the best scores of its absent-place crops (held-out panoramas without a
    neighbour: photos of places the database does not hold)."""
    mine = [o for o in report.outcomes if o.variant == variant]
    records = [r for o in mine if o.kind != ABSENT_PLACE for r in o.results]
    absent = [o.top1_score for o in mine if o.kind == ABSENT_PLACE and o.top1_score is not None]
    prior = replace(DEFAULT_CALIBRATION, prior_present=prior_present)
    return refit(records, absent, prior,
                 source=f"refit on this database's self-evaluation of {report.created_at}")


def due(settings: Settings, store: LearnedStore, n_ready: int) -> bool:
    """Whether the background learner should learn now: never learned (and at least two
    panoramas), or the ready count moved by ``learned_refit_share`` since the last fit."""
    if n_ready < 2:
        return False
    state = store.state()
    if state.updated_at is None:
        return True
    base = max(state.n_ready_at_fit, 1)
    return abs(n_ready - state.n_ready_at_fit) / base >= settings.learned_refit_share


class BackgroundLearner:
    """The API's learner: every ``learned_check_s`` it reloads the fit in use (another
    process may have learned) and, when `due` and no upload is queued or processing (the
    database has settled), runs `learn` on its own thread at a lower priority, then swaps
    the new fit in (`LearnedHolder.refresh`). Its queries' CNN calls share the model's one
    torch thread with live queries; the rest runs here, one thread."""

    def __init__(self, settings: Settings, engine: Engine, model: VisionModel,
                 get_index, holder):
        from app.core.periodic import PeriodicThread

        self.settings, self.engine, self.model = settings, engine, model
        self.get_index, self.holder = get_index, holder
        self.store = LearnedStore(settings.data_dir)
        self._niced = False
        self._thread = PeriodicThread("panoloc-learner", settings.learned_check_s, self.step,
                                      what="learning the whitening", logger=logger)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._thread.stop()

    def _settled(self) -> bool:
        with Session(self.engine) as session:
            busy = session.scalar(select(func.count(Panorama.id)).where(Panorama.status.in_(
                [PanoramaStatus.QUEUED.value, PanoramaStatus.PROCESSING.value])))
        return not busy

    def step(self) -> bool:
        """One check -> whether it learned."""
        if not self._niced and hasattr(os, "setpriority"):
            try:  # this thread only (Linux: a thread's own nice value)
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
            except OSError:
                pass
            self._niced = True
        self.holder.refresh()
        index = self.get_index()
        if index is None or not due(self.settings, self.store, index.n_panoramas):
            return False
        if not self._settled():
            return False
        learn(self.settings, self.engine, self.model, index)
        self.holder.refresh()
        return True
