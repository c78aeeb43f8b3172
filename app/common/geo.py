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


def median_nearest_neighbour_m(lat, lon, cap_m: float, max_points: int = 500, seed: int = 0) -> float | None:
    """Median over panoramas of the distance (metres) to the nearest OTHER one, each distance
    capped at ``cap_m`` (so the median is exact when below ``cap_m``, else ``cap_m``); None
    for fewer than two panoramas. Above ``max_points`` panoramas the median is over a fixed
    random sample of that many (a statistic of the spacing; each still against all).

    Only the panoramas within ``cap_m`` in latitude (a sorted slice), then in longitude, are
    measured: 10k panoramas take a few ms, all on one east-west street ~50 ms."""
    lat, lon = np.asarray(lat, dtype=float), np.asarray(lon, dtype=float)
    n = len(lat)
    if n < 2:
        return None
    rows = np.arange(n)
    if n > max_points:
        rows = np.random.default_rng(seed).choice(n, max_points, replace=False)
    cap_deg = np.degrees(cap_m / EARTH_RADIUS_M)
    by_lat = np.argsort(lat, kind="stable")
    sorted_lat = lat[by_lat]
    lo = np.searchsorted(sorted_lat, lat[rows] - cap_deg, side="left")
    hi = np.searchsorted(sorted_lat, lat[rows] + cap_deg, side="right")
    # A metre of longitude is shortest on the box's poleward edge: no close pair is lost.
    cos_edge = np.cos(np.radians(np.minimum(np.abs(lat[rows]) + cap_deg, 90.0)))
    nearest = np.full(len(rows), float(cap_m))
    for k, i in enumerate(rows):
        near = by_lat[lo[k] : hi[k]]
        near = near[near != i]
        dlon = np.abs((lon[near] - lon[i] + 180.0) % 360.0 - 180.0)
        near = near[dlon * cos_edge[k] <= cap_deg]
        if len(near):
            nearest[k] = min(float(cap_m), float(haversine_m(lat[i], lon[i], lat[near], lon[near]).min()))
    return float(np.median(nearest))


def neighbours_within(lat, lon, radius_m: float) -> list[list[tuple[int, float]]]:
    """For each point ``i`` (degrees), the OTHER points within ``radius_m``: ``(j,
    distance_m)`` nearest first (ties by index). Only the points within the radius in
    latitude (a sorted slice) are measured."""
    lat, lon = np.asarray(lat, dtype=float), np.asarray(lon, dtype=float)
    by_lat = np.argsort(lat, kind="stable")
    sorted_lat = lat[by_lat]
    dlat_deg = np.degrees(radius_m / EARTH_RADIUS_M)
    out: list[list[tuple[int, float]]] = []
    for i in range(len(lat)):
        lo = np.searchsorted(sorted_lat, lat[i] - dlat_deg, side="left")
        hi = np.searchsorted(sorted_lat, lat[i] + dlat_deg, side="right")
        near = by_lat[lo:hi]
        near = near[near != i]
        d = haversine_m(lat[i], lon[i], lat[near], lon[near])
        keep = d <= radius_m
        out.append(sorted(((int(j), float(dj)) for j, dj in zip(near[keep], d[keep])),
                          key=lambda t: (t[1], t[0])))
    return out
