"""`run_self_eval`: hold out sampled panoramas, query their crops against the live index, rank
them with every variant, and report (`report.SelfEvalReport`).

For each held-out panorama (`sampling`): its stored image is decoded, its crops rendered
(`crops`), each crop described by the model's query path (``VisionModel.describe_query``:
descriptor, feature map, and local features when geometric verification is on, as the
service's query), then for each kind it takes part in the candidates are retrieved with that
kind's dropped panoramas left out (`variants.CandidateSource`) and ranked by every variant.
Nothing is re-extracted from the database: candidates are the stored descriptors.

Resumable: each held-out panorama's outcomes are appended, as one JSON line, to a state file
``<data_dir>/stats/self-eval/<key>.jsonl`` once all its crops are done; ``key`` hashes the
run's parameters (seed, sample size, crops per width, widths, neighbour radius setting, merge
radius, the model's fingerprint, the variants). A rerun with the same parameters skips the
panoramas in it. The sample is drawn again from the database at each run: a database that
changed in between may sample other panoramas (those done stay done, ranked against the
database of their time).

Bounded CPU: the work runs on the calling thread and the model's one torch thread; the CLI
(`app.eval.cli`) also sets torch/OpenCV/FAISS to one thread and lowers its priority.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from sqlalchemy import Engine, select
from sqlalchemy.orm import Session
from tqdm import tqdm

from app.common.clock import utc_now_iso
from app.core.config import Settings
from app.eval.ranker import result_records
from app.eval.self_eval.crops import WIDTHS_PX, Crop, render_crops
from app.eval.self_eval.decision import decide
from app.eval.self_eval.outcomes import CropOutcome, summarize
from app.eval.self_eval.report import SelfEvalReport
from app.eval.self_eval.sampling import (
    ABSENT_PLACE,
    KINDS,
    HeldOut,
    Truth,
    auto_radius_m,
    sample_absent,
    sample_held_out,
)
from app.eval.self_eval.variants import (
    CandidateSource,
    RankingVariant,
    VariantContext,
    make_variants,
    service_rank_options,
)
from app.exceptions import PanolocError
from app.index import PanoramaIndex
from app.models import Panorama, PanoramaStatus
from app.services.learned import PanoramaPosition
from app.services.model import VisionModel
from app.services.positions import group_positions
from app.services.views import PanoramaCache
from app.storage import ImageStore
from app.vision.imageio import decode_image
from app.vision.query import QueryFeatures
from app.vision.ranking.candidates import RankedCandidate

logger = logging.getLogger(__name__)

#: Bumped when what a state line means changes (old state files are then not resumed).
PROTOCOL_VERSION = 2  # 2: absent-place held-outs too
#: Per-result records kept per outcome (as `app.eval.report.RESULTS_KEPT`).
RESULTS_KEPT = 10


@dataclass(frozen=True)
class SelfEvalConfig:
    """The run's parameters (`from_settings`: the ``self_eval_*`` settings)."""

    max_panoramas: int = 200
    crops_per_size: int = 2
    seed: int = 0
    #: 0 = `sampling.auto_radius_m`.
    neighbour_radius_m: float = 0.0
    position_merge_m: float = 3.0
    widths_px: tuple[int, ...] = WIDTHS_PX

    def __post_init__(self) -> None:
        # The ranges of the self_eval_* settings (app.core.config), for values given otherwise.
        checks = [("max_panoramas", self.max_panoramas, 1, 100_000),
                  ("crops_per_size", self.crops_per_size, 1, 50),
                  ("seed", self.seed, 0, 2**32 - 1),
                  ("neighbour_radius_m", self.neighbour_radius_m, 0, 1000)]
        for name, value, lo, hi in checks:
            if not lo <= value <= hi:
                raise ValueError(f"{name} must be in [{lo}, {hi}], got {value}")

    @classmethod
    def from_settings(cls, settings: Settings, **overrides) -> SelfEvalConfig:
        values = {"max_panoramas": settings.self_eval_max_panoramas,
                  "crops_per_size": settings.self_eval_crops_per_size,
                  "seed": settings.self_eval_seed,
                  "neighbour_radius_m": settings.self_eval_neighbour_radius_m,
                  "position_merge_m": settings.position_merge_m}
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)


def state_path(data_dir: Path, key: str) -> Path:
    return Path(data_dir) / "stats" / "self-eval" / f"{key}.jsonl"


