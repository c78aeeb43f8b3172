"""Distances on the Earth, for the GPS prior, grouping positions and the evaluation's
Recall@N: one haversine for the whole code base.

A sphere of the WGS84 mean radius: within 0.5 % of the ellipsoid's distances, far below the
accuracy of a panorama's GPS tag.
"""

from __future__ import annotations

import numpy as np

#: WGS84 mean Earth radius (metres).
EARTH_RADIUS_M = 6_371_008.8


def haversine_m(lat1, lon1, lat2, lon2):
    """Great-circle distance in metres between points given in degrees; numpy-broadcasting
    (scalars in, a numpy float out)."""
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dp, dl = p2 - p1, np.radians(np.asarray(lon2) - np.asarray(lon1))
    a = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    # Rounding can push ``a`` a hair outside [0, 1] for antipodal or identical points.
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))
