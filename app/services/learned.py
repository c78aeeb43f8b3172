"""The database's learned whitening (issue 19): the pairs mined from neighbouring captures and
the fit of them (its files and the switch that only the self-evaluation's evidence turns on:
`app.services.learned_state`).

What is learned: `app.vision.learned_whitening.LearnedWhitening` ("Lw") from window pairs of two
NEIGHBOURING ready panoramas (GPS within ``learned_radius_m``; with ``learned_pairs =
cross-date`` only two captures of other dates): per window FOV, the windows that are each
other's nearest neighbours (`app.vision.learned_whitening.matching_window_pairs`). At most
``learned_max_panorama_pairs`` panorama pairs (a seeded uniform sample, read nearest first) are
read, so a fit costs bounded time at any database size; the mean and rotation are learned from
the windows of the panoramas read plus up to ``SAMPLE_PANORAMAS`` others. The fit is in the
index's search space (the windows the ranking compares), applied in the ranking's window
stage with ``learned_weight`` (`app.vision.ranking.localize`); the index itself stays as it is.
"""

from __future__ import annotations

import datetime as dt
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.common.clock import utc_now_iso
from app.common.geo import neighbours_within
from app.core.config import Settings
from app.vision.learned_whitening import FitStatistics, LearnedWhitening, matching_window_pairs
from app.vision.windows import WindowSet

logger = logging.getLogger(__name__)

#: Panoramas (beyond those of the pairs) whose windows teach the fit its mean and rotation.
SAMPLE_PANORAMAS = 200
#: At most this many windows of them (a seeded subsample above it).
SAMPLE_WINDOWS_MAX = 20_000
PAIR_KINDS = ("all", "cross-date")


@dataclass(frozen=True)
class PanoramaPosition:
    """What pair mining needs of a ready panorama."""

    id: int
    lat: float
    lon: float
    captured_at: dt.date | None = None


def neighbour_panorama_pairs(points: Sequence[PanoramaPosition], radius_m: float,
                             pair_kind: str = "all") -> list[tuple[int, int, float]]:
    """Every unordered pair of panoramas within ``radius_m`` ``(id_a, id_b, distance_m)``,
    nearest first; ``cross-date``: only pairs whose ``captured_at`` are two known, different
    dates."""
    if pair_kind not in PAIR_KINDS:
        raise ValueError(f"pair kind must be one of {PAIR_KINDS}, got {pair_kind!r}")
    near = neighbours_within([p.lat for p in points], [p.lon for p in points], radius_m)
    pairs = []
    for i, p in enumerate(points):
        for j, d in near[i]:
            if j <= i:
                continue
            q = points[j]
            if pair_kind == "cross-date" and (p.captured_at is None or q.captured_at is None
                                              or p.captured_at == q.captured_at):
                continue
            pairs.append((p.id, q.id, float(d)))
    pairs.sort(key=lambda t: (t[2], t[0], t[1]))
    return pairs


