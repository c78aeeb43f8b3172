"""Learning the database's whitening (`app.eval.self_eval.learn`) on a small ingested database
(tiny-test backbone): too few pairs keeps today's ranking; a fit is evaluated with and
without on the same crops, each held-out panorama with a fit made without it, and the
decision is what `learned/state.json` records; the background learner only learns when due
and the database has settled."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import pytest
from sqlalchemy.orm import Session

from app.eval.self_eval import learn as learn_mod
from app.eval.self_eval.learn import BackgroundLearner, due, learn, mine_database_pairs
from app.eval.self_eval.run import SelfEvalConfig
from app.models import Panorama
from app.services.learned_state import LearnedHolder, LearnedStore

CONFIG = SelfEvalConfig(max_panoramas=4, crops_per_size=1, seed=0, widths_px=(250,))


@pytest.fixture
def fresh(world):
    """The shared database's data dir with no learned state and no self-evaluation state."""
    data_dir = world[0].data_dir
    for sub in ("learned", "stats"):
        shutil.rmtree(data_dir / sub, ignore_errors=True)
    yield data_dir
    for sub in ("learned", "stats"):
        shutil.rmtree(data_dir / sub, ignore_errors=True)


def _settings(world, **values):
    return world[0].model_copy(update=values)


def test_pairs_come_from_neighbours_in_the_search_space(world):
    settings, engine, _, index, ids = world
    pairs = mine_database_pairs(settings.model_copy(update={"learned_radius_m": 15.0}),
                                engine, index)
    # 1-2 (10 m), 1-3 (5 m), 1-4 (1 m), 2-4, 3-4, 2-3 and 5-6 (8 m) are within 15 m; 7 alone.
    assert pairs.panoramas == set(ids[:6])
    assert pairs.n_panorama_pairs == 7
    assert pairs.diffs.shape == (pairs.n_pairs, pairs.sample.shape[1]) and pairs.n_pairs > 0


def test_too_few_pairs_keeps_todays_ranking(world, fresh):
    settings = _settings(world, learned_min_pairs=10_000_000)
    _, engine, model, index, _ = world
    outcome = learn(settings, engine, model, index, CONFIG)
    # No fit; the self-evaluation still ran (baseline only: the confidence's calibration).
    assert outcome.state.active_fit is None and outcome.report.variants == ["default"]
    state = json.loads((fresh / "learned" / "state.json").read_text())
    assert "fewer than 10000000" in state["decision"]["reason"]
    assert state["decision"]["use_learned"] is False


@pytest.mark.parametrize("wins", [True, False])
def test_the_decision_is_what_the_state_records(world, fresh, monkeypatch, wins):
    settings = _settings(world, learned_min_pairs=1)
    _, engine, model, index, _ = world
    real_decide = learn_mod.run_self_eval.__globals__["decide"]
    left_out_fits = []
    real_fit = learn_mod.PairSet.fit

    def spy_fit(self, shrinkage, dim, min_pairs, without=frozenset()):
        fit = real_fit(self, shrinkage, dim, min_pairs, without)
        if without:
            left_out_fits.append((set(without), fit))
        return fit

    def planted(baseline, variant, decided_at=None):
        d = real_decide(baseline, variant, decided_at)
        return replace(d, use_variant=wins, reason=f"planted: {'use' if wins else 'keep'}")

    monkeypatch.setattr(learn_mod.PairSet, "fit", spy_fit)
    monkeypatch.setitem(learn_mod.run_self_eval.__globals__, "decide", planted)
    outcome = learn(settings, engine, model, index, CONFIG)
    report = outcome.report
    assert report is not None and report.variants == ["default", "learned"]
    # Every variant ranked the same crops.
    keys = {v: sorted(o.pair_key for o in report.outcomes if o.variant == v)
            for v in report.variants}
    assert keys["default"] == keys["learned"] and keys["default"]
    # Each held-out panorama's crops were ranked with a fit made without it.
    sampled = {o.panorama_id for o in report.outcomes}
    assert {next(iter(w)) for w, _ in left_out_fits} == sampled
    for without, fit in left_out_fits:
        assert fit is None or fit.provenance["left_out"] == sorted(without)
    store = LearnedStore(fresh)
    state = store.state()
    assert state.latest_fit is not None
    assert (state.active_fit == state.latest_fit) is wins
    assert state.decision["reason"].startswith("planted") and state.decision["use_learned"] is wins
    holder = LearnedHolder(store)
    holder.refresh()
    assert (holder.current() is not None) is wins
    assert (fresh / "stats" / "accuracy.json").is_file()


