"""Render perspective query photos with ground truth from equirectangular panoramas.

Each query is a gnomonic view (``app.vision.projection.render_perspective``) at a random
yaw (uniform, but never within ``min_yaw_offset_deg`` of a multiple of 45°, where the 4/8
rendered views of the baselines would match it perfectly), pitch within ±``max_pitch_deg``,
horizontal FOV within ``fov_range_deg``, aspect 4:3, followed by a photometric change
(gamma, colour cast, Gaussian blur, noise, JPEG re-encoding). Every random draw comes from
``numpy.random.default_rng([seed, panorama_index, query_index])``: the same seed gives the
same queries, whatever the order or number of panoramas processed.

Ground truth: the query's lat/lon are those of the panorama it was rendered from, its
compass heading is ``(pano_heading_deg or 0) + yaw_deg`` (the eval ingests a panorama of
unknown heading with heading 0, so the relative heading is still measured).

Rendering from the database panoramas themselves (``sanity=True``) is a sanity check only:
queries.csv then starts with the ``SANITY CHECK (same capture)`` comment line.
"""

from __future__ import annotations

import csv
import json
import logging
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from app.eval.dataset import (
    SANITY_COMMENT,
    SANITY_LABEL,
    PanoramaRecord,
    load_panoramas,
)
from app.exceptions import InvalidInputError
from app.vision.projection import render_perspective

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class QueryRenderConfig:
    n_per_pano: int = 2
    seed: int = 0
    width_px: int = 640
    aspect: float = 4 / 3
    fov_range_deg: tuple[float, float] = (60.0, 100.0)
    max_pitch_deg: float = 10.0
    min_yaw_offset_deg: float = 3.0  # from any multiple of 45°
    gamma_range: tuple[float, float] = (0.7, 1.4)
    colour_gain_range: tuple[float, float] = (0.88, 1.12)
    blur_sigma_range_px: tuple[float, float] = (0.0, 1.5)
    noise_sigma_range: tuple[float, float] = (0.0, 6.0)  # on 0..255
    jpeg_quality_range: tuple[int, int] = (50, 95)

    @property
    def height_px(self) -> int:
        return int(round(self.width_px / self.aspect))


@dataclass(frozen=True)
class RenderedQuery:
    file: str
    lat: float
    lon: float
    heading_deg: float
    fov_deg: float
    yaw_deg: float
    pitch_deg: float
    source_file: str
    gamma: float
    blur_sigma_px: float
    noise_sigma: float
    jpeg_quality: int


