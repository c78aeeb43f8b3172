"""Ranking variants (what the self-evaluation compares) and the candidates they all rank.

A `RankingVariant` is a name and a ``rank(query, candidates) -> ranked`` callable; the
``default`` variant is the service's own ranking (``model.rank`` with the service's options:
the rank options of the settings, the fusion radius from the database's spacing). Other
variants are registered by name (`register_variant`) with a factory that builds them from a
`VariantContext` (the model, the index, the service's options, the settings, the engine), so
``panoloc eval self --variants default NAME`` can compare them.

`CandidateSource` retrieves a crop's candidates as ``POST /query`` does (the index's search
of the raw descriptor for ``max(3 x top_n, rerank_k)`` panoramas of the crop's FOV, widened
while grouping leaves fewer than ``top_n`` positions; candidates built by the service's own
``_candidates``) with some panoramas DROPPED: the search asks for as many more hits as are to
be dropped, and drops them, so they are never candidates. Every variant ranks the same list.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace

from sqlalchemy import Engine
from sqlalchemy.orm import Session

from app.core.config import Settings
from app.eval.self_eval.sampling import HeldOut
from app.index import PanoramaIndex
from app.models import Panorama
from app.services.model import VisionModel
from app.services.positions import group_positions
from app.services.search import MAX_WIDENINGS, _candidates
from app.services.spacing import fusion_radius_m
from app.services.views import PanoramaCache
from app.vision.query import QueryFeatures
from app.vision.ranking.candidates import Candidate, RankedCandidate, RankOptions

#: Positions the self-evaluation looks at (R@5), as a query with ``top_n = 5``.
TOP_N = 5
DEFAULT_VARIANT = "default"

RankFn = Callable[[QueryFeatures, list[Candidate]], list[RankedCandidate]]


@dataclass(frozen=True)
class RankingVariant:
    """A named ranking: ``rank(query, candidates)`` -> the candidates ranked, best first
    (``RankedCandidate.key`` = panorama id). ``query.search_descriptor`` and the candidates'
    windows are in the index's space, as the service hands them to ``model.rank``
    (``query.descriptor`` is the raw one).

    ``leave_out`` (optional): called once per held-out panorama, before its crops are ranked,
    with its `sampling.HeldOut` (id, neighbours, each kind's dropped ids); returns the rank
    function for that panorama's crops: e.g. a ranking whose learned part was fitted without
    that panorama, so that the self-evaluation does not grade a fit on its own training
    pairs. None: ``rank`` for every panorama."""

    name: str
    rank: RankFn
    leave_out: Callable[[HeldOut], RankFn] | None = None
    #: What else makes this variant's outcomes (e.g. a fit's training data): part of the
    #: resume state's key, so outcomes of another fit are never resumed as this one's.
    fingerprint: str = ""

    def rank_for(self, held: HeldOut) -> RankFn:
        """The rank function for ``held``'s crops."""
        return self.rank if self.leave_out is None else self.leave_out(held)


@dataclass(frozen=True)
class VariantContext:
    """What a variant factory may build its variant from."""

    model: VisionModel
    index: PanoramaIndex
    options: RankOptions  # the service's (`service_rank_options`)
    settings: Settings
    engine: Engine


VariantFactory = Callable[[VariantContext], RankingVariant]


def service_rank_options(model: VisionModel, session: Session) -> RankOptions:
    """The options ``POST /query`` ranks with: the model's, the fusion radius from the
    database's spacing when fusion is on (as `app.services.search.locate`)."""
    options = model.rank_options
    if options.neighbour_fusion:
        options = replace(options, fusion_radius_m=fusion_radius_m(session))
    return options


def service_variant(context: VariantContext) -> RankingVariant:
    """The baseline: the service's ranking, ``model.rank(query, candidates, options)``."""
    model, options = context.model, context.options
    return RankingVariant(DEFAULT_VARIANT, lambda query, candidates: model.rank(query, candidates, options))


_FACTORIES: dict[str, VariantFactory] = {DEFAULT_VARIANT: service_variant}


def register_variant(name: str, factory: VariantFactory) -> None:
    """Make ``name`` a variant of ``panoloc eval self --variants`` (replaces one of that
    name, ``default`` excepted)."""
    if name == DEFAULT_VARIANT:
        raise ValueError(f"{DEFAULT_VARIANT!r} is the service's ranking; pick another name")
    _FACTORIES[name] = factory


def variant_names() -> list[str]:
    return list(_FACTORIES)


def make_variants(names: Iterable[str], context: VariantContext) -> list[RankingVariant]:
    """The variants named (``default`` first when absent: it is the baseline)."""
    names = list(dict.fromkeys(names))
    if DEFAULT_VARIANT not in names:
        names.insert(0, DEFAULT_VARIANT)
    unknown = [n for n in names if n not in _FACTORIES]
    if unknown:
        raise ValueError(f"unknown ranking variant(s) {unknown}; known: {variant_names()}")
    return [_FACTORIES[n](context) for n in names]


class CandidateSource:
    """A crop's candidates from the live index, as the service builds them (see the module
    docstring). ``rows``: the ready panoramas (id -> row) that may be candidates."""

    def __init__(self, index: PanoramaIndex, cache: PanoramaCache, rows: dict[int, Panorama],
                 pano_width_px: int, options: RankOptions, merge_m: float):
        self.index, self.cache, self.rows = index, cache, rows
        self.pano_width_px, self.options, self.merge_m = pano_width_px, options, merge_m

    def candidates(self, query: QueryFeatures, dropped: frozenset[int] = frozenset()
                   ) -> tuple[list[Candidate], dict[int, Panorama]]:
        """-> (candidates best window first, none of them ``dropped``; their rows)."""
        n_wanted = max(TOP_N * 3, self.options.rerank_k)
        fov_deg = self.options.scoring_fov_deg(query)
        kept: list[int] = []
        for _ in range(MAX_WIDENINGS + 1):
            asked = n_wanted + len(dropped)
            hits = self.index.search(query.descriptor, asked, fov_deg=fov_deg)
            kept = [pid for pid, _ in hits if pid not in dropped and pid in self.rows]
            rows = {pid: self.rows[pid] for pid in kept}
            # As the service widens when grouping leaves too few positions (here grouped in
            # the search's order: the ranking re-orders only the top few).
            by_window = [RankedCandidate(pid, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0) for pid in kept]
            if len(group_positions(by_window, rows, self.merge_m)) >= TOP_N or len(hits) < asked:
                break
            n_wanted *= 4
        candidates = _candidates(self.index, self.cache, [self.rows[pid] for pid in kept],
                                 self.pano_width_px)
        return candidates, {int(c.key): self.rows[int(c.key)] for c in candidates}
