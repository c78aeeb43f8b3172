"""Evaluation datasets: panoramas with positions, perspective queries with ground truth.

Format
------
A dataset is a folder holding two CSV files (UTF-8, header row, comma separated) and the
images they name::

    my-dataset/
        panoramas.csv      # the database
        queries.csv        # the query photos with their ground truth
        panos/...          # images, anywhere: paths are relative to the CSV's folder
        queries/...        #   (or absolute)

``panoramas.csv`` columns (only ``file``, ``lat``, ``lon`` are required; extra columns are
ignored, so the shared ``cc0-panoramas/manifest.csv`` is read as a panoramas.csv)::

    file          path of a 2:1 equirectangular image
    lat, lon      WGS84 degrees of the camera
    heading_deg   compass heading of the image's centre column (0 = north, clockwise);
                  empty = unknown (taken as 0, so headings are relative to the centre column)
    captured_at   ISO date, informational
    place_id      informational (several captures of one place may share it)

``queries.csv`` columns (``file``, ``lat``, ``lon`` required)::

    file          path of a perspective photo (JPEG/PNG/WebP)
    lat, lon      WGS84 degrees where the photo was taken
    heading_deg   compass heading of the photo's optical axis; empty = unknown (then no
                  heading error is measured for that query)
    fov_deg       horizontal field of view; empty = unknown (EXIF is tried, else the
                  service's default FOV)
    exclude_file  panoramas left OUT of the database for this query (``;``-separated paths,
                  resolved like ``file``; each must be a panorama of panoramas.csv): e.g.
                  the capture the query was rendered from
    kind          a group name (e.g. ``time_of_day``, ``viewpoint``): the report gives
                  Recall@N per kind as well as overall

A query is correct at N when one of the top-N panoramas lies within a distance threshold
of the query's position: 25 m, or the ``threshold_m`` of the folder's optional
``dataset.json`` (a dataset that knows its own correct radius), unless ``--threshold-m``
is given.

Lines starting with ``#`` are comments. A queries.csv whose queries were rendered from the
database panoramas themselves (``panoloc eval make-queries --sanity``) starts with the comment
line ``# SANITY CHECK (same capture) ...``; every report made on it carries that label, since
such numbers are NOT an accuracy of long-term localization. A cross-capture set
(``panoloc eval make-cross-capture``: queries rendered from one capture of a place, that
capture left out, another capture of the place to be found) starts with
``# CROSS-CAPTURE ...`` and its reports carry that label.

Public P2E datasets (e.g. Pitts250k-P2E, YQ360) are run the same way once on disk: write a
panoramas.csv for the database panoramas and a queries.csv for the query photos with their
GPS (and heading/FOV where known), then ``panoloc eval run FOLDER``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.core.manifest import line_error, read_manifest_csv
from app.exceptions import InvalidInputError

#: The comment line (and report label) of a same-capture query set.
SANITY_LABEL = "SANITY CHECK (same capture)"
SANITY_COMMENT = (
    f"# {SANITY_LABEL}: queries rendered from the database panoramas themselves; "
    "not an accuracy of long-term localization"
)

#: The comment line (and report label) of a cross-capture query set.
CROSS_CAPTURE_LABEL = "CROSS-CAPTURE (another capture of the same place)"
CROSS_CAPTURE_COMMENT = (
    f"# {CROSS_CAPTURE_LABEL}: each query rendered from one capture, that capture left out "
    "of the database (exclude_file); correct = another capture of the same place"
)
#: Optional file of a dataset folder: {"threshold_m": ...} and a description.
DATASET_INFO_FILE = "dataset.json"
DEFAULT_THRESHOLD_M = 25.0

PANORAMA_COLUMNS = ("file", "lat", "lon", "heading_deg", "captured_at", "place_id")
QUERY_COLUMNS = ("file", "lat", "lon", "heading_deg", "fov_deg")
REQUIRED_COLUMNS = ("file", "lat", "lon")


@dataclass(frozen=True)
class PanoramaRecord:
    path: Path
    lat: float
    lon: float
    heading_deg: float | None = None
    captured_at: str | None = None
    place_id: str | None = None

    @property
    def name(self) -> str:
        return self.path.name


@dataclass(frozen=True)
class QueryRecord:
    path: Path
    lat: float
    lon: float
    heading_deg: float | None = None
    fov_deg: float | None = None
    #: Extra columns of the CSV (e.g. ``source_file``, ``yaw_deg`` written by make-queries).
    extra: dict[str, str] = field(default_factory=dict, compare=False)

    @property
    def name(self) -> str:
        return self.path.name


@dataclass
class Dataset:
    root: Path
    panoramas: list[PanoramaRecord]
    queries: list[QueryRecord]
    sanity_check: bool = False
    cross_capture: bool = False
    #: The dataset's own correct radius (dataset.json), None = not given.
    threshold_m: float | None = None

    @property
    def label(self) -> str:
        if self.sanity_check:
            return SANITY_LABEL
        return CROSS_CAPTURE_LABEL if self.cross_capture else "real queries"

    def excluded_indices(self) -> list[frozenset[int]]:
        """Per query, the indices (into ``panoramas``) of its ``exclude_file`` panoramas."""
        index = {p.path.resolve(): i for i, p in enumerate(self.panoramas)}
        out = []
        for q in self.queries:
            names = [n.strip() for n in q.extra.get("exclude_file", "").split(";") if n.strip()]
            excluded = set()
            for name in names:
                path = Path(name) if Path(name).is_absolute() else self.root / name
                i = index.get(path.resolve())
                if i is None:
                    raise InvalidInputError(
                        f"query {q.name}: exclude_file {name!r} is not a panorama of "
                        f"{self.root / 'panoramas.csv'}", field="exclude_file")
                excluded.add(i)
            out.append(frozenset(excluded))
        return out

    @property
    def groups(self) -> list[str] | None:
        """Per query, its ``kind`` (None when the queries carry no kind column)."""
        kinds = [q.extra.get("kind", "") for q in self.queries]
        return kinds if any(kinds) else None


# --- CSV reading ---------------------------------------------------------------------------


def _float(row: dict[str, str], key: str, csv_path: Path, line: int, required: bool,
           lo: float | None = None, hi: float | None = None) -> float | None:
    raw = row.get(key, "")
    if raw == "":
        if required:
            raise line_error(csv_path, line, f"empty {key!r}", key)
        return None
    try:
        value = float(raw)
    except ValueError:
        raise line_error(csv_path, line, f"{key}={raw!r} is not a number", key) from None
    if not math.isfinite(value) or (lo is not None and value < lo) or (hi is not None and value > hi):
        raise line_error(csv_path, line, f"{key}={raw!r} is outside [{lo}, {hi}]", key)
    return value


def _image_path(row: dict[str, str], csv_path: Path, line: int, check_exists: bool) -> Path:
    raw = row.get("file", "")
    if not raw:
        raise line_error(csv_path, line, "empty 'file'", "file")
    path = Path(raw)
    if not path.is_absolute():
        path = csv_path.parent / path
    if check_exists and not path.is_file():
        raise line_error(csv_path, line, f"image {raw!r} not found (looked at {path})", "file")
    return path


def _csv_path(path: str | Path, default_name: str) -> Path:
    path = Path(path)
    return path / default_name if path.is_dir() else path


def load_panoramas(path: str | Path, check_files: bool = True) -> list[PanoramaRecord]:
    """Read a panoramas.csv (or a folder holding one; or the shared manifest.csv)."""
    csv_path = _csv_path(path, "panoramas.csv")
    records = []
    for line, row in read_manifest_csv(csv_path, REQUIRED_COLUMNS).rows:
        records.append(
            PanoramaRecord(
                path=_image_path(row, csv_path, line, check_files),
                lat=_float(row, "lat", csv_path, line, True, -90, 90),
                lon=_float(row, "lon", csv_path, line, True, -180, 180),
                heading_deg=_float(row, "heading_deg", csv_path, line, False),
                captured_at=row.get("captured_at") or None,
                place_id=row.get("place_id") or None,
            )
        )
    if not records:
        raise InvalidInputError(f"{csv_path} lists no panoramas")
    return records


def load_manifest(path: str | Path, check_files: bool = True) -> list[PanoramaRecord]:
    """The shared data's ``manifest.csv`` (a panoramas.csv with extra columns)."""
    csv_path = _csv_path(path, "manifest.csv")
    return load_panoramas(csv_path, check_files=check_files)


