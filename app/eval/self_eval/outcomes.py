"""One crop's outcome under one ranking variant (`CropOutcome`), and the table made of them
(`summarize`: per kind x width x variant, R@1 and R@5 with Wilson 95% intervals)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field

from app.eval.self_eval.sampling import KINDS

#: Recall@N reported (positions: panoramas closer than ``position_merge_m`` are one).
RECALL_NS = (1, 5)
#: z of a two-sided 95% interval.
_Z95 = 1.959963984540054


@dataclass(frozen=True)
class CropOutcome:
    """What one ranking ``variant`` answered for one crop in one ``kind``.

    ``first_positive_rank``: 1-based rank of the first right POSITION (the service's answer:
    panoramas closer than ``position_merge_m`` grouped into one, a position right when one of
    its panoramas is a positive), None when none of the ranked positions is right.
    ``results``: `app.eval.ranker.result_records` of the ranked panoramas (best first), each
    with ``right`` added (the panorama is a positive): for a later confidence refit."""

    panorama_id: int
    kind: str
    width_px: int
    crop: int
    variant: str
    fov_deg: float
    yaw_deg: float
    pitch_deg: float
    n_positives: int
    first_positive_rank: int | None
    top1_score: float | None
    top1_panorama_id: int | None
    results: list[dict] = field(default_factory=list)

    @property
    def pair_key(self) -> tuple[int, str, int, int]:
        """The crop this is an outcome of: the same under every variant (paired tests)."""
        return (self.panorama_id, self.kind, self.width_px, self.crop)

    def right_at(self, n: int) -> bool:
        return self.first_positive_rank is not None and self.first_positive_rank <= n

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> CropOutcome:
        return cls(**data)


def wilson_interval(successes: int, n: int, z: float = _Z95) -> tuple[float, float]:
    """Wilson score interval of a proportion (95% by default); (0, 1) for ``n = 0``."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At 0 or n successes the bound is exactly 0 or 1 (not a rounding error away).
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return (lo, hi)


@dataclass(frozen=True)
class SummaryRow:
    """One row of the self-evaluation's table: a kind at a crop width under one variant."""

    kind: str
    width_px: int
    variant: str
    n_crops: int
    n_panoramas: int
    r_at_1: float
    r_at_1_ci95: tuple[float, float]
    r_at_5: float
    r_at_5_ci95: tuple[float, float]


def summarize(outcomes: Iterable[CropOutcome], variants: Sequence[str],
              widths_px: Sequence[int]) -> list[SummaryRow]:
    """The table, kind by kind (`KINDS` order), then width, then variant (as given); a
    combination without a crop gets a row with ``n_crops = 0``."""
    groups: dict[tuple[str, int, str], list[CropOutcome]] = {}
    for o in outcomes:
        groups.setdefault((o.kind, o.width_px, o.variant), []).append(o)
    rows = []
    for kind in KINDS:
        for width in widths_px:
            for variant in variants:
                group = groups.get((kind, width, variant), [])
                n = len(group)
                right = {k: sum(o.right_at(k) for o in group) for k in RECALL_NS}
                rows.append(SummaryRow(
                    kind=kind, width_px=width, variant=variant, n_crops=n,
                    n_panoramas=len({o.panorama_id for o in group}),
                    r_at_1=right[1] / n if n else 0.0, r_at_1_ci95=wilson_interval(right[1], n),
                    r_at_5=right[5] / n if n else 0.0, r_at_5_ci95=wilson_interval(right[5], n),
                ))
    return rows


def table_markdown(rows: Sequence[SummaryRow]) -> str:
    """The table as markdown: R@N in %, with the 95% interval."""
    def pct(x: float) -> str:
        return f"{100 * x:.1f}"

    lines = ["| kind | width px | variant | n crops | n panoramas | R@1 % (95% CI) | R@5 % (95% CI) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        if r.n_crops == 0:
            lines.append(f"| {r.kind} | {r.width_px} | {r.variant} | 0 | 0 | — | — |")
            continue
        lines.append(
            f"| {r.kind} | {r.width_px} | {r.variant} | {r.n_crops} | {r.n_panoramas} | "
            f"{pct(r.r_at_1)} ({pct(r.r_at_1_ci95[0])}–{pct(r.r_at_1_ci95[1])}) | "
            f"{pct(r.r_at_5)} ({pct(r.r_at_5_ci95[0])}–{pct(r.r_at_5_ci95[1])}) |")
    return "\n".join(lines)