def read_rgb(path: Path) -> np.ndarray:
    """An image file -> H x W x 3 uint8 RGB (InvalidInputError when unreadable)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InvalidInputError(f"cannot read image {path}", field="file")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def draw_yaw_deg(rng: np.random.Generator, min_offset_deg: float) -> float:
    """Uniform yaw in [-180, 180), rejecting yaws within ``min_offset_deg`` of k * 45°."""
    while True:
        yaw = float(rng.uniform(-180.0, 180.0))
        offset = abs(((yaw + 22.5) % 45.0) - 22.5)
        if offset >= min_offset_deg:
            return yaw


def photometric_change(
    rgb: np.ndarray, rng: np.random.Generator, config: QueryRenderConfig
) -> tuple[bytes, dict[str, float]]:
    """Gamma, colour cast, blur, noise, then JPEG -> (jpeg bytes, parameters drawn)."""
    gamma = float(rng.uniform(*config.gamma_range))
    gains = rng.uniform(*config.colour_gain_range, size=3)
    blur_sigma = float(rng.uniform(*config.blur_sigma_range_px))
    noise_sigma = float(rng.uniform(*config.noise_sigma_range))
    quality = int(rng.integers(config.jpeg_quality_range[0], config.jpeg_quality_range[1] + 1))

    x = rgb.astype(np.float32) / 255.0
    x = np.power(x, gamma) * gains[None, None, :].astype(np.float32)
    if blur_sigma > 0.3:
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=blur_sigma)
    x = x * 255.0 + rng.normal(0.0, noise_sigma, size=x.shape).astype(np.float32)
    out = np.clip(np.rint(x), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:  # pragma: no cover - cv2 failure
        raise RuntimeError("JPEG encoding failed")
    params = {"gamma": gamma, "blur_sigma_px": blur_sigma, "noise_sigma": noise_sigma,
              "jpeg_quality": quality}
    return buf.tobytes(), params


def render_queries_for_panorama(
    pano_rgb: np.ndarray, record: PanoramaRecord, pano_index: int, config: QueryRenderConfig,
) -> list[tuple[RenderedQuery, bytes]]:
    """The ``config.n_per_pano`` queries of one panorama (file names relative to the out dir)."""
    out = []
    stem = record.path.stem
    for j in range(config.n_per_pano):
        rng = np.random.default_rng([config.seed, pano_index, j])
        yaw = draw_yaw_deg(rng, config.min_yaw_offset_deg)
        pitch = float(rng.uniform(-config.max_pitch_deg, config.max_pitch_deg))
        fov = float(rng.uniform(*config.fov_range_deg))
        view = render_perspective(pano_rgb, yaw, pitch, fov, config.width_px, config.height_px)
        jpeg, params = photometric_change(view, rng, config)
        heading = ((record.heading_deg or 0.0) + yaw) % 360.0
        query = RenderedQuery(
            file=f"queries/{pano_index:04d}_{stem}_{j}.jpg",
            lat=record.lat,
            lon=record.lon,
            heading_deg=round(heading, 3),
            fov_deg=round(fov, 3),
            yaw_deg=round(yaw, 3),
            pitch_deg=round(pitch, 3),
            source_file=record.path.name,
            gamma=round(params["gamma"], 4),
            blur_sigma_px=round(params["blur_sigma_px"], 4),
            noise_sigma=round(params["noise_sigma"], 4),
            jpeg_quality=params["jpeg_quality"],
        )
        out.append((query, jpeg))
    return out


def _relpath(path: Path, start: Path) -> str:
    try:
        return os.path.relpath(path.resolve(), start.resolve())
    except ValueError:  # different drives (Windows)
        return str(path.resolve())


def write_panoramas_csv(records: list[PanoramaRecord], out_dir: Path) -> Path:
    """The database as out_dir/panoramas.csv, image paths relative to out_dir."""
    path = out_dir / "panoramas.csv"
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(["file", "lat", "lon", "heading_deg", "captured_at", "place_id"])
        for r in records:
            writer.writerow([
                _relpath(r.path, out_dir), f"{r.lat:.7f}", f"{r.lon:.7f}",
                "" if r.heading_deg is None else r.heading_deg, r.captured_at or "",
                r.place_id or "",
            ])
    return path


def make_queries(
    panoramas: str | Path,
    out_dir: str | Path,
    config: QueryRenderConfig = QueryRenderConfig(),
    sanity: bool = False,
    render_from: str | Path | None = None,
    progress: bool = True,
) -> Path:
    """Write a dataset folder: ``queries.csv`` + ``queries/*.jpg`` + ``panoramas.csv``.

    ``panoramas``: the database (a panoramas.csv, a folder with one, or the shared
    manifest.csv). Queries are rendered from ``render_from`` (another capture of the same
    places) or, with ``sanity=True``, from the database panoramas themselves.
    Returns the path of queries.csv.
    """
    out_dir = Path(out_dir)
    db_path = Path(panoramas)
    if db_path.is_dir() and not (db_path / "panoramas.csv").exists() and (db_path / "manifest.csv").exists():
        db_path = db_path / "manifest.csv"
    database = load_panoramas(db_path)
    if render_from is None and not sanity:
        raise InvalidInputError(
            "queries need a source: pass --render-from with another capture of the same places, "
            "or --sanity to render them from the database panoramas themselves (sanity check only)"
        )
    sources = database if render_from is None else load_panoramas(render_from)
    if not sanity and {p.path.resolve() for p in sources} & {p.path.resolve() for p in database}:
        logger.warning("query source shares images with the database: labelled %s", SANITY_LABEL)
        sanity = True

    (out_dir / "queries").mkdir(parents=True, exist_ok=True)
    write_panoramas_csv(database, out_dir)
    rows: list[RenderedQuery] = []
    for i, record in enumerate(tqdm(sources, desc="rendering queries", unit="pano",
                                    disable=not progress)):
        pano_rgb = read_rgb(record.path)
        for query, jpeg in render_queries_for_panorama(pano_rgb, record, i, config):
            (out_dir / query.file).write_bytes(jpeg)
            rows.append(query)

    queries_csv = out_dir / "queries.csv"
    fields = list(asdict(rows[0]).keys())
    with queries_csv.open("w", newline="", encoding="utf-8") as fh:
        if sanity:
            fh.write(SANITY_COMMENT + "\n")
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        for q in rows:
            writer.writerow(asdict(q))
    meta = {
        "sanity_check": sanity,
        "label": SANITY_LABEL if sanity else "queries rendered from another capture",
        "database": str(db_path),
        "render_from": None if render_from is None else str(render_from),
        "n_queries": len(rows),
        "config": asdict(config),
    }
    (out_dir / "queries_meta.json").write_text(json.dumps(meta, indent=2))
    logger.info("wrote %d queries to %s%s", len(rows), queries_csv,
                f" ({SANITY_LABEL})" if sanity else "")
    return queries_csv