def run_key(config: SelfEvalConfig, fingerprint_hash: str, variants: Sequence[str]) -> str:
    """The state file's key: a hash of everything that changes the outcomes."""
    blob = json.dumps({"protocol": PROTOCOL_VERSION, "config": asdict(config),
                       "model": fingerprint_hash, "variants": list(variants)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class StateFile:
    """The JSON-lines resume state: one line per held-out panorama done."""

    def __init__(self, path: Path):
        self.path = path

    def load(self) -> dict[int, list[CropOutcome]]:
        """Panorama id -> its outcomes, of every complete line (a line cut short by a crash
        is ignored: that panorama is done again)."""
        done: dict[int, list[CropOutcome]] = {}
        if not self.path.is_file():
            return done
        for line in self.path.read_text(encoding="utf-8").splitlines():
            try:
                item = json.loads(line)
                done[int(item["panorama_id"])] = [CropOutcome.from_dict(o) for o in item["outcomes"]]
            except (ValueError, KeyError, TypeError):
                continue
        return done

    def append(self, panorama_id: int, outcomes: list[CropOutcome], note: str | None = None) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        line = json.dumps({"panorama_id": panorama_id, "note": note,
                           "outcomes": [o.to_dict() for o in outcomes]})
        with self.path.open("a+", encoding="utf-8") as fh:
            fh.seek(0, os.SEEK_END)
            if fh.tell() > 0:  # a line cut short by a crash must not swallow this one
                fh.seek(fh.tell() - 1)
                if fh.read(1) != "\n":
                    fh.write("\n")
            fh.write(line + "\n")
            fh.flush()
            os.fsync(fh.fileno())


def score_ranking(held: HeldOut, kind: str, truth: Truth, crop: Crop, variant: str,
                  ranked: list[RankedCandidate], rows: dict[int, Panorama],
                  merge_m: float) -> CropOutcome:
    """One variant's ranking of one crop -> its `CropOutcome` (ranks over positions)."""
    positions = group_positions(ranked, rows, merge_m)
    first = next((i + 1 for i, p in enumerate(positions) if truth.positives & set(p.members)), None)
    records = result_records(ranked, RESULTS_KEPT)
    for record in records:
        record["right"] = record["panorama"] in truth.positives
    return CropOutcome(
        panorama_id=held.panorama_id, kind=kind, width_px=crop.width_px, crop=crop.index,
        variant=variant, fov_deg=crop.fov_deg, yaw_deg=crop.yaw_deg, pitch_deg=crop.pitch_deg,
        n_positives=len(truth.positives), first_positive_rank=first,
        top1_score=round(float(ranked[0].score), 6) if ranked else None,
        top1_panorama_id=int(ranked[0].key) if ranked else None, results=records,
    )


class SelfEvaluation:
    """One run's parts, put together once (see `run_self_eval`)."""

    def __init__(self, settings: Settings, engine: Engine, model: VisionModel,
                 index: PanoramaIndex, config: SelfEvalConfig,
                 variant_names: Sequence[str] = ("default",),
                 variants: Sequence[RankingVariant] | None = None):
        self.settings, self.engine, self.model, self.index = settings, engine, model, index
        self.config = config
        indexed = index.panorama_ids
        with Session(engine, expire_on_commit=False) as session:
            self.rows = {p.id: p for p in session.scalars(
                select(Panorama).where(Panorama.status == PanoramaStatus.READY.value))
                if p.id in indexed}
            self.n_ready = len(indexed)
            self.options = service_rank_options(model, session)
        context = VariantContext(model, index, self.options, settings, engine)
        self.variants = list(variants) if variants is not None else make_variants(variant_names, context)
        points = [PanoramaPosition(p.id, p.lat, p.lon, p.captured_at) for p in self.rows.values()]
        if config.neighbour_radius_m > 0:
            self.radius_m, self.radius_source = config.neighbour_radius_m, "setting"
        else:
            self.radius_m = auto_radius_m([p.lat for p in points], [p.lon for p in points])
            self.radius_source = "auto"
        self.sample, self.n_with_neighbours = sample_held_out(
            points, config.max_panoramas, config.seed, self.radius_m, config.position_merge_m)
        # And photos of places the database does not hold (the confidence's background).
        self.absent = sample_absent(points, config.max_panoramas, config.seed, self.radius_m)
        self.images = ImageStore(settings.data_dir)
        cache = PanoramaCache(self.images, max_pixels=settings.max_panorama_pixels)
        self.source = CandidateSource(index, cache, self.rows, model.pano_width_px, self.options,
                                      config.position_merge_m)
        self.key = run_key(config, model.fingerprint_hash,
                           [f"{v.name}:{v.fingerprint}" if v.fingerprint else v.name
                            for v in self.variants])
        self.state = StateFile(state_path(settings.data_dir, self.key))

    def describe(self, crop: Crop) -> QueryFeatures:
        """A crop -> its query features, as the service describes a photo of known FOV."""
        query = self.model.describe_query(crop.rgb, crop.fov_deg, "request")
        return replace(query, search_descriptor=self.index.to_search_space(query.descriptor[None])[0])

    def evaluate(self, held: HeldOut) -> list[CropOutcome]:
        """Every crop of ``held``, every kind it takes part in, every variant."""
        row = self.rows[held.panorama_id]
        data = self.images.read_bytes(row.image_path)
        pano_rgb = decode_image(data, self.settings.max_panorama_pixels,
                                "PANOLOC_MAX_PANORAMA_PIXELS").rgb
        rank_fns = [(variant.name, variant.rank_for(held)) for variant in self.variants]
        outcomes = []
        for crop in render_crops(pano_rgb, held.panorama_id, self.config.crops_per_size,
                                 self.config.seed, self.config.widths_px):
            query = self.describe(crop)
            for kind, truth in held.truths.items():
                candidates, rows = self.source.candidates(query, truth.dropped)
                leaked = truth.dropped & {int(c.key) for c in candidates}
                if leaked:  # the retrieval's promise; a bug if broken
                    raise AssertionError(f"dropped panoramas {sorted(leaked)} became candidates")
                for name, rank in rank_fns:
                    ranked = rank(query, list(candidates))
                    outcomes.append(score_ranking(held, kind, truth, crop, name, ranked,
                                                  rows, self.config.position_merge_m))
        return outcomes

    def run(self, progress: bool = False) -> SelfEvalReport:
        started = time.perf_counter()
        done = self.state.load()
        everyone = self.sample + self.absent
        todo = [h for h in everyone if h.panorama_id not in done]
        resumed = len(everyone) - len(todo)
        if resumed:
            logger.info("self-evaluation: %d of %d panoramas done in an earlier run (%s)",
                        resumed, len(everyone), self.state.path)
        for held in tqdm(todo, desc="self-evaluation", unit="pano", disable=not progress):
            try:
                outcomes, note = self.evaluate(held), None
            except (OSError, PanolocError) as exc:  # its image gone or unreadable: skipped
                message = exc.message if isinstance(exc, PanolocError) else str(exc)
                logger.warning("panorama %d left out of the self-evaluation: %s",
                               held.panorama_id, message)
                outcomes, note = [], f"skipped: {message}"
            self.state.append(held.panorama_id, outcomes, note)
            done[held.panorama_id] = outcomes
        outcomes = [o for h in everyone for o in done.get(h.panorama_id, [])]
        names = [v.name for v in self.variants]
        by_variant = {n: [o for o in outcomes if o.variant == n] for n in names}
        decisions = [decide(by_variant[names[0]], by_variant[n]) for n in names[1:]]
        for d in decisions:
            logger.info("self-evaluation decision, %s against %s: %s", d.variant, d.baseline,
                        d.reason)
        return SelfEvalReport(
            created_at=utc_now_iso(), wall_s=round(time.perf_counter() - started, 2),
            parameters={**asdict(self.config), "neighbour_radius_m_used": round(self.radius_m, 3),
                        "neighbour_radius_source": self.radius_source,
                        "model": self.model.name, "model_fingerprint": self.model.fingerprint_hash,
                        "state_key": self.key},
            database={"n_indexed": self.n_ready, "n_with_neighbours": self.n_with_neighbours,
                      "n_sampled": len(self.sample), "n_absent_sampled": len(self.absent),
                      "n_evaluated_now": len(todo),
                      "n_resumed": resumed,
                      "n_kinds": {k: sum(k in h.truths for h in everyone)
                                  for k in (*KINDS, ABSENT_PLACE)}},
            variants=names, rows=summarize(outcomes, names, self.config.widths_px),
            decisions=decisions, outcomes=outcomes,
        )


def run_self_eval(settings: Settings, engine: Engine, model: VisionModel, index: PanoramaIndex,
                  config: SelfEvalConfig | None = None, variant_names: Sequence[str] = ("default",),
                  variants: Sequence[RankingVariant] | None = None,
                  progress: bool = False) -> SelfEvalReport:
    """Run (or resume) the self-evaluation of the database behind ``engine`` and ``index``.

    ``variants`` (already built) or ``variant_names`` (registered, `variants.make_variants`):
    what ranks every crop; the first is the baseline every other is `decide`-d against."""
    config = config or SelfEvalConfig.from_settings(settings)
    return SelfEvaluation(settings, engine, model, index, config, variant_names, variants).run(progress)
