"""One evaluation row's ranking (`Ranker`): brute-force candidate retrieval over all the
windows of the dataset (`WindowMatrix`), then the service's own ranking stages; and the
per-result records that the confidence calibration fits on (`result_records`)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from app.eval.methods import LocalPass, MethodSpec, SlidingPass
from app.index.vectors import to_search_space
from app.services.model import VisionModel
from app.vision.learned_whitening import LearnedWhitening
from app.vision.query import QueryFeatures
from app.vision.ranking import confidence
from app.vision.ranking.candidates import RankedCandidate, candidate_from
from app.vision.ranking.fusion import fusion_radius_from_positions
from app.vision.whitening import PCAWhitening
from app.vision.windows import WindowSet, nearest_fov


class WindowMatrix:
    """All windows of a database in one matrix, for brute-force candidate retrieval."""

    def __init__(self, sets: list[WindowSet]):
        self.sets = sets
        self.matrix = np.concatenate([s.descriptors for s in sets]).astype(np.float32)
        self.pano_of_row = np.concatenate([np.full(len(s), i) for i, s in enumerate(sets)])
        self.n_panos = len(sets)


def result_records(ranked: list[RankedCandidate], n: int = 10) -> list[dict]:
    """The per-result records of an answer's first ``n`` results (``QueryOutcome.results``),
    with the confidence model's features: what ``bench/calibrate_confidence.py`` fits on."""
    verified = [r.stages.get("verified", 0.0) == 1.0 for r in ranked]
    fusion = [r.stages.get("fusion", 0.0) for r in ranked]
    feats = confidence.features([r.score for r in ranked], verified, fusion)
    return [
        {"panorama": int(r.key), "score": round(r.score, 6), "confidence": round(r.confidence, 6),
         "heading_margin": round(r.heading_margin, 6), "verified": verified[i],
         "fusion": round(fusion[i], 6),
         "features": {k: round(float(v[i]), 6) for k, v in feats.items()}}
        for i, r in enumerate(ranked[:n])
    ]


class Ranker:
    """One row's ranking: brute-force candidate retrieval over all windows (numpy), then
    ``app.vision.ranking.localize.rank_candidates`` on the best ``max_n + rerank_k + 10`` panoramas by
    best-window score, as the service ranks its FAISS hits (``top_n x 3``, at least
    ``rerank_k``): the later stages may re-order those only.

    Stage a of localize sorts by best-window score and the later stages re-order only the top
    ``rerank_k`` (``verify_k``), so ranking the best ``max_n + max(rerank_k, verify_k) + 10``
    panoramas by that same score gives the same top ``max_n`` as ranking them all.

    With ``pano_latlon`` the candidates carry their positions (the fusion stage), and the
    fusion radius follows the dataset's spacing as the service's follows its database's.
    """

    def __init__(self, model: VisionModel, spec: MethodSpec, sets: list[WindowSet],
                 sliding: SlidingPass | None, images: list[np.ndarray],
                 pano_headings_deg: list[float | None], whitening: PCAWhitening | None = None,
                 local: LocalPass | None = None, pano_latlon: np.ndarray | None = None,
                 learned_whitening: LearnedWhitening | None = None):
        self.model = model
        #: The row's learned whitening (blended into the window stage), fitted without the
        #: query's left-out panoramas by the caller.
        self.learned_whitening = learned_whitening
        self.spec = spec
        if pano_latlon is not None and spec.rank_options.neighbour_fusion:
            self.spec = replace(spec, rank_options=replace(
                spec.rank_options,
                fusion_radius_m=fusion_radius_from_positions(pano_latlon[:, 0], pano_latlon[:, 1])))
        self.whitening = whitening
        self.candidates = [
            candidate_from(
                i, ws, self.to_search_space,
                band=sliding.features[i] if sliding is not None else None,
                local_features=None if local is None else local.features[i],
                position=None if pano_latlon is None else (pano_latlon[i, 0], pano_latlon[i, 1]),
                pano_heading_deg=pano_headings_deg[i], load_image=(lambda im=images[i]: im),
            )
            for i, ws in enumerate(sets)
        ]
        self.sets = [c.windows for c in self.candidates]  # in the search space
        self.matrix = WindowMatrix(self.sets)
        self._fovs = np.unique(np.concatenate([s.fov_deg for s in self.sets]))

    def to_search_space(self, X: np.ndarray) -> np.ndarray:
        """Raw descriptors -> the space this row's windows are compared in (its whitening's,
        if any): the index's own mapping (`app.index.vectors.to_search_space`)."""
        return to_search_space(X, self.whitening)

    def _window_mask(self, query: QueryFeatures) -> np.ndarray | None:
        """Only the windows that localize scores compete (`RankOptions.scoring_fov_deg`)."""
        fov_deg = self.spec.rank_options.scoring_fov_deg(query)
        if fov_deg is None or len(self._fovs) < 2:
            return None
        nearest = nearest_fov(self._fovs, fov_deg)
        return np.concatenate([s.fov_deg == nearest for s in self.sets])

    def rank(self, query: QueryFeatures, max_n: int, exclude: frozenset[int] = frozenset()
             ) -> tuple[list[int], float | None]:
        """-> (panorama indices best first, at most ``max_n``; compass heading of the first).

        ``exclude``: panoramas left out of the database for this query (never candidates)."""
        ranked = self.rank_results(query, max_n, exclude)
        return [int(r.key) for r in ranked], (ranked[0].heading_deg if ranked else None)

    def rank_results(self, query: QueryFeatures, max_n: int,
                     exclude: frozenset[int] = frozenset()) -> list[RankedCandidate]:
        """The first ``max_n`` ranked results (keys = panorama indices), ``exclude`` left out."""
        query = replace(query, search_descriptor=self.to_search_space(query.descriptor[None])[0])
        q = np.asarray(query.window_descriptor, dtype=np.float32)
        scores = self.matrix.matrix @ q
        mask = self._window_mask(query)
        if mask is not None:
            scores = np.where(mask, scores, -np.inf)
        best = np.full(self.matrix.n_panos, -np.inf, dtype=np.float32)
        np.maximum.at(best, self.matrix.pano_of_row, scores)
        opts = self.spec.rank_options
        order = np.argsort(-best, kind="stable")
        if exclude:
            order = order[~np.isin(order, list(exclude))]
        top = order[:max_n + max(opts.rerank_k, opts.verify_k) + 10]
        ranked = self.model.rank(query, [self.candidates[i] for i in top], self.spec.rank_options,
                                 learned_whitening=self.learned_whitening)
        return ranked[:max_n]
