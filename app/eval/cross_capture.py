"""The cross-capture protocol as a dataset folder (`panoloc eval make-cross-capture`).

Input: a folder of panorama **series** (the shared ``cc0-series``: several captures of one
place, at another time of day or a few metres away) whose ``manifest.csv`` has, beyond
``file, lat, lon``, the columns ``series``, ``member``, ``kind`` (``time_of_day`` /
``viewpoint`` / ``both``) and ``position_source``; and a folder of distractor panoramas (the
shared ``cc0-panoramas``: one capture per place, ``manifest.csv``).

Output: a dataset folder that ``panoloc eval run`` reads as it is::

    panoramas.csv   every member of every series + the distractors (extra columns: role,
                    series, member, kind, position_source)
    queries.csv     ``# CROSS-CAPTURE ...`` comment line, then per query the usual columns,
                    ``exclude_file`` (the member it was rendered from: left out of the
                    database for that query), ``kind``, ``series``, ``position_source``
    queries/*.jpg   rendered like ``make_queries`` does (random yaw, pitch, FOV, photometric
                    change; the same seed gives the same bytes)
    dataset.json    ``threshold_m`` (the correct radius ``eval run`` uses unless told
                    otherwise), the series, which positions are synthetic, what was left out

Correct = a member of the query's own series: the builder checks that every pair of members
of one series lies within ``threshold_m`` and every other panorama beyond it, so "within
``threshold_m``" means exactly "the same series".

Queries carry no heading: the members of a series are not aligned to north (their
``heading_deg`` is empty), so a heading relative to the source member says nothing about
another member's columns.

A distractor that is a copy of a series member (the same Poly Haven asset: five of the 49
``cc0-panoramas`` are) is left out of the database by default: for a query from that member
it would be the same capture (a sanity check hidden in a cross-capture set), and for a query
from another member the right place at a wrong, synthetic position (counted wrong).
``keep_distractor_copies=True`` keeps them, scored as ordinary distractors.

``leave_out="series"`` (``--leave-out series``) builds the ABSENT-PLACE variant: each query
leaves out EVERY member of its series (``exclude_file`` lists them, ``;``-separated), so the
database does not hold its place and every result is wrong (R@N = 0 by construction). Its
best scores are the database's background, what ``confidence`` measures a best match against
(``bench/calibrate.sh``, ``app.vision.ranking.confidence.Background``).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from app.common.geo import haversine_m
from app.eval.dataset import (
    CROSS_CAPTURE_COMMENT,
    CROSS_CAPTURE_LABEL,
    DATASET_INFO_FILE,
    PanoramaRecord,
    load_panoramas,
)
from app.eval.make_queries import QueryRenderConfig, _relpath, read_rgb, render_queries_for_panorama
from app.exceptions import InvalidInputError

logger = logging.getLogger(__name__)

#: Series are >= 1 km apart and members at most ~81 m (cave_site): 100 m = "the same series".
CROSS_CAPTURE_THRESHOLD_M = 100.0
SERIES_COLUMNS = ("series", "member", "kind", "position_source")
#: What each query leaves out of the database: its own capture, or its whole series.
LEAVE_OUT = ("capture", "series")
DISTRACTOR_POSITION_SOURCE = "synthetic (distractor grid)"

QUERY_FIELDS = (
    "file", "lat", "lon", "heading_deg", "fov_deg", "exclude_file", "kind", "series",
    "member", "position_source", "yaw_deg", "pitch_deg", "source_file", "gamma",
    "blur_sigma_px", "noise_sigma", "jpeg_quality",
)
PANORAMA_FIELDS = ("file", "lat", "lon", "heading_deg", "captured_at", "place_id", "role",
                   *SERIES_COLUMNS)


@dataclass(frozen=True)
class Member:
    """One panorama of the database with its protocol columns."""

    record: PanoramaRecord
    role: str  # "member" | "distractor"
    series: str  # "" for a distractor
    member: str
    kind: str
    position_source: str
    asset_id: str  # the source asset's name, to find a distractor that copies a member

    @property
    def synthetic_position(self) -> bool:
        return self.position_source.lower().startswith("synthetic")


def asset_id(source: str, fallback: str) -> str:
    """``repo@commit:dir/kiara_1_dawn_1k.hdr`` -> ``kiara_1_dawn`` (size suffix dropped)."""
    name = Path(source.rsplit(":", 1)[-1]).stem if source else fallback
    return re.sub(r"_\d+k$", "", name).lower()


def _manifest_rows(folder: Path) -> tuple[Path, list[dict[str, str]]]:
    csv_path = folder / "manifest.csv" if folder.is_dir() else folder
    if not csv_path.is_file():
        raise InvalidInputError(f"{csv_path} does not exist (expected a manifest.csv)")
    text = csv_path.read_text(encoding="utf-8-sig")
    body = "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("#"))
    rows = [{(k or "").strip(): (v or "").strip() for k, v in row.items()}
            for row in csv.DictReader(io.StringIO(body))]
    return csv_path, rows


def load_series(series: str | Path) -> list[Member]:
    """The members of a series folder (its manifest.csv), in manifest order."""
    csv_path, rows = _manifest_rows(Path(series))
    records = load_panoramas(csv_path)
    missing = [c for c in SERIES_COLUMNS if rows and c not in rows[0]]
    if missing:
        raise InvalidInputError(f"{csv_path}: missing series column(s) {missing}; "
                                f"required: {list(SERIES_COLUMNS)}")
    members = []
    for line, (row, rec) in enumerate(zip(rows, records), start=2):
        if not row["series"] or not row["kind"]:
            raise InvalidInputError(f"{csv_path} line {line}: empty series or kind")
        members.append(Member(rec, "member", row["series"], row["member"] or rec.path.stem,
                              row["kind"], row["position_source"] or "unknown",
                              asset_id(row.get("source", ""), row["member"] or rec.path.stem)))
    counts = {s: sum(m.series == s for m in members) for s in {m.series for m in members}}
    lonely = sorted(s for s, n in counts.items() if n < 2)
    if lonely:
        raise InvalidInputError(f"{csv_path}: series {lonely} have one member: a query from it "
                                "would have nothing left to find")
    return members


def load_distractors(distractors: str | Path) -> list[Member]:
    """The distractor panoramas (a manifest.csv or a folder holding one)."""
    csv_path, rows = _manifest_rows(Path(distractors))
    records = load_panoramas(csv_path)
    return [Member(rec, "distractor", "", "", "", DISTRACTOR_POSITION_SOURCE,
                   asset_id(row.get("source", ""), rec.path.stem))
            for row, rec in zip(rows, records)]


def check_separation(database: list[Member], threshold_m: float) -> None:
    """InvalidInputError unless "within ``threshold_m``" is exactly "the same series"."""
    latlon = np.array([[m.record.lat, m.record.lon] for m in database])
    dist_m = haversine_m(latlon[:, None, 0], latlon[:, None, 1], latlon[None, :, 0],
                         latlon[None, :, 1])
    for i, a in enumerate(database):
        if a.role != "member":
            continue
        for j, b in enumerate(database):
            if i == j:
                continue
            same = b.role == "member" and b.series == a.series
            if same and dist_m[i, j] > threshold_m:
                raise InvalidInputError(
                    f"{a.record.name} and {b.record.name} (series {a.series}) are "
                    f"{dist_m[i, j]:.0f} m apart, beyond the correct radius {threshold_m:g} m")
            if not same and dist_m[i, j] <= threshold_m:
                raise InvalidInputError(
                    f"{a.record.name} (series {a.series}) and {b.record.name} are "
                    f"{dist_m[i, j]:.0f} m apart, within the correct radius {threshold_m:g} m: "
                    "a wrong panorama would count as right")


def _write_panoramas(database: list[Member], out_dir: Path) -> dict[Path, str]:
    """panoramas.csv -> {resolved image path: its ``file`` string}."""
    files = {}
    with (out_dir / "panoramas.csv").open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=PANORAMA_FIELDS)
        writer.writeheader()
        for m in database:
            r = m.record
            file = _relpath(r.path, out_dir)
            files[r.path.resolve()] = file
            writer.writerow({
                "file": file, "lat": f"{r.lat:.7f}", "lon": f"{r.lon:.7f}",
                "heading_deg": "" if r.heading_deg is None else r.heading_deg,
                "captured_at": r.captured_at or "", "place_id": m.series or r.place_id or "",
                "role": m.role, "series": m.series, "member": m.member, "kind": m.kind,
                "position_source": m.position_source,
            })
    return files


def make_cross_capture(
    series: str | Path,
    distractors: str | Path | None,
    out_dir: str | Path,
    config: QueryRenderConfig = QueryRenderConfig(n_per_pano=6),
    threshold_m: float = CROSS_CAPTURE_THRESHOLD_M,
    keep_distractor_copies: bool = False,
    progress: bool = True,
    leave_out: str = "capture",
) -> Path:
    """Write the cross-capture dataset folder (see the module doc); returns its queries.csv.

    ``config.n_per_pano`` queries are rendered from each series member. ``leave_out``: what
    each query leaves out of the database, ``"capture"`` (its own member) or ``"series"``
    (every member of its series: the absent-place variant)."""
    if leave_out not in LEAVE_OUT:
        raise InvalidInputError(f"leave_out must be one of {', '.join(LEAVE_OUT)}, got {leave_out!r}",
                                field="leave_out")
    out_dir = Path(out_dir)
    members = load_series(series)
    others = load_distractors(distractors) if distractors is not None else []
    member_assets = {m.asset_id for m in members} | {m.member.lower() for m in members}
    copies = [d for d in others if d.asset_id in member_assets]
    if copies and not keep_distractor_copies:
        logger.info("left out %d distractor(s) that copy a series member: %s", len(copies),
                    ", ".join(d.record.name for d in copies))
        others = [d for d in others if d not in copies]
    database = members + others
    check_separation(database, threshold_m)

    (out_dir / "queries").mkdir(parents=True, exist_ok=True)
    files = _write_panoramas(database, out_dir)
    series_files = {}
    for m in members:
        series_files.setdefault(m.series, []).append(files[m.record.path.resolve()])
    rows = []
    for i, m in enumerate(tqdm(members, desc="rendering queries", unit="member",
                               disable=not progress)):
        pano_rgb = read_rgb(m.record.path)
        for query, jpeg in render_queries_for_panorama(pano_rgb, m.record, i, config):
            (out_dir / query.file).write_bytes(jpeg)
            row = asdict(query)
            row.update(
                # Members are not aligned to north: no heading to score on another member.
                heading_deg="",
                exclude_file=(files[m.record.path.resolve()] if leave_out == "capture"
                              else ";".join(series_files[m.series])),
                kind=m.kind, series=m.series, member=m.member,
                position_source=m.position_source,
            )
            rows.append(row)

    queries_csv = out_dir / "queries.csv"
    with queries_csv.open("w", newline="", encoding="utf-8") as fh:
        fh.write(CROSS_CAPTURE_COMMENT + "\n")
        writer = csv.DictWriter(fh, fieldnames=QUERY_FIELDS)
        writer.writeheader()
        writer.writerows(rows)

    series_info = {}
    for m in members:
        info = series_info.setdefault(m.series, {"kind": m.kind, "members": [],
                                                 "position_source": m.position_source,
                                                 "synthetic_positions": m.synthetic_position})
        info["members"].append(m.member)
    info = {
        "protocol": "cross-capture",
        "label": CROSS_CAPTURE_LABEL,
        "threshold_m": threshold_m,
        "correct": f"a member of the query's own series (every series member within "
                   f"{threshold_m:g} m of the others, everything else beyond)",
        "leave_out": leave_out,
        "series_source": str(series),
        "distractors_source": None if distractors is None else str(distractors),
        "n_members": len(members),
        "n_distractors": len(others),
        "distractor_copies_of_members": [d.record.name for d in copies],
        "distractor_copies_kept": bool(copies) and keep_distractor_copies,
        "n_queries": len(rows),
        "queries_per_kind": {k: sum(r["kind"] == k for r in rows)
                             for k in sorted({r["kind"] for r in rows})},
        # Which sets can test a stage that uses real distances between panoramas (neighbour
        # evidence): those whose positions are measured, not laid out by hand.
        "series_with_synthetic_positions": sorted(s for s, v in series_info.items()
                                                  if v["synthetic_positions"]),
        "distractor_positions": DISTRACTOR_POSITION_SOURCE,
        "series": series_info,
        "query_config": asdict(config),
    }
    (out_dir / DATASET_INFO_FILE).write_text(json.dumps(info, indent=2) + "\n")
    logger.info("wrote %d %s queries (%d members, %d distractors) to %s", len(rows),
                CROSS_CAPTURE_LABEL, len(members), len(others), queries_csv)
    return queries_csv
