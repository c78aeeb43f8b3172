"""The database's learned whitening: pairs of neighbouring panoramas, the fit without a
held-out panorama (app/services/learned.py), the files and the switch
(app/services/learned_state.py)."""

from __future__ import annotations

import datetime as dt
import threading

import numpy as np
import pytest

from app.services.learned import PanoramaPosition, mine_pairs, neighbour_panorama_pairs
from app.services.learned_state import LearnedHolder, LearnedStore
from app.vision.learned_whitening import LearnedWhitening
from app.vision.pooling import l2_normalize
from app.vision.windows import WindowSet

DAY1, DAY2 = dt.date(2020, 5, 1), dt.date(2021, 5, 1)
M_PER_DEG_LAT = 111_195.0


def _points() -> list[PanoramaPosition]:
    # Place A: panoramas 1, 2 (5 m apart, two dates) and 3 (10 m from 1, same date as 1);
    # place B, 1 km away: 4 and 5 (8 m apart, one date); 6 alone.
    def at(north_m):
        return 47.0 + north_m / M_PER_DEG_LAT
    return [PanoramaPosition(1, at(0), 8.0, DAY1), PanoramaPosition(2, at(5), 8.0, DAY2),
            PanoramaPosition(3, at(10), 8.0, DAY1), PanoramaPosition(4, at(1000), 8.0, DAY1),
            PanoramaPosition(5, at(1008), 8.0, DAY1), PanoramaPosition(6, at(3000), 8.0, None)]


def test_neighbour_pairs_within_the_radius_and_cross_date():
    pairs = neighbour_panorama_pairs(_points(), 15.0)
    assert [(a, b) for a, b, _ in pairs] == [(1, 2), (2, 3), (4, 5), (1, 3)]
    assert pairs[0][2] == pytest.approx(5.0, abs=0.05)
    cross = neighbour_panorama_pairs(_points(), 15.0, "cross-date")
    assert [(a, b) for a, b, _ in cross] == [(1, 2), (2, 3)]
    with pytest.raises(ValueError, match="pair kind"):
        neighbour_panorama_pairs(_points(), 15.0, "sometimes")


def _windows(seed: int, n: int = 12, d: int = 8) -> WindowSet:
    rng = np.random.default_rng(seed)
    return WindowSet(l2_normalize(rng.normal(size=(n, d)), axis=1), np.zeros(n),
                     np.full(n, 60.0), np.ones(n), np.arange(n))


def _place_windows(pid: int) -> WindowSet:
    # Every panorama of one place shares its windows, plus its own small noise.
    place = {1: 0, 2: 0, 3: 0, 4: 1, 5: 1, 6: 2}[pid]
    base = _windows(place).descriptors
    noise = np.random.default_rng(100 + pid).normal(size=base.shape) * 0.05
    return WindowSet(l2_normalize(base + noise, axis=1), np.zeros(len(base)),
                     np.full(len(base), 60.0), np.ones(len(base)), np.arange(len(base)))


def test_mine_pairs_reads_neighbours_and_fits_without_a_held_out_panorama():
    read = []

    def load(pid):
        read.append(pid)
        return _place_windows(pid)

    pairs = mine_pairs(_points(), load, 15.0)
    assert pairs is not None and pairs.n_panorama_pairs == 4
    assert pairs.n_pairs == 4 * 12  # every window matches its twin
    assert pairs.panoramas == {1, 2, 3, 4, 5}
    assert set(read) == {1, 2, 3, 4, 5, 6}  # 6: only for the mean and rotation
    fit = pairs.fit(0.1, None, min_pairs=10)
    assert isinstance(fit, LearnedWhitening) and fit.provenance["n_pairs"] == 48
    # Without panorama 2: its two pairs and its windows are gone from the fit.
    without = pairs.fit(0.1, None, min_pairs=10, without=frozenset({2}))
    assert without.provenance["n_pairs"] == 24 and without.provenance["left_out"] == [2]
    assert without.provenance["n_panoramas_paired"] == 4
    assert not np.allclose(without.mean, fit.mean)
    # Leaving a panorama out subtracts its sums: the same fit as from the arrays left.
    keep = (pairs.owner_a != 2) & (pairs.owner_b != 2)
    rows = pairs.sample_owner != 2
    direct = LearnedWhitening.fit(pairs.sample[rows], pairs.diffs[keep],
                                  np.zeros_like(pairs.diffs[keep]), 0.1)
    np.testing.assert_allclose(without.projection, direct.projection, atol=1e-6)
    np.testing.assert_allclose(without.mean, direct.mean, atol=1e-9)
    # Too few pairs left: no fit.
    assert pairs.fit(0.1, None, min_pairs=49) is None
    # No neighbours at all: nothing to learn from.
    assert mine_pairs(_points()[-1:], load, 15.0) is None


