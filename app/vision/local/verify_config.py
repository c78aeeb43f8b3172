"""`VerifyConfig`: how the geometric verification matches, fits and gates (`geometry` uses it,
`robust_fit` fits with it; both import it from here, so neither imports the other for it).
``MODELS``: the robust models ``VerifyConfig.model`` may name (`robust_fit`'s docstring)."""

from __future__ import annotations

from dataclasses import dataclass

MODELS = ("rotation", "homography", "essential")


@dataclass(frozen=True)
class VerifyConfig:
    """How candidates are verified (see `app.vision.local.geometry`'s module docstring)."""

    model: str = "essential"
    #: Lowe's ratio test on descriptor distances (Lowe's own value).
    ratio: float = 0.8
    #: Panorama keypoints within yaw ± (fov / 2 + margin_deg) are matched.
    margin_deg: float = 20.0
    #: Inlier threshold, degrees of angle between bearings (tangent-plane models: its tangent).
    threshold_deg: float = 1.0
    max_roll_deg: float = 15.0
    max_pitch_deg: float = 35.0
    #: RANSAC hypotheses of the rotation model (also used for the essential's heading).
    n_hypotheses: int = 256
    #: Keep only mutual nearest neighbours (on top of the ratio test): with ratio 0.8 this
    #: halved the most inliers a wrong candidate reached (14 -> 7 on the cross-capture set).
    mutual: bool = True
    #: Iterations of cv2's robust estimators; the seed of the rotation model's RANSAC.
    max_iters: int = 1000
    seed: int = 0
    #: The gate: absolute floor of inliers, and robust z-score over the other candidates.
    min_inliers: int = 15
    z_min: float = 3.0

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"unknown verification model {self.model!r}; valid: {', '.join(MODELS)}")
        if not 0 < self.ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        if self.threshold_deg <= 0 or self.n_hypotheses < 1 or self.min_inliers < 0:
            raise ValueError(
                f"threshold_deg > 0, n_hypotheses >= 1 and min_inliers >= 0 needed, got "
                f"{self.threshold_deg}, {self.n_hypotheses}, {self.min_inliers}"
            )
