"""Which panoramas the self-evaluation holds out, and what counts as right for each of them.

Neighbours: two ready panoramas are neighbours when their GPS positions lie within the
neighbour radius (``self_eval_neighbour_radius_m``; 0 = `auto_radius_m`, from the database's
own spacing). Only panoramas with at least one neighbour are sampled; the sample is a seeded
permutation of them (``numpy.random.default_rng(seed)`` over the ids in ascending order), cut
at ``self_eval_max_panoramas``: the same seed and database give the same sample, in the same
order.

The three kinds, each with its own truth (`Truth`: the positives, and the panoramas dropped
from the ranking, never candidates):

- **same-capture**: every sampled panorama; the database as it is (nothing dropped);
  positives = the panorama itself and its neighbours closer than ``position_merge_m`` (the
  service merges those into its position).
- **cross-time**: a panorama with a ``captured_at`` and at least one neighbour captured on
  another date; the held-out panorama is dropped, and so are its neighbours of the SAME date
  (or of no known date: they can be neither right nor wrong); positives = the neighbours of
  another date.
- **cross-position**: a panorama with at least one neighbour ``position_merge_m`` or more
  away (any date; a panorama without ``captured_at`` takes part here only); the held-out
  panorama and its neighbours closer than ``position_merge_m`` are dropped; positives = the
  others.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from app.common.geo import median_nearest_neighbour_m
from app.common.geo import neighbours_within as geo_neighbours_within
from app.services.learned import PanoramaPosition

SAME_CAPTURE, CROSS_TIME, CROSS_POSITION = "same-capture", "cross-time", "cross-position"
#: A held-out panorama WITHOUT a neighbour, left out: a photo of a place the database does not
#: hold (no positive). Not a recall kind: its best scores are the database's background for
#: the confidence (`app.eval.self_eval.learn.calibrate`).
ABSENT_PLACE = "absent-place"
#: Absent-place panoramas sampled, as a share of the held-out sample's size.
ABSENT_SHARE = 0.25
KINDS = (SAME_CAPTURE, CROSS_TIME, CROSS_POSITION)
CROSS_KINDS = (CROSS_TIME, CROSS_POSITION)

#: The automatic neighbour radius is this share of the database's median nearest-neighbour
#: spacing (`auto_radius_m`) ...
AUTO_RADIUS_SHARE = 0.9
#: ... never below this (metres: street captures a few metres apart are neighbours up to here;
#: the learned whitening's pairs of issue 19 were mined within 15 m) ...
AUTO_RADIUS_MIN_M = 15.0
#: ... nor above this (metres: the cross-capture benchmark's "same place"; two captures
#: farther apart rarely share a view).
AUTO_RADIUS_MAX_M = 100.0


@dataclass(frozen=True)
class Truth:
    """One kind's truth for a held-out panorama: ``positives`` (panorama ids: a result is
    right when its position holds one), ``dropped`` (ids never given to the ranking)."""

    positives: frozenset[int]
    dropped: frozenset[int] = frozenset()


@dataclass(frozen=True)
class HeldOut:
    """A sampled panorama: its neighbours ``(id, distance_m)`` nearest first, and the truth
    of each kind it takes part in (``truths``: kind -> `Truth`, in `KINDS` order)."""

    panorama_id: int
    neighbours: tuple[tuple[int, float], ...]
    truths: dict[str, Truth] = field(default_factory=dict)


def auto_radius_m(lat: Sequence[float], lon: Sequence[float]) -> float:
    """The neighbour radius for a database of panoramas at ``lat``/``lon`` (degrees):
    ``AUTO_RADIUS_SHARE`` x the median distance from a panorama to its nearest other one
    (`median_nearest_neighbour_m`), within [``AUTO_RADIUS_MIN_M``, ``AUTO_RADIUS_MAX_M``].

    Why: the median nearest-neighbour distance is the database's spacing between places;
    panoramas closer than that are the clusters of captures of one place (other dates, other
    spots). On ``cc0-series`` + its ``cc0-panoramas`` distractors (a 100 m grid) the median is
    100 m, the radius 90 m: every series (spreads of 2-81 m) and no grid neighbour; on a street
    drive captured every 5-10 m, 15 m (the next captures on either side)."""
    spacing_m = median_nearest_neighbour_m(lat, lon, cap_m=AUTO_RADIUS_MAX_M / AUTO_RADIUS_SHARE)
    if spacing_m is None:
        return AUTO_RADIUS_MIN_M
    return float(np.clip(AUTO_RADIUS_SHARE * spacing_m, AUTO_RADIUS_MIN_M, AUTO_RADIUS_MAX_M))


def neighbours_within(points: Sequence[PanoramaPosition], radius_m: float
                      ) -> dict[int, list[tuple[int, float]]]:
    """Each panorama's neighbours ``(id, distance_m)`` within ``radius_m``, nearest first
    (`app.common.geo.neighbours_within`)."""
    near = geo_neighbours_within([p.lat for p in points], [p.lon for p in points], radius_m)
    return {p.id: sorted(((points[j].id, d) for j, d in near[i]), key=lambda t: (t[1], t[0]))
            for i, p in enumerate(points)}


def truths_for(point: PanoramaPosition, neighbours: Iterable[tuple[int, float]],
               by_id: dict[int, PanoramaPosition], merge_m: float) -> dict[str, Truth]:
    """The kinds ``point`` takes part in and their truth (the rules: the module docstring)."""
    neighbours = list(neighbours)
    merged = frozenset(n for n, d in neighbours if d < merge_m)
    truths = {SAME_CAPTURE: Truth(positives=frozenset({point.id}) | merged)}
    if point.captured_at is not None:
        other_date = frozenset(n for n, _ in neighbours
                               if by_id[n].captured_at is not None
                               and by_id[n].captured_at != point.captured_at)
        if other_date:
            hidden = frozenset(n for n, _ in neighbours) - other_date
            truths[CROSS_TIME] = Truth(positives=other_date,
                                       dropped=frozenset({point.id}) | hidden)
    apart = frozenset(n for n, d in neighbours if d >= merge_m)
    if apart:
        truths[CROSS_POSITION] = Truth(positives=apart, dropped=frozenset({point.id}) | merged)
    return truths


def sample_held_out(points: Sequence[PanoramaPosition], max_panoramas: int, seed: int,
                    radius_m: float, merge_m: float) -> tuple[list[HeldOut], int]:
    """-> (the held-out panoramas, at most ``max_panoramas``, in sample order; how many
    panoramas had a neighbour). ``points``: every panorama that may be a candidate."""
    by_id = {p.id: p for p in points}
    neighbours = neighbours_within(points, radius_m)
    eligible = sorted(pid for pid, near in neighbours.items() if near)
    order = np.random.default_rng(seed).permutation(len(eligible))[:max_panoramas]
    sample = []
    for k in order:
        pid = eligible[int(k)]
        near = tuple(neighbours[pid])
        sample.append(HeldOut(pid, near, truths_for(by_id[pid], near, by_id, merge_m)))
    return sample, len(eligible)


def sample_absent(points: Sequence[PanoramaPosition], max_panoramas: int, seed: int,
                  radius_m: float) -> list[HeldOut]:
    """Up to ``ABSENT_SHARE x max_panoramas`` panoramas with NO neighbour within ``radius_m``
    (seeded), each to be left out: `ABSENT_PLACE`."""
    neighbours = neighbours_within(points, radius_m)
    alone = sorted(pid for pid, near in neighbours.items() if not near)
    n = min(len(alone), max(1, int(ABSENT_SHARE * max_panoramas)))
    order = np.random.default_rng(seed + 1).permutation(len(alone))[:n]
    return [HeldOut(alone[int(k)], (), {ABSENT_PLACE: Truth(positives=frozenset(),
                                                             dropped=frozenset({alone[int(k)]}))})
            for k in order]
