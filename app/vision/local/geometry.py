"""Geometric verification of ranked candidates: match a query's local features against each
candidate panorama's inside the heading window the ranking found, fit a robust model, count
inliers, and decide per query which candidates are DECISIVELY verified (the gate).

Matching: RootSIFT dot products, brute force (a query keeps at most ``max_query_keypoints``,
a window ~100-200 of a panorama's 480), nearest neighbours that pass Lowe's ratio test and
are mutual.

Models (``VerifyConfig.model``: ``"essential"``, the default, ``"rotation"``,
``"homography"``), all on bearing vectors, are fitted by `app.vision.local.robust_fit`; a fitted
rotation that is not level counts no inliers, and its yaw is the verified heading.

The gate (:func:`decisive`). A candidate's inlier count is compared with the OTHER candidates'
counts for the same query: nearly all of a query's top-K are wrong places, so their counts
sample what chance gives for THIS query (its size, blur, texture; in a held-out measurement
with a fundamental matrix every candidate of small 250 px queries had 12-26). A candidate is
decisive when its count is at least ``min_inliers`` (an absolute floor: COLMAP's default for a
verified image pair, twice the most any wrong candidate reached on our benchmarks) AND
``z_min`` robust deviations above the others' median, the deviation being
``max(1.4826 MAD, sqrt(median), 1)`` (MAD alone is 0 when the others tie; counts have at least
Poisson spread). When no candidate is decisive the CNN order stands.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from app.vision.local.features import (
    PanoramaLocalFeatures,
    QueryLocalFeatures,
    lonlat_to_bearing,
    rootsift,
)
from app.vision.local.robust_fit import axis_angles_deg, fit_rotation, fit_tangent
from app.vision.local.verify_config import VerifyConfig


@dataclass(frozen=True)
class Verification:
    """One candidate's outcome: ``inliers`` of the fitted model among ``matches`` tentative
    matches, and the yaw / pitch (panorama frame, degrees) of the query's optical axis by the
    model (``None`` unless the candidate has at least ``min_inliers``).

    With fewer than ``min_inliers`` matches the fit is skipped (it could not pass the gate):
    ``fitted`` is False and ``inliers`` is then ``matches``, an upper bound, so that the
    chance level the gate estimates from such candidates is never too low.
    """

    inliers: int
    matches: int
    yaw_deg: float | None = None
    pitch_deg: float | None = None
    fitted: bool = True

    def yaw_correction_deg(self, window_yaw_deg: float) -> float:
        if self.yaw_deg is None:
            return 0.0
        return float((self.yaw_deg - window_yaw_deg + 180.0) % 360.0 - 180.0)


NO_MODEL = Verification(0, 0, fitted=False)


# --- matching ----------------------------------------------------------------------------------


def window_mask(lonlat_deg: np.ndarray, yaw_deg: float, half_width_deg: float) -> np.ndarray:
    """Keypoints whose longitude lies within ``half_width_deg`` of ``yaw_deg`` (circularly)."""
    d = np.abs((np.asarray(lonlat_deg)[:, 0] - yaw_deg + 180.0) % 360.0 - 180.0)
    return d <= half_width_deg


def ratio_matches(
    query_desc: np.ndarray, pano_desc: np.ndarray, ratio: float, mutual: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(query_idx, pano_idx)`` of nearest neighbours that pass Lowe's ratio test.

    Both are unit-norm (RootSIFT): squared distance = 2 - 2 dot.
    """
    if len(query_desc) == 0 or len(pano_desc) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    # cv2.gemm, not numpy's matmul: OpenBLAS's threaded sgemm took 4-8 ms of CPU for this
    # 215 x 167 x 128 product on 2 busy cores (its threads wait for a core), cv2.gemm 0.3 ms.
    sim = cv2.gemm(np.ascontiguousarray(query_desc, dtype=np.float32),
                   np.ascontiguousarray(pano_desc, dtype=np.float32), 1.0, None, 0.0,
                   flags=cv2.GEMM_2_T)  # Nq x Np
    rows = np.arange(len(sim))
    best = np.argmax(sim, axis=1)
    s1 = sim[rows, best]
    sim[rows, best] = -np.inf
    s2 = sim.max(axis=1)
    sim[rows, best] = s1
    d1, d2 = (np.sqrt(np.maximum(2.0 - 2.0 * s, 0.0)) for s in (s1, s2))
    ok = d1 < ratio * d2
    if mutual:
        ok &= np.argmax(sim, axis=0)[best] == rows
    return np.nonzero(ok)[0], best[ok]


