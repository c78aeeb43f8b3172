"""The service's ranking after the search (`VisionModel.rank`), fed by the exact or the
compact search's list: over real candidates and synthetic look-alikes."""

from __future__ import annotations

import numpy as np

from . import SERVICE_TOP_N
from .data import RealData, SyntheticPanoramas
from .truth import correct, leave_out


class PipelineRanker:
    """The service's ranking after the search (`VisionModel.rank` with `Settings()`'s stages:
    spatial re-scoring, geometric verification, neighbour fusion) over real and synthetic
    candidates, built as `app.services.search` builds them. A synthetic candidate is its base
    panorama turned by its shift: windows as `SyntheticPanoramas` makes them, band rolled by
    as many columns with noise like the windows' (sigma x the per-channel spread), the base's
    local features with their keypoint positions shuffled (its SIFT descriptors match like its
    base's, the geometry does not fit: a look-alike, not the same place), no position (fusion
    neither counts it nor lets it count). Real candidates carry their manifest positions; the
    fusion radius follows their spacing (`app.services.spacing`'s rule)."""

    def __init__(self, real: RealData, syn: SyntheticPanoramas, sigma: float):
        from dataclasses import replace

        from app.core.config import Settings
        from app.services.model import VisionModel
        from app.storage import DescriptorStore
        from app.vision.ranking.fusion import fusion_radius_from_positions

        self.settings = Settings(data_dir=real.descriptors_dir.parent)
        self.model = VisionModel.from_settings(self.settings)
        self.real = real
        self.syn = syn
        store = DescriptorStore(self.settings.data_dir)
        self.stored = [store.load(i) for i in range(len(real.names))]
        bands = np.stack([s.band for s in self.stored])
        self.band_spread = bands.std(axis=(0, 2, 3)).astype(np.float32)[:, None, None]
        # Band columns per window column (the synthetic shift turns the band as many).
        self.band_cols_per_shift = bands.shape[3] // min(len(b) for b in syn.blocks)
        self.sigma = sigma
        self.meta = self.stored[0].windows
        self.options = self.model.rank_options
        if self.options.neighbour_fusion:
            self.options = replace(self.options, fusion_radius_m=fusion_radius_from_positions(
                real.lat.tolist(), real.lon.tolist()))

    def candidate(self, pid: int):
        from dataclasses import replace

        from app.vision.local.features import PanoramaLocalFeatures
        from app.vision.ranking.candidates import candidate_from
        from app.vision.windows import WindowSet

        syn = self.syn
        base, shift = int(syn.base[pid]), int(syn.shift[pid])
        stored = self.stored[base]
        w = self.meta
        windows = WindowSet(syn.windows(np.array([pid]))[0], w.yaw_deg, w.fov_deg, w.width_cells,
                            w.start_cell)
        # The synthetic windows are the index's vectors already (no whitening here).
        if pid < syn.n_real:
            return candidate_from(pid, windows, None, band=stored,
                                  local_features=stored.local_features,
                                  position=(self.real.lat[pid], self.real.lon[pid]))
        rng = np.random.default_rng(pid)
        band = np.roll(stored.band, -shift * self.band_cols_per_shift, axis=2)
        band = band + self.sigma * self.band_spread * rng.standard_normal(band.shape, np.float32)
        local = stored.local_features
        if local is not None:
            local = PanoramaLocalFeatures(local.lonlat_deg[rng.permutation(len(local))],
                                          local.descriptors)
        return candidate_from(pid, windows, None, band=replace(stored, band=band),
                              local_features=local)

    def top1(self, query, hits: list[int]) -> int | None:
        if not hits:
            return None
        ranked = self.model.rank(query, [self.candidate(p) for p in hits], self.options)
        return int(ranked[0].key)



def pipeline_scores(real, ranker, sel, src, feats, lists) -> tuple[dict, list]:
    """The service's ranking fed by ``lists`` (one search answer per query, leave-outs dropped,
    its top 15): R@1 and "right answer in the top 15" per benchmark, and per query
    ``[query, benchmark, top-1, right]``."""
    hit: dict[str, list] = {"sanity": [], "cross": []}
    inside: dict[str, list] = {"sanity": [], "cross": []}
    per_query = []
    for qi, s, hits in zip(sel, src, lists):
        drop = leave_out(real, int(s))
        hits = [p for p in hits if p not in drop][:SERVICE_TOP_N]
        top1 = ranker.top1(feats[qi], hits)
        ok = correct(real, int(s), top1)
        bench = "cross" if real.series[s] else "sanity"
        hit[bench].append(ok)
        inside[bench].append(any(correct(real, int(s), p) for p in hits))
        per_query.append([int(qi), bench, top1, bool(ok)])
    out = {}
    for bench in hit:
        out[f"pipeline_R@1_{bench}"] = float(np.mean(hit[bench])) if hit[bench] else None
        out[f"right_in_top15_{bench}"] = float(np.mean(inside[bench])) if inside[bench] else None
    return out, per_query