@dataclass
class PairSet:
    """Mined training data: the differences of matching window pairs (``diffs[k]`` = a window
    of panorama ``owner_a[k]`` minus its match in ``owner_b[k]``, float32), the ``sample``
    windows (of ``sample_owner``) for the mean and rotation, and their sums (`stats`), so a
    fit without some panoramas subtracts only theirs."""

    diffs: np.ndarray
    owner_a: np.ndarray
    owner_b: np.ndarray
    sample: np.ndarray
    sample_owner: np.ndarray
    n_panorama_pairs: int
    settings: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.stats = FitStatistics.of(self.sample, self.diffs)

    @property
    def n_pairs(self) -> int:
        return len(self.diffs)

    @property
    def panoramas(self) -> set[int]:
        return {int(x) for x in np.concatenate([self.owner_a, self.owner_b])}

    def fit_for(self, settings: Settings, without: frozenset[int] = frozenset()
                ) -> LearnedWhitening | None:
        """`fit` with the ``learned_*`` settings (shrinkage, dimensions, minimum pairs)."""
        return self.fit(settings.learned_shrinkage, settings.learned_dim or None,
                        settings.learned_min_pairs, without)

    def fit(self, shrinkage: float, dim: int | None, min_pairs: int,
            without: frozenset[int] = frozenset()) -> LearnedWhitening | None:
        """The fit of these pairs, ``without`` panoramas' pairs and windows (a held-out
        panorama must not shape the fit it is evaluated on); None with fewer than
        ``min_pairs`` pairs left."""
        gone = list(without)
        pairs_out = np.isin(self.owner_a, gone) | np.isin(self.owner_b, gone)
        rows_out = np.isin(self.sample_owner, gone)
        stats = self.stats
        if pairs_out.any() or rows_out.any():
            stats = stats.minus(FitStatistics.of(self.sample[rows_out], self.diffs[pairs_out]))
        if stats.n_pairs < max(min_pairs, 1) or stats.n_windows < 2:
            return None
        left = self.panoramas - set(without)
        provenance = {"n_panorama_pairs_read": self.n_panorama_pairs,
                      "n_panoramas_paired": len(left),
                      "fitted_at": utc_now_iso(), **self.settings}
        if without:
            provenance["left_out"] = sorted(int(x) for x in without)
        return LearnedWhitening.from_statistics(stats, shrinkage, dim, provenance)


def mine_pairs(points: Sequence[PanoramaPosition], load_windows: Callable[[int], WindowSet | None],
               radius_m: float, pair_kind: str = "all", max_panorama_pairs: int = 2000,
               seed: int = 0) -> PairSet | None:
    """Mine `PairSet` from the ready panoramas ``points``; ``load_windows(id)`` gives a
    panorama's windows in the search space (None: gone; a cache in front of the store is
    the caller's: each panorama is asked for once per pair it is in). None when no two are
    neighbours. Memory: the pair differences (float32) and at most ``SAMPLE_WINDOWS_MAX``
    sample windows, never the panoramas' windows all at once."""
    pairs = neighbour_panorama_pairs(points, radius_m, pair_kind)
    if not pairs:
        return None
    rng = np.random.default_rng(seed)
    if len(pairs) > max_panorama_pairs:
        chosen = np.sort(rng.choice(len(pairs), max_panorama_pairs, replace=False))
        pairs = [pairs[k] for k in chosen]
    paired = {pid for a, b, _ in pairs for pid in (a, b)}
    others = [p.id for p in points if p.id not in paired]
    extra = [others[int(k)] for k in rng.permutation(len(others))[:SAMPLE_PANORAMAS]]
    # Each sampled panorama gives at most this many windows (a seeded choice) to the sample.
    per_panorama = max(1, SAMPLE_WINDOWS_MAX // max(len(paired) + len(extra), 1))
    sample, sample_owner, sampled = [], [], set()

    def windows(pid: int) -> WindowSet | None:
        ws = load_windows(pid)
        if ws is not None and len(ws) and pid not in sampled:
            sampled.add(pid)
            rows = ws.descriptors
            if len(rows) > per_panorama:
                rows = rows[np.sort(rng.choice(len(rows), per_panorama, replace=False))]
            sample.append(np.asarray(rows, dtype=np.float32))
            sample_owner.append(np.full(len(rows), pid))
        return ws

    diffs, owner_a, owner_b = [], [], []
    for id_a, id_b, _ in pairs:
        wa, wb = windows(id_a), windows(id_b)
        if wa is None or wb is None:
            continue
        xa, xb = matching_window_pairs(wa, wb)
        diffs.append((xa - xb).astype(np.float32))
        owner_a.append(np.full(len(xa), id_a))
        owner_b.append(np.full(len(xb), id_b))
    for pid in extra:
        windows(pid)
    if not diffs or not sample:
        return None
    return PairSet(np.concatenate(diffs), np.concatenate(owner_a), np.concatenate(owner_b),
                   np.concatenate(sample), np.concatenate(sample_owner), len(pairs),
                   {"radius_m": float(radius_m), "pairs": pair_kind})