def verify_candidate(
    query: QueryLocalFeatures,
    pano: PanoramaLocalFeatures,
    yaw_deg: float,
    config: VerifyConfig | None = None,
) -> Verification:
    """Match ``query`` against ``pano``'s keypoints within yaw ± (fov / 2 + margin) (``yaw_deg``
    from the ranking, panorama frame) and fit ``config.model``."""
    config = config or VerifyConfig()
    if len(query) == 0 or len(pano) == 0:
        return NO_MODEL
    sel = np.nonzero(window_mask(pano.lonlat_deg, yaw_deg, query.fov_deg / 2 + config.margin_deg))[0]
    if len(sel) < 2:
        return NO_MODEL
    pano_desc = rootsift(pano.descriptors[sel])
    qi, pi = ratio_matches(query.descriptors, pano_desc, config.ratio, config.mutual)
    if len(qi) < max(config.min_inliers, 1):
        return Verification(len(qi), len(qi), fitted=False)
    q = query.bearings[qi]
    p = lonlat_to_bearing(pano.lonlat_deg[sel[pi]])
    if config.model == "rotation":
        inl, r = fit_rotation(q, p, config)
    else:
        inl, r = fit_tangent(q, p, yaw_deg, config)
    if r is None:
        return Verification(0, len(qi))
    if inl.sum() < config.min_inliers:  # cannot pass the gate: its heading is never used
        return Verification(int(inl.sum()), len(qi))
    if config.model == "essential":
        # With (almost) no baseline E is degenerate and recoverPose's rotation arbitrary: when
        # one rotation explains most of the inliers (a distant scene, or the same spot),
        # that rotation is the camera's.
        rot_inl, rot = fit_rotation(q[inl], p[inl], config)
        if rot is not None and rot_inl.sum() >= 0.5 * inl.sum():
            r = rot
    yaw, pitch, roll = axis_angles_deg(r)
    if abs(roll) > config.max_roll_deg or abs(pitch) > config.max_pitch_deg:
        return Verification(0, len(qi))
    return Verification(int(inl.sum()), len(qi), float(yaw), float(pitch))


def verify_candidates(
    query: QueryLocalFeatures,
    panos: Sequence[PanoramaLocalFeatures | None],
    yaws_deg: Sequence[float],
    config: VerifyConfig | None = None,
) -> list[Verification | None]:
    """:func:`verify_candidate` for each of a query's top-K; ``None`` where a panorama has no
    local features (e.g. ingested before they existed)."""
    config = config or VerifyConfig()
    return [None if pano is None else verify_candidate(query, pano, float(yaw), config)
            for pano, yaw in zip(panos, yaws_deg)]


# --- the gate ----------------------------------------------------------------------------------


def chance_level(inliers: Sequence[float]) -> tuple[float, float]:
    """(median, robust spread) of inlier counts: spread = max(1.4826 MAD, sqrt(median), 1)."""
    x = np.asarray(inliers, dtype=np.float64)
    if len(x) == 0:
        return 0.0, 1.0
    med = float(np.median(x))
    mad = float(np.median(np.abs(x - med)))
    return med, max(1.4826 * mad, math.sqrt(med), 1.0)


def robust_z(inliers: Sequence[float | None]) -> np.ndarray:
    """Each count's z-score against the OTHER counts' chance level (``chance_level``);
    ``None`` entries (not verified) get NaN and are left out of the others' level."""
    x = np.array([np.nan if v is None else float(v) for v in inliers])
    z = np.full(len(x), np.nan)
    known = np.nonzero(~np.isnan(x))[0]
    for i in known:
        med, spread = chance_level(x[known[known != i]])
        z[i] = (x[i] - med) / spread
    return z


def decisive(inliers: Sequence[float | None], min_inliers: int, z_min: float) -> np.ndarray:
    """Boolean mask: counts >= ``min_inliers`` and >= ``z_min`` spreads above the others'.
    Needs at least two counts (one is no chance level); ``None`` is never decisive."""
    x = np.array([np.nan if v is None else float(v) for v in inliers])
    if np.count_nonzero(~np.isnan(x)) < 2:
        return np.zeros(len(x), bool)
    with np.errstate(invalid="ignore"):
        return (x >= min_inliers) & (robust_z(inliers) >= z_min)


def gated_order(inliers: Sequence[float | None], min_inliers: int, z_min: float) -> list[int]:
    """New order (indices into the ranking's order) of a query's top-K: the decisively verified
    first (most inliers first), then the rest in their order. Nothing decisive: identity."""
    mask = decisive(inliers, min_inliers, z_min)
    verified = sorted(np.nonzero(mask)[0].tolist(), key=lambda i: (-float(inliers[i]), i))
    return verified + [i for i in range(len(mask)) if not mask[i]]


def gate(
    verifications: Sequence[Verification | None], config: VerifyConfig | None = None
) -> tuple[list[int], np.ndarray]:
    """``(order, decisive mask)`` of a query's top-K verifications (see :func:`gated_order`)."""
    config = config or VerifyConfig()
    counts = [None if v is None else v.inliers for v in verifications]
    order = gated_order(counts, config.min_inliers, config.z_min)
    return order, decisive(counts, config.min_inliers, config.z_min)
