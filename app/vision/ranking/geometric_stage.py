"""Stage b2 of the ranking (`app.vision.ranking.localize`): geometric verification of the top
``verify_k`` candidates by their local features (`app.vision.local.geometry`: matching, robust fit,
the gate), and the score scale of a decisively verified candidate."""

from __future__ import annotations

from app.vision import heading
from app.vision.local import geometry
from app.vision.query import QueryFeatures
from app.vision.ranking.candidates import RankOptions, WorkingCandidate


def verified_score(inliers: float) -> float:
    """The score of a decisively verified candidate: ``1 + inliers / (inliers + 50)``, in
    (1, 2), above every cosine, and more inliers score higher."""
    return 1.0 + float(inliers) / (float(inliers) + 50.0)


def geometric_verify_stage(
    work: list[WorkingCandidate], query: QueryFeatures, options: RankOptions
) -> list[WorkingCandidate]:
    """Stage b2: verify the top ``verify_k`` geometrically and move the decisive ones first
    (see `app.vision.ranking.localize`'s docstring)."""
    top = work[: options.verify_k]
    if query.local is None or not any(w.candidate.local_features is not None for w in top):
        return work
    config = options.verify_config
    verifications = geometry.verify_candidates(
        query.local, [w.candidate.local_features for w in top], [w.yaw_deg for w in top], config
    )
    order, decisive = geometry.gate(verifications, config)
    for w, v, d in zip(top, verifications, decisive):
        if v is None:  # no local features (e.g. stored before they existed)
            continue
        w.stages["inliers"] = float(v.inliers)
        w.stages["verified"] = 1.0 if d else 0.0
        if v.yaw_deg is not None:
            w.stages["verified_yaw_deg"] = float(v.yaw_deg)
        if d and v.yaw_deg is not None:
            w.yaw_deg = float(heading.wrap_deg(v.yaw_deg))
            w.score = verified_score(v.inliers)
    return [top[i] for i in order] + work[options.verify_k :]
