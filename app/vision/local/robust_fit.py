"""Robust fits of a camera rotation to matched bearing vectors, for the geometric
verification (`app.vision.local.geometry` matches, these fit, its gate decides).

Models (``VerifyConfig.model``), all on bearing vectors (query: pinhole of its FOV; panorama:
lon/lat; see ``app.vision.local.features``):

- ``"essential"`` (default): both sets on the tangent plane of the panorama at the window's
  yaw, ``cv2.findEssentialMat`` with USAC_MAGSAC: any rigid motion, i.e. a query taken metres
  away. Its rotation comes from ``recoverPose``, or, when one rotation explains most inliers
  (the same spot or a distant scene, where E is degenerate), from that rotation.
- ``"rotation"``: the camera at the panorama's centre, ``p = R q``; RANSAC over 2-point
  rotations (Kabsch), inlier = angle(R q, p) < ``threshold_deg``. Cleanest chance level, but
  blind to parallax (a 5 m baseline moves a point 20 m away by 14°).
- ``"homography"``: ``cv2.findHomography`` (USAC_MAGSAC) on the same tangent-plane coordinates.

A fitted rotation that is not level (roll over ``max_roll_deg``, pitch over ``max_pitch_deg``)
counts no inliers: photos are taken level, and a chance model is usually not. The rotation
gives the yaw of the query's optical axis in the panorama: the verified heading.
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

from app.vision.local.verify_config import VerifyConfig

logger = logging.getLogger(__name__)


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotations ``R`` minimising sum |R a_i - b_i|², batched: a, b ``(..., n, 3)``."""
    m = np.swapaxes(b, -1, -2) @ a  # (..., 3, 3) = sum b a^T
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    fix = np.ones(u.shape[:-2] + (3,))
    fix[..., 2] = d
    return (u * fix[..., None, :]) @ vt


def axis_angles_deg(r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(yaw, pitch, roll) in degrees of camera-to-panorama rotations ``(..., 3, 3)``: the
    optical axis ``R e_z`` looks at (yaw, pitch); roll is the tilt of ``R e_x`` out of the
    horizontal plane."""
    z = r[..., :, 2]
    x = r[..., :, 0]
    yaw = np.degrees(np.arctan2(z[..., 0], z[..., 2]))
    pitch = np.degrees(np.arcsin(np.clip(z[..., 1], -1, 1)))
    roll = np.degrees(np.arcsin(np.clip(x[..., 1], -1, 1)))
    return yaw, pitch, roll


def fit_rotation(
    q: np.ndarray, p: np.ndarray, config: VerifyConfig
) -> tuple[np.ndarray, np.ndarray | None]:
    """RANSAC rotation ``p = R q`` over unit bearings ``(M, 3)``: (inlier mask, R or None)."""
    m = len(q)
    if m < 3:
        return np.zeros(m, bool), None
    rng = np.random.default_rng(config.seed)
    n = config.n_hypotheses
    i = rng.integers(0, m, n)
    j = (i + rng.integers(1, m, n)) % m  # j != i
    a = np.stack([q[i], q[j], np.cross(q[i], q[j])], axis=1)  # n x 3 x 3
    b = np.stack([p[i], p[j], np.cross(p[i], p[j])], axis=1)
    rots = _kabsch(a, b)
    _, pitch, roll = axis_angles_deg(rots)
    level = (np.abs(roll) <= config.max_roll_deg) & (np.abs(pitch) <= config.max_pitch_deg)
    if not level.any():
        return np.zeros(m, bool), None
    rots = rots[level]
    cos_t = math.cos(math.radians(config.threshold_deg))
    dots = np.einsum("hmi,mi->hm", q @ np.swapaxes(rots, 1, 2), p)  # (R q) . p per hypothesis
    counts = (dots > cos_t).sum(axis=1)
    best = rots[int(np.argmax(counts))]
    inl = (p * (q @ best.T)).sum(axis=1) > cos_t
    for _ in range(2):  # least-squares refit on the inliers, then recount
        if inl.sum() < 3:
            break
        best = _kabsch(q[inl][None], p[inl][None])[0]
        inl = (p * (q @ best.T)).sum(axis=1) > cos_t
    return inl, best


def _tangent(bearings: np.ndarray, yaw_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Bearings rotated by -yaw about the vertical, as tangent-plane coords ``(x/z, y/z)``;
    also the mask of those in front (z > 0.1)."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    x = c * bearings[:, 0] - s * bearings[:, 2]
    z = s * bearings[:, 0] + c * bearings[:, 2]
    front = z > 0.1
    zz = np.where(front, z, 1.0)
    return np.stack([x / zz, bearings[:, 1] / zz], axis=1), front


def _nearest_rotation(h: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(h)
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = u @ np.diag([1, 1, -1]) @ vt
    return r


def fit_tangent(
    q: np.ndarray, p: np.ndarray, yaw_deg: float, config: VerifyConfig
) -> tuple[np.ndarray, np.ndarray | None]:
    """Homography or essential matrix in the tangent plane at ``yaw_deg``: (inlier mask,
    camera-to-panorama rotation in the PANORAMA frame, or None)."""
    m = len(q)
    qt, qf = _tangent(q, 0.0)
    pt, pf = _tangent(p, yaw_deg)
    ok = qf & pf
    inliers = np.zeros(m, bool)
    need = 4 if config.model == "homography" else 5
    if ok.sum() < need + 1:
        return inliers, None
    a = np.ascontiguousarray(qt[ok], dtype=np.float64)
    b = np.ascontiguousarray(pt[ok], dtype=np.float64)
    thr = math.tan(math.radians(config.threshold_deg))
    try:
        if config.model == "homography":
            h, mask = cv2.findHomography(a, b, cv2.USAC_MAGSAC, thr, maxIters=config.max_iters,
                                         confidence=0.999)
            if h is None or mask is None:
                return inliers, None
            r_tan = _nearest_rotation(h / np.cbrt(np.linalg.det(h)) if np.linalg.det(h) != 0 else h)
        else:
            e, mask = cv2.findEssentialMat(a, b, np.eye(3), method=cv2.USAC_MAGSAC, prob=0.999,
                                           threshold=thr, maxIters=config.max_iters)
            if e is None or mask is None or e.shape[0] < 3:
                return inliers, None
            e = e[:3]  # some methods stack several solutions
            _, r_tan, _, _ = cv2.recoverPose(e, a, b, np.eye(3), mask=mask.copy())
    except cv2.error as exc:  # degenerate sample sets
        logger.debug("robust fit failed: %s", exc)
        return inliers, None
    inliers[np.nonzero(ok)[0]] = mask.ravel().astype(bool)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    turn = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # tangent frame -> panorama frame
    return inliers, turn @ r_tan