def test_background_learner_learns_when_due_and_settled(world, fresh, monkeypatch):
    settings = _settings(world, learned_min_pairs=10_000_000, learned_refit_share=0.5)
    _, engine, model, index, ids = world
    store = LearnedStore(fresh)
    assert due(settings, store, 7) and not due(settings, store, 1)
    holder = LearnedHolder(store)
    learner = BackgroundLearner(settings, engine, model, lambda: index, holder)
    calls = []

    def counted(*args, **kwargs):
        calls.append(1)
        return learn(*args, **kwargs)

    monkeypatch.setattr(learn_mod, "learn", counted)
    # An upload still processing: the database has not settled, nothing learned.
    with Session(engine) as session:
        session.get(Panorama, ids[6]).status = "processing"
        session.commit()
    try:
        assert learner.step() is False and not calls
    finally:
        with Session(engine) as session:
            session.get(Panorama, ids[6]).status = "ready"
            session.commit()
    assert learner.step() is True and len(calls) == 1
    # Learned at 7 ready panoramas: not due again until the count moves by half.
    assert not due(settings, store, 9) and due(settings, store, 11)
    assert learner.step() is False and len(calls) == 1


def test_learn_calibrates_the_confidence_on_the_database(world, fresh):
    """The same run refits the confidence (absent-place crops: held-out panoramas without a
    neighbour); the holder serves it and /readyz names it."""
    settings = _settings(world, learned_min_pairs=10_000_000)
    _, engine, model, index, ids = world
    outcome = learn(settings, engine, model, index, CONFIG)
    absent = [o for o in outcome.report.outcomes if o.kind == "absent-place"]
    # Panorama 7 is the one without a neighbour; its crops had no positive to find.
    assert {o.panorama_id for o in absent} == {ids[6]}
    assert all(o.n_positives == 0 and o.first_positive_rank is None for o in absent)
    assert ids[6] not in {r["panorama"] for o in absent for r in o.results}
    holder = LearnedHolder(LearnedStore(fresh))
    holder.refresh()
    calibration = holder.calibration()
    assert calibration is not None and "self-evaluation" in calibration.source
    assert calibration.background.n == len(absent)
    assert holder.status()["confidence_calibration"] == calibration.source


def test_panoloc_eval_learn_fits_decides_and_says_so(world, fresh, monkeypatch, capsys):
    from app.cli import main
    from app.core.config import get_settings
    from app.eval.self_eval import cli as self_cli
    from tests.support import PANO_HEIGHT_PX

    monkeypatch.setenv("PANOLOC_DATA_DIR", str(fresh))
    monkeypatch.setenv("PANOLOC_BACKBONE", "tiny-test")
    monkeypatch.setenv("PANOLOC_PANO_HEIGHT_PX", str(PANO_HEIGHT_PX))
    monkeypatch.setenv("PANOLOC_SELF_EVAL_NEIGHBOUR_RADIUS_M", "30")
    monkeypatch.setenv("PANOLOC_LEARNED_MIN_PAIRS", "1")
    monkeypatch.setattr(self_cli, "limit_cpu", lambda nice: None)  # not this test process
    get_settings.cache_clear()
    try:
        assert main(["eval", "learn", "--crops-per-size", "1", "--max-panoramas", "3",
                     "--no-progress"]) == 0
        out = capsys.readouterr().out
        assert main(["eval", "learn", "--crops-per-size", "0", "--no-progress"]) == 2
        assert "crops_per_size must be in [1, 50], got 0" in capsys.readouterr().err
    finally:
        get_settings.cache_clear()
    state = LearnedStore(fresh).state()
    assert state.latest_fit is not None and state.decision["reason"]
    assert f"decision (learned against default): {state.decision['reason']}" in out
    assert "in use: " in out and str(fresh / "learned" / "state.json") in out
