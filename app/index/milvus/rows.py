"""Pure helpers of the Milvus backend: a panorama's windows as collection rows (the schema is
`milvus.client`'s), their FOV layout, write batches, and the lat/lon box of a GPS prior."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np

from app.index.backend import FOV_KEY_DECIMALS, fov_groups, labels_for

#: A panorama's windows per FOV: ``((fov_key_deg, n_windows), ...)``, FOV ascending.
Layout = tuple[tuple[float, int], ...]
#: One upsert carries about this many bytes of vectors (well under gRPC's 64 MB message).
_BATCH_BYTES = 8 << 20
_LAYOUTS: dict[Layout, Layout] = {}  # interned: every panorama of one window config shares one


def layout_of(fov_deg: np.ndarray) -> Layout:
    layout = tuple((key, len(rows)) for key, rows in sorted(fov_groups(fov_deg).items()))
    return _LAYOUTS.setdefault(layout, layout)


def panorama_rows(pid: int, x: np.ndarray, fov_deg: np.ndarray,
                  position: tuple[float, float] | None) -> list[dict[str, Any]]:
    """The rows of one panorama's windows ``x (N, dim)`` of FOVs ``fov_deg (N,)``; a panorama
    without a known position is stored at (0, 0) (its box is then never used: `box_expr`)."""
    lat, lon = position if position is not None else (0.0, 0.0)
    keys = np.round(np.asarray(fov_deg, dtype=np.float64), FOV_KEY_DECIMALS)  # as `fov_key`
    cdeg = np.rint(keys * 100).astype(np.int64).tolist()
    pks = labels_for(pid, len(x)).tolist()
    n = len(x)
    return [{"pk": pks[w], "panorama_id": pid, "window": w, "n_windows": n, "fov_cdeg": cdeg[w],
             "lat": float(lat), "lon": float(lon), "vector": x[w]} for w in range(n)]


def row_batches(panoramas: Iterable[list[dict[str, Any]]], dim: int) -> Iterator[list[dict[str, Any]]]:
    """Whole panoramas' rows grouped into upserts of about `_BATCH_BYTES` of vectors."""
    per_batch = max(1, _BATCH_BYTES // (4 * dim))
    batch: list[dict[str, Any]] = []
    for rows in panoramas:
        if batch and len(batch) + len(rows) > per_batch:
            yield batch
            batch = []
        batch += rows
    if batch:
        yield batch


def box_expr(positions: Iterable[tuple[float, float] | None]) -> list[str]:
    """Filter clauses keeping the rows inside the lat/lon box of ``positions`` (as indexed, so
    every row of those panoramas is inside); none when a position is unknown."""
    known = list(positions)
    if not known or any(p is None for p in known):
        return []
    lats, lons = [p[0] for p in known], [p[1] for p in known]
    # repr: the shortest text that reads back as the same double, so the bounds are exact.
    return [f"lat >= {min(lats)!r}", f"lat <= {max(lats)!r}",
            f"lon >= {min(lons)!r}", f"lon <= {max(lons)!r}"]
