"""The one `Settings` object of panoloc.

Every setting is read from a `PANOLOC_<NAME>` environment variable or a `.env` file in the
working directory (`DATABASE_URL` is accepted without the prefix too). Code reaches settings
through `get_settings()` (the API through the `SettingsDep` dependency, fed by
`create_app(settings)`, so tests pass their own); nothing reads the environment anywhere else.

Where a setting means the same as an option of the vision core (panorama size, windows,
pooling, ranking), its default is read from that option's own default, written once there.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import AliasChoices, Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from app.vision.localize import RankOptions
from app.vision.panorama import PanoramaConfig
from app.vision.pooling import GeM
from app.vision.query import DEFAULT_QUERY_FOV_DEG
from app.vision.whitening import DEFAULT_DIM as DEFAULT_WHITENING_DIM
from app.vision.windows import WindowConfig

_PANORAMA, _WINDOWS, _RANK = PanoramaConfig(), WindowConfig(), RankOptions()


class Settings(BaseSettings):
    model_config = SettingsConfigDict(
        env_prefix="PANOLOC_", env_file=".env", extra="ignore", populate_by_name=True
    )

    # --- storage -------------------------------------------------------------------------
    data_dir: Path = Field(Path("./data"), description="Holds the DB, images, descriptors and index.")
    database_url: str | None = Field(
        None,
        validation_alias=AliasChoices("PANOLOC_DATABASE_URL", "DATABASE_URL", "database_url"),
        description="SQLAlchemy URL; default: SQLite file `<data_dir>/panoloc.db`.",
    )
    sqlite_busy_timeout_ms: int = Field(30_000, ge=0, description="SQLite waits this long for a lock.")

    # --- security and limits --------------------------------------------------------------
    api_key: SecretStr | None = Field(None, description="If set, write endpoints need X-API-Key.")
    query_api_key: SecretStr | None = Field(
        None, description="If set, POST /query needs X-API-Key equal to it (or to api_key)."
    )
    max_upload_bytes: int = Field(50 * 1024 * 1024, gt=0, description="Largest accepted upload.")
    max_panorama_pixels: int = Field(
        8192 * 4096, gt=0, description="Largest panorama, width*height, checked from the header."
    )
    max_query_pixels: int = Field(
        6000 * 6000, gt=0, description="Largest query photo, width*height, checked from the header."
    )
    aspect_tolerance: float = Field(0.02, ge=0, description="Allowed deviation from 2:1.")

    # --- model ----------------------------------------------------------------------------
    backbone: str = Field("efficientnet-lite0", description="Registered backbone name.")
    backbone_weights: Path | None = Field(
        None, description="Weights file; required for vgg16/resnet50, optional for lite0."
    )
    backbone_layer: str | None = Field(
        None,
        description="Feature layer where the backbone has a choice: efficientnet-lite0 "
        "head|blocks, resnet50 layer3|layer4; empty = the backbone's default.",
    )
    device: str = Field("cpu", description="torch device, e.g. cpu or cuda.")
    pooling: Literal["gem", "mac", "rmac"] = Field("gem", description="Window pooling: gem, mac or rmac.")
    gem_p: float = Field(
        GeM.default_conf["p"], gt=0,
        description="GeM exponent p; not set: the checkpoint's learned p when it has one.",
    )

    # --- panorama feature map and windows --------------------------------------------------
    pano_height_px: int = Field(
        _PANORAMA.height_px, ge=64,
        description="Panoramas are resized to H x 2H (a multiple of the stride).",
    )
    band_lat_deg: float = Field(
        _PANORAMA.band_lat_deg, gt=0, le=90,
        description="CNN runs on the band within ±this latitude.",
    )
    window_fovs_deg: list[float] = Field(
        list(_WINDOWS.fovs_deg), description="Window widths as FOVs."
    )
    window_stride_cells: int = Field(
        _WINDOWS.stride_cells, ge=1, description="Step between windows, in map cells."
    )
    window_wrap: bool = Field(_WINDOWS.wrap, description="Windows cross the ±180° seam.")

    # --- ranking -------------------------------------------------------------------------
    whitening: bool = Field(False, description="PCA-whiten descriptors (learned from the DB).")
    whitening_dim: int = Field(
        DEFAULT_WHITENING_DIM, ge=8, description="Dimension kept by PCA-whitening."
    )
    # SQfp16: every window is compared (exhaustive, exact inner products) with the vectors
    # stored at float16: scores within 4e-5 of float32, half the memory, ~1.9x faster at 10k
    # panoramas (measured: bench/speed.py). "Flat" = float32; IVF/PQ strings = approximate.
    index_factory: str = Field(
        "SQfp16", description="FAISS factory string: SQfp16 (exhaustive), Flat, IVF1024,PQ32, ..."
    )
    index_nprobe: int = Field(16, ge=1, description="IVF lists visited per search.")
    default_query_fov_deg: float = Field(
        DEFAULT_QUERY_FOV_DEG, gt=0, lt=180,
        description="Query FOV when neither the request nor EXIF gives one.",
    )
    # Defaults chosen by `panoloc eval run` (docs/eval-sanity.md): spatial re-scoring gave
    # the best R@1 and heading for ~5 ms; rendered verification cost ~230 ms for no gain there.
    # So these two differ from RankOptions' own defaults on purpose; the others are its.
    spatial_rescoring: bool = Field(
        True, description="Re-score every candidate by feature-map correlation (and heading)."
    )
    heading_verify: bool = Field(False, description="Verify top headings by rendered views.")
    heading_verify_results: int = Field(
        _RANK.heading_verify_results, ge=0, description="How many top results to verify."
    )
    rerank_k: int = Field(
        _RANK.rerank_k, ge=1, description="Candidates considered by re-ranking stages."
    )
    rerank_blend: float = Field(
        _RANK.rerank_blend, ge=0, le=1,
        description="0 = window score only, 1 = rendered-view score only.",
    )
    position_merge_m: float = Field(3.0, ge=0, description="Panoramas closer are one position.")
    neighbour_fusion: bool = Field(
        True, description="Break near-ties by evidence from neighbouring panoramas."
    )
    fusion_correlation: float = Field(
        _RANK.fusion_correlation, ge=0, le=1,
        description="Share of a neighbour's evidence that repeats a candidate's own (0-1).",
    )

    # --- worker and index freshness -------------------------------------------------------
    worker_lease_s: float = Field(60.0, gt=0, description="A job not renewed this long is re-claimed.")
    worker_poll_s: float = Field(0.5, gt=0, description="Idle worker polls the queue this often.")
    worker_max_attempts: int = Field(3, ge=1, description="Tries before a panorama is failed.")
    index_refresh_s: float = Field(1.0, gt=0, description="API polls the DB for changes.")

    map_tile_url: str | None = Field(
        None,
        description="Base-map tile URL of the web page, e.g. "
        "https://tile.openstreetmap.org/{z}/{x}/{y}.png; unset: none (the page works offline).",
    )

    log_level: str = Field("INFO", description="Python logging level.")

    @field_validator("window_fovs_deg")
    @classmethod
    def _fovs_in_range(cls, value: list[float]) -> list[float]:
        if not value or any(not 0 < f < 360 for f in value):
            raise ValueError("window_fovs_deg must be a non-empty list of FOVs in (0, 360)")
        return sorted(value)

    # Derived paths: one data directory holds everything.
    @property
    def sqlalchemy_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'panoloc.db').as_posix()}"

    @property
    def images_dir(self) -> Path:
        return self.data_dir / "images"

    @property
    def descriptors_dir(self) -> Path:
        return self.data_dir / "descriptors"

    @property
    def index_dir(self) -> Path:
        return self.data_dir / "index"

    @property
    def uploads_tmp_dir(self) -> Path:
        return self.data_dir / "tmp"


@lru_cache
def get_settings() -> Settings:
    return Settings()


def settings_markdown_table() -> str:
    """The README's configuration table, made from the fields above (a test keeps the README
    equal to it, so the docs cannot drift from the code)."""
    rows = ["| Environment variable | Default | What it does |", "|---|---|---|"]
    for name, field in Settings.model_fields.items():
        env = f"`PANOLOC_{name.upper()}`"
        if name == "database_url":
            env = "`DATABASE_URL` or `PANOLOC_DATABASE_URL`"
        default = field.default
        if default is None:
            shown = "—"
        elif isinstance(default, list):
            shown = ",".join(f"{x:g}" for x in default)
        else:
            shown = str(default)
        description = (field.description or "").replace("|", "\\|")
        rows.append(f"| {env} | `{shown}` | {description} |")
    return "\n".join(rows)
