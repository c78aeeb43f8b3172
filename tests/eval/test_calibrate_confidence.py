"""``bench/calibrate_confidence.py``: refits the confidence model from eval outputs."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from app.eval.report import QueryOutcome, score_method, write_json
from app.vision.confidence import FEATURES, ConfidenceModel, features, probability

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

