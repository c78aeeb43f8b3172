"""Robust fits on synthetic bearings: the rotation model among outliers and its level check,
and the essential matrix where a rotation cannot explain the parallax."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.vision.local.features import lonlat_to_bearing
from app.vision.local.robust_fit import axis_angles_deg, fit_rotation, fit_tangent
from app.vision.local.verify_config import VerifyConfig


def _rotation(yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """Camera-to-panorama rotation: roll about z, tilt up by pitch, then turn right by yaw."""
    y, p, r = (math.radians(a) for a in (yaw_deg, pitch_deg, roll_deg))
    ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    rx = np.array([[1, 0, 0], [0, math.cos(p), math.sin(p)], [0, -math.sin(p), math.cos(p)]])
    rz = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
    return ry @ rx @ rz


def _camera_rays(n: int, rng: np.random.Generator, half_fov_deg: float = 35.0) -> np.ndarray:
    t = math.tan(math.radians(half_fov_deg))
    rays = np.column_stack([rng.uniform(-t, t, n), rng.uniform(-0.75 * t, 0.75 * t, n), np.ones(n)])
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def test_axis_angles_of_a_known_rotation():
    yaw, pitch, roll = axis_angles_deg(_rotation(40.0, 8.0, 3.0))
    assert (float(yaw), float(pitch), float(roll)) == pytest.approx((40.0, 8.0, 3.0), abs=0.2)


def test_rotation_ransac_recovers_the_rotation_among_outliers():
    rng = np.random.default_rng(0)
    q = _camera_rays(60, rng)
    r_true = _rotation(-120.0, 6.0, 1.0)
    p = q @ r_true.T
    p[:20] = lonlat_to_bearing(np.column_stack([rng.uniform(-180, 180, 20), rng.uniform(-40, 40, 20)]))
    inl, r = fit_rotation(q, p, VerifyConfig(model="rotation"))
    assert inl[20:].all() and inl[:20].sum() <= 1
    assert float(axis_angles_deg(r)[0]) == pytest.approx(-120.0, abs=0.05)


def test_rotation_ransac_rejects_rotations_that_are_not_level():
    rng = np.random.default_rng(1)
    q = _camera_rays(40, rng)
    inl, r = fit_rotation(q, q @ _rotation(10.0, 0.0, 60.0).T, VerifyConfig(model="rotation"))
    assert r is None or inl.sum() < 5


def test_essential_verifies_a_query_taken_metres_away_where_a_rotation_cannot():
    # Points 3-10 m in front; the query camera 1.5 m to the right of the panorama's centre,
    # turned 30° right: parallax of several degrees, a rigid motion.
    rng = np.random.default_rng(2)
    r_true = _rotation(30.0, 4.0)
    centre = np.array([1.5, 0.0, 0.0])
    q = _camera_rays(80, rng, 40.0)
    world = centre + (q * rng.uniform(3.0, 10.0, (80, 1))) @ r_true.T
    p = world / np.linalg.norm(world, axis=1, keepdims=True)
    config = VerifyConfig()
    inl_e, r_e = fit_tangent(q, p, 25.0, config)
    inl_r, _ = fit_rotation(q, p, VerifyConfig(model="rotation"))
    assert inl_e.sum() >= 75
    assert inl_r.sum() < inl_e.sum() / 2
    assert float(axis_angles_deg(r_e)[0]) == pytest.approx(30.0, abs=1.0)