def load_queries(path: str | Path, check_files: bool = True) -> tuple[list[QueryRecord], bool]:
    """Read a queries.csv (or a folder holding one) -> (queries, is_sanity_check)."""
    csv_path = _csv_path(path, "queries.csv")
    table = read_manifest_csv(csv_path, REQUIRED_COLUMNS)
    sanity = any(SANITY_LABEL in c for c in table.comments)
    records = []
    for line, row in table.rows:
        fov = _float(row, "fov_deg", csv_path, line, False, 1e-3, 179.9)
        records.append(
            QueryRecord(
                path=_image_path(row, csv_path, line, check_files),
                lat=_float(row, "lat", csv_path, line, True, -90, 90),
                lon=_float(row, "lon", csv_path, line, True, -180, 180),
                heading_deg=_float(row, "heading_deg", csv_path, line, False),
                fov_deg=fov,
                extra={k: v for k, v in row.items() if k not in QUERY_COLUMNS},
            )
        )
    if not records:
        raise InvalidInputError(f"{csv_path} lists no queries")
    return records, sanity


def load_dataset(root: str | Path, check_files: bool = True) -> Dataset:
    """A dataset folder with panoramas.csv and queries.csv."""
    root = Path(root)
    if not root.is_dir():
        raise InvalidInputError(f"dataset folder {root} does not exist")
    panoramas = load_panoramas(root / "panoramas.csv", check_files)
    queries, sanity = load_queries(root / "queries.csv", check_files)
    head = (root / "queries.csv").read_text(encoding="utf-8-sig").splitlines()
    cross = any(ln.lstrip().startswith("#") and CROSS_CAPTURE_LABEL in ln for ln in head)
    ds = Dataset(root=root, panoramas=panoramas, queries=queries, sanity_check=sanity,
                 cross_capture=cross and not sanity, threshold_m=_info_threshold_m(root))
    ds.excluded_indices()  # a bad exclude_file fails here, before any work
    return ds


def _info_threshold_m(root: Path) -> float | None:
    """``threshold_m`` of ``root/dataset.json`` (None when there is no such file or key)."""
    path = root / DATASET_INFO_FILE
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise InvalidInputError(f"{path} is not valid JSON: {exc}") from None
    value = info.get("threshold_m") if isinstance(info, dict) else None
    if value is None:
        return None
    if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise InvalidInputError(f"{path}: threshold_m={value!r} must be a positive number",
                                field="threshold_m")
    return float(value)


# --- geometry --------------------------------------------------------------------------------

def heading_error_deg(a_deg, b_deg):
    """Circular absolute difference of two headings, in [0, 180]."""
    d = np.abs((np.asarray(a_deg, dtype=float) - np.asarray(b_deg, dtype=float)) % 360.0)
    return np.minimum(d, 360.0 - d)