def test_mine_pairs_reads_at_most_the_sampled_panorama_pairs():
    pairs = mine_pairs(_points(), _place_windows, 15.0, max_panorama_pairs=2, seed=1)
    assert pairs.n_panorama_pairs == 2 and pairs.n_pairs == 24


def _fit(tag: str) -> LearnedWhitening:
    pairs = mine_pairs(_points(), _place_windows, 15.0)
    fit = pairs.fit(0.1, None, 1)
    return LearnedWhitening(fit.mean, fit.projection, {**fit.provenance, "tag": tag})


def test_store_keeps_the_fit_in_use_until_a_new_one_wins(tmp_path):
    store = LearnedStore(tmp_path)
    assert store.state().active_fit is None
    first = store.save_fit(_fit("first"))
    state = store.commit(first, {"reason": "wins"}, use_new=True, n_ready=6)
    assert state.active_fit == first and state.n_ready_at_fit == 6
    second = store.save_fit(_fit("second"))
    state = store.commit(second, {"reason": "loses"}, use_new=False, n_ready=7)
    assert (state.active_fit, state.latest_fit) == (first, second)
    assert store.state() == state  # as written
    assert store.load_fit(first).provenance["tag"] == "first"
    third = store.save_fit(_fit("third"))
    store.commit(third, {"reason": "wins"}, use_new=True, n_ready=8)
    # Only the fits the state names are kept.
    assert sorted(p.name for p in store.dir.glob("fit-*.npz")) == [f"fit-{third}.npz"]


def test_holder_modes_and_a_bad_state_leaves_the_current_fit(tmp_path):
    store = LearnedStore(tmp_path)
    fit_id = store.save_fit(_fit("one"))
    store.commit(fit_id, {"reason": "loses", "decided_at": "2026-12-24"}, use_new=False, n_ready=6)
    auto, on, off = (LearnedHolder(store, mode) for mode in ("auto", "on", "off"))
    for holder in (auto, on, off):
        holder.refresh()
    assert auto.current() is None  # the decision said no
    assert on.current().provenance["tag"] == "one"  # the latest fit whatever the decision
    assert off.current() is None
    assert auto.status()["decision"] == "loses" and auto.status()["in_use"] is False
    store.commit(fit_id, {"reason": "wins"}, use_new=True, n_ready=6)
    assert auto.refresh() and auto.current().provenance["tag"] == "one"
    assert not auto.refresh()  # nothing changed
    store.state_path.write_text("{not json")
    assert not auto.refresh()
    assert auto.current().provenance["tag"] == "one"  # kept
    with pytest.raises(ValueError, match="mode"):
        LearnedHolder(store, "sometimes")


def test_the_switch_is_atomic_under_concurrent_queries(tmp_path):
    """Readers ranking while new fits are learned and switched in: every reader sees one whole
    fit (its mean and projection together), old or new, never a mix."""
    store = LearnedStore(tmp_path)
    fits = {tag: _fit(tag) for tag in ("a", "b")}
    store.commit(store.save_fit(fits["a"]), {"reason": "wins"}, use_new=True, n_ready=6)
    holder = LearnedHolder(store)
    holder.refresh()
    query = _place_windows(1).descriptors[0]
    expected = {tag: fit.apply(query) for tag, fit in fits.items()}
    stop, seen, bad = threading.Event(), set(), []

    def reader():
        while not stop.is_set():
            fit = holder.current()
            out = fit.apply(query)
            tag = fit.provenance["tag"]
            seen.add(tag)
            if not np.allclose(out, expected[tag], atol=1e-6):
                bad.append(tag)

    threads = [threading.Thread(target=reader) for _ in range(3)]
    for t in threads:
        t.start()
    try:
        for k in range(20):
            tag = "b" if k % 2 == 0 else "a"
            store.commit(store.save_fit(fits[tag]), {"reason": "wins"}, use_new=True, n_ready=6)
            holder._loaded = (None,) + holder._loaded[1:]  # mtime granularity: force a reload
            assert holder.refresh()
            assert holder.current().provenance["tag"] == tag
    finally:
        stop.set()
        for t in threads:
            t.join()
    assert not bad and seen == {"a", "b"}
