"""``bench/calibrate_confidence.py``: refits the confidence model from eval outputs."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from app.eval.report import QueryOutcome, score_method, write_json
from app.vision.ranking.confidence import (
    FEATURES,
    Background,
    ConfidenceModel,
    PresenceModel,
    features,
    probability,
)

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "calibrate_confidence.py"


def _script():
    spec = importlib.util.spec_from_file_location("calibrate_confidence", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _results_json(path: Path, truth: ConfidenceModel, n_queries: int, seed: int) -> Path:
    """Answers of 10 results whose rightness is drawn from ``truth``'s probabilities."""
    rng = np.random.default_rng(seed)
    pano_latlon = np.array([[47.0, 8.0 + 0.01 * i] for i in range(10)])  # ~760 m apart
    outcomes, query_latlon = [], []
    for _ in range(n_queries):
        scores = np.sort(rng.uniform(0.4, 0.9, 10))[::-1]
        feats = features(scores, [False] * 10, [0.0] * 10)
        right = rng.uniform(size=10) < probability(feats, truth)
        order = rng.permutation(10)
        # The query is at Q; a result is right when its panorama is put there too (the others
        # stay on their grid, ~760 m apart and from Q).
        q = np.array([47.5, 8.5])
        latlon = pano_latlon.copy()
        latlon[order[right]] = q
        query_latlon.append(q)
        records = [{"panorama": int(order[i]), "score": float(scores[i]), "confidence": 0.5,
                    "heading_margin": 0.0, "verified": False, "fusion": 0.0,
                    "features": {k: float(v[i]) for k, v in feats.items()}} for i in range(10)]
        outcomes.append((QueryOutcome([int(order[i]) for i in range(10)], None, 1.0, records), latlon))
    # Every query has its own panorama positions: score them one by one, then gather.
    per_query = []
    for (outcome, latlon), q in zip(outcomes, query_latlon):
        r = score_method("default pipeline", [outcome], np.array([q]), [None], latlon, 0.0, 25.0, 10)
        per_query += r.per_query
    r.per_query, r.n_queries = per_query, len(per_query)
    return write_json(path, [r], {"label": "synthetic"})


def test_refits_a_known_model_and_writes_it(tmp_path, monkeypatch, capsys):
    truth = ConfidenceModel(intercept=-3.0, top1=1.0, margin_top1=15.0, margin_other=25.0,
                            lead=5.0, verified=0.0, fusion=0.0)
    files = [_results_json(tmp_path / f"r{k}.json", truth, 600, k) for k in range(2)]
    calib = _script()
    module = tmp_path / "confidence.py"
    module.write_text("x = 1\nDEFAULT_MODEL = ConfidenceModel(\n    intercept=0.0,\n)\ny = 2\n")
    monkeypatch.setattr(calib, "MODULE", module)
    monkeypatch.setattr(calib, "ROOT", tmp_path)
    assert calib.main([str(f) for f in files] + ["--write"]) == 0
    out = capsys.readouterr().out
    assert "12000 results of 1200 queries from 2 files" in out
    assert "5-fold out-of-fold, top-1 results (one per query), 10 bins" in out
    rows = calib.load_rows(files, None, 10)
    fitted = calib.to_model(calib.fit(calib.design(rows), rows["correct"]))
    # The same probabilities as the truth (single coefficients trade off: top1 vs its margin).
    gap = np.abs(probability(rows, fitted) - probability(rows, truth))
    assert gap.mean() < 0.02 and gap.max() < 0.15, (fitted, gap.mean(), gap.max())
    text = module.read_text()
    assert text.startswith("x = 1\nDEFAULT_MODEL = ConfidenceModel(\n    intercept=")
    assert text.endswith("\n)\ny = 2\n") and all(f"{k}=" in text for k in FEATURES)



def test_absent_and_blank_files_make_the_background_and_the_presence_fit(tmp_path, monkeypatch, capsys):
    """--absent: the first results' scores make the background; --blank rows join the absent
    class only; --write-presence writes both into the module."""
    truth = ConfidenceModel(intercept=-3.0, top1=1.0, margin_top1=15.0, margin_other=25.0,
                            lead=5.0, verified=0.0, fusion=0.0)
    present = _results_json(tmp_path / "present.json", truth, 300, 0)
    calib = _script()
    absent = _all_wrong(tmp_path / "absent.json", 300, low=0.4, high=0.7, seed=1)
    blank = _all_wrong(tmp_path / "blank.json", 60, low=0.2, high=0.35, seed=2)
    module = tmp_path / "confidence.py"
    module.write_text("DEFAULT_BACKGROUND = Background(median=0.0,\n    spread=1.0)\n"
                      "DEFAULT_PRESENCE = PresenceModel(intercept=0.0)\n")
    monkeypatch.setattr(calib, "MODULE", module)
    assert calib.main([str(present), "--absent", str(absent), "--blank", str(blank),
                       "--write-presence"]) == 0
    out = capsys.readouterr().out
    absent_best = calib.load_rows([absent], None, 10)
    median = float(np.median(absent_best["score"][absent_best["rank"] == 0]))
    assert f"background: median {median:.4f}" in out
    text = module.read_text()
    assert f"DEFAULT_BACKGROUND = Background(median={median:.4f}," in text
    presence = eval(text.split("DEFAULT_PRESENCE = ")[1].strip(), {"PresenceModel": PresenceModel})
    # Present best scores (the highest of 10 in 0.4-0.9) stand above the absent ones (of 10 in
    # 0.4-0.7), the blank frames' far below: the fit tells them apart.
    background = Background.from_scores(absent_best["score"][absent_best["rank"] == 0], "test")
    for path, lo, hi in ((present, 0.8, 1.0), (blank, 0.0, 0.05)):
        rows = calib.load_rows([path], None, 10)
        z = background.standing(rows["score"][rows["rank"] == 0])
        assert lo <= presence.probability(z, 0.5).mean() <= hi, path.name
    assert "blank files: first-result confidence with presence" in out
    with pytest.raises(SystemExit):
        calib.main([str(present), "--blank", str(blank)])  # --blank needs --absent


def _all_wrong(path: Path, n_queries: int, low: float, high: float, seed: int) -> Path:
    """Answers of 10 results, every one wrong (an absent place), scores in [low, high]."""
    rng = np.random.default_rng(seed)
    pano_latlon = np.array([[47.0, 8.0 + 0.01 * i] for i in range(10)])
    outcomes = []
    for _ in range(n_queries):
        scores = np.sort(rng.uniform(low, high, 10))[::-1]
        feats = features(scores, [False] * 10, [0.0] * 10)
        records = [{"panorama": i, "score": float(scores[i]), "confidence": 0.5,
                    "heading_margin": 0.0, "verified": False, "fusion": 0.0,
                    "features": {k: float(v[i]) for k, v in feats.items()}} for i in range(10)]
        outcomes.append(QueryOutcome(list(range(10)), None, 1.0, records))
    far = np.array([[10.0, 10.0]] * n_queries)  # far from every panorama: all wrong
    r = score_method("default pipeline", outcomes, far, [None] * n_queries, pano_latlon, 0.0, 25.0, 10)
    return write_json(path, [r], {"label": "synthetic absent"})
