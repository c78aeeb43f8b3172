"""Where a query may be and what its answer's positions are: the GPS prior (`GpsPrior`,
`ids_within`) and ranked panoramas grouped into positions (`group_positions`: panoramas
closer than ``position_merge_m`` are one position, scored by its best)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.common.geo import EARTH_RADIUS_M, haversine_m
from app.models import Panorama, PanoramaStatus
from app.vision.ranking.candidates import RankedCandidate


@dataclass(frozen=True)
class GpsPrior:
    lat: float
    lon: float
    radius_m: float


def ids_within(session: Session, prior: GpsPrior) -> set[int]:
    """Ready panoramas within ``prior.radius_m`` of the prior (bounding box in SQL, then
    haversine)."""
    dlat = math.degrees(prior.radius_m / EARTH_RADIUS_M)
    query = select(Panorama.id, Panorama.lat, Panorama.lon).where(
        Panorama.status == PanoramaStatus.READY.value,
        Panorama.lat >= prior.lat - dlat,
        Panorama.lat <= prior.lat + dlat,
    )
    cos_lat = math.cos(math.radians(prior.lat))
    if cos_lat > 1e-6:
        dlon = math.degrees(prior.radius_m / (EARTH_RADIUS_M * cos_lat))
        if dlon < 180:
            lo, hi = prior.lon - dlon, prior.lon + dlon
            # A box crossing the antimeridian is left unrestricted in longitude (rare; the
            # haversine below is exact anyway).
            if lo >= -180 and hi <= 180:
                query = query.where(Panorama.lon >= lo, Panorama.lon <= hi)
    rows = session.execute(query).all()
    lats = np.array([lat for _, lat, _ in rows], dtype=float)
    lons = np.array([lon for _, _, lon in rows], dtype=float)
    inside = haversine_m(prior.lat, prior.lon, lats, lons) <= prior.radius_m
    return {int(pid) for (pid, _, _), keep in zip(rows, inside) if keep}


@dataclass
class Position:
    best: RankedCandidate
    panorama: Panorama
    members: list[int]


def group_positions(ranked: list[RankedCandidate], rows: dict[int, Panorama], merge_m: float) -> list[Position]:
    """Best-first ranked panoramas -> best-first positions: a panorama within ``merge_m`` of
    an earlier (better) position's best panorama joins it."""
    positions: list[Position] = []
    lats: list[float] = []  # of each position's best panorama
    lons: list[float] = []
    for result in ranked:
        row = rows.get(int(result.key))
        if row is None:  # deleted while we searched
            continue
        distances_m = haversine_m(row.lat, row.lon, np.array(lats), np.array(lons))
        near = np.flatnonzero(distances_m < merge_m)
        if len(near):
            positions[near[0]].members.append(row.id)
        else:
            positions.append(Position(best=result, panorama=row, members=[row.id]))
            lats.append(row.lat)
            lons.append(row.lon)
    return positions
