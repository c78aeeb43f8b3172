"""The evidence-based switch: paired sign tests per kind, the decision flips on planted
outcomes both ways, small samples keep the baseline; Wilson intervals and the table."""

from __future__ import annotations

import datetime as dt

import pytest

from app.eval.self_eval.decision import MIN_CROSS_CROPS, decide, sign_test_p
from app.eval.self_eval.outcomes import (
    CropOutcome,
    summarize,
    table_markdown,
    wilson_interval,
)
from app.eval.self_eval.sampling import CROSS_POSITION, CROSS_TIME, SAME_CAPTURE


def _outcome(variant: str, kind: str, crop: int, right: bool, width: int = 250) -> CropOutcome:
    return CropOutcome(panorama_id=crop // 4, kind=kind, width_px=width, crop=crop % 4,
                       variant=variant, fov_deg=80.0, yaw_deg=0.0, pitch_deg=0.0, n_positives=1,
                       first_positive_rank=1 if right else None, top1_score=0.5,
                       top1_panorama_id=1)


def _planted(kind: str, n: int, baseline_right: int, wins: int, losses: int):
    """``n`` paired crops of ``kind``: the baseline right on the first ``baseline_right``; the
    variant loses ``losses`` of those and wins ``wins`` of the others."""
    base, var = [], []
    for i in range(n):
        b = i < baseline_right
        v = (b and i >= losses) or (not b and i < baseline_right + wins)
        base.append(_outcome("default", kind, i, b))
        var.append(_outcome("lw", kind, i, v))
    return base, var


def _decide(*groups, **kw):
    base = [o for g in groups for o in g[0]]
    var = [o for g in groups for o in g[1]]
    return decide(base, var, decided_at=dt.datetime(2026, 12, 24, tzinfo=dt.UTC), **kw)


def test_sign_test_is_exact_and_one_sided():
    assert sign_test_p(5, 5) == pytest.approx(1 / 32)
    assert sign_test_p(8, 10) == pytest.approx(56 / 1024)
    assert sign_test_p(0, 7) == 1.0 and sign_test_p(0, 0) == 1.0
    assert sign_test_p(1, 1) == 0.5


def test_wilson_interval():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(10, 10)
    assert hi == 1.0 and lo == pytest.approx(0.7225, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_a_cross_time_win_beyond_noise_switches_the_variant_on():
    d = _decide(_planted(CROSS_TIME, 40, 20, wins=10, losses=1),
                _planted(CROSS_POSITION, 40, 20, wins=2, losses=2),
                _planted(SAME_CAPTURE, 100, 98, wins=0, losses=1))
    assert d.use_variant, d.reason
    assert d.baseline == "default" and d.variant == "lw" and d.decided_at.startswith("2026-12-24")
    ct = next(k for k in d.kinds if k.kind == CROSS_TIME)
    assert (ct.n_crops, ct.wins, ct.losses) == (40, 10, 1) and ct.p_better < 0.05
    assert ct.baseline_r_at_1 == pytest.approx(0.5) and ct.variant_r_at_1 == pytest.approx(29 / 40)
    assert "cross-time" in d.reason


def test_a_loss_beyond_noise_on_any_kind_keeps_the_baseline():
    d = _decide(_planted(CROSS_TIME, 40, 20, wins=10, losses=0),
                _planted(CROSS_POSITION, 40, 30, wins=0, losses=8),
                _planted(SAME_CAPTURE, 100, 98, wins=0, losses=0))
    assert not d.use_variant and "loses beyond noise on cross-position" in d.reason


def test_same_capture_may_lose_at_most_one_in_a_hundred_net():
    win = _planted(CROSS_TIME, 40, 20, wins=10, losses=0)
    ok = _decide(win, _planted(SAME_CAPTURE, 200, 200, wins=0, losses=2))
    assert ok.use_variant, ok.reason
    lost = _decide(win, _planted(SAME_CAPTURE, 200, 200, wins=0, losses=3))
    assert not lost.use_variant and "same-capture loses 3 of 200" in lost.reason
    # 3 losses of 200 are no loss "beyond noise" by the sign test: the cap decided
    same = next(k for k in lost.kinds if k.kind == SAME_CAPTURE)
    assert not same.loses_beyond_noise


def test_no_win_beyond_noise_keeps_the_baseline():
    d = _decide(_planted(CROSS_TIME, 40, 20, wins=6, losses=3),
                _planted(SAME_CAPTURE, 100, 98, wins=0, losses=0))
    assert not d.use_variant and "no win beyond noise" in d.reason


def test_small_samples_keep_the_baseline():
    # every cross crop won, but too few of them
    few = _decide(_planted(CROSS_TIME, MIN_CROSS_CROPS - 1, 0, wins=MIN_CROSS_CROPS - 1, losses=0),
                  _planted(SAME_CAPTURE, 50, 50, wins=0, losses=0))
    assert not few.use_variant and "too few crops to judge" in few.reason
    # enough crops, but only 4 where the two differ (4 of 4 won: p = 0.0625)
    close = _decide(_planted(CROSS_TIME, 60, 20, wins=4, losses=0),
                    _planted(SAME_CAPTURE, 50, 50, wins=0, losses=0))
    assert not close.use_variant and "too few crops where the two differ" in close.reason
    assert not decide([], []).use_variant


def test_the_same_planted_data_reversed_keeps_the_baseline():
    base, var = _planted(CROSS_TIME, 40, 20, wins=10, losses=0)
    same = _planted(SAME_CAPTURE, 100, 100, wins=0, losses=0)
    assert _decide((base, var), same).use_variant
    # swap the roles: the former winner is now the baseline, and it is not beaten
    swapped = decide(var + same[1], base + same[0])
    assert not swapped.use_variant and "loses beyond noise on cross-time" in swapped.reason


def test_summary_rows_and_table():
    outcomes = [_outcome("default", CROSS_TIME, i, i < 3, width=640) for i in range(4)]
    outcomes.append(_outcome("default", CROSS_TIME, 9, False, width=640))
    rows = summarize(outcomes, ["default"], [250, 640])
    row = next(r for r in rows if r.kind == CROSS_TIME and r.width_px == 640)
    assert row.n_crops == 5 and row.n_panoramas == 2 and row.r_at_1 == pytest.approx(0.6)
    assert row.r_at_1_ci95 == pytest.approx(wilson_interval(3, 5))
    empty = next(r for r in rows if r.kind == SAME_CAPTURE and r.width_px == 250)
    assert empty.n_crops == 0
    text = table_markdown(rows)
    assert "| cross-time | 640 | default | 5 | 2 | 60.0 (23.1–88.2) |" in text
