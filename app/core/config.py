"""The one `Settings` object of panoloc.

Every setting is read from a `PANOLOC_<NAME>` environment variable or a `.env` file in the
working directory (`DATABASE_URL` is accepted without the prefix too). Code reaches settings
through `get_settings()` (the API through the `SettingsDep` dependency, so tests can override
it); nothing reads the environment anywhere else.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import AliasChoices, Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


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
    gem_p: float = Field(3.0, gt=0, description="GeM exponent p.")

    # --- panorama feature map and windows --------------------------------------------------
    pano_height_px: int = Field(
        768, ge=64, description="Panoramas are resized to H x 2H (a multiple of the stride)."
    )
    band_lat_deg: float = Field(
        55.0, gt=0, le=90, description="CNN runs on the band within ±this latitude."
    )
    window_fovs_deg: list[float] = Field([60.0, 90.0, 120.0], description="Window widths as FOVs.")
    window_stride_cells: int = Field(1, ge=1, description="Step between windows, in map cells.")
    window_wrap: bool = Field(True, description="Windows cross the ±180° seam.")

    # --- ranking -------------------------------------------------------------------------
    whitening: bool = Field(False, description="PCA-whiten descriptors (learned from the DB).")
    whitening_dim: int = Field(256, ge=8, description="Dimension kept by PCA-whitening.")
    # SQfp16: every window is compared (exhaustive, exact inner products) with the vectors
    # stored at float16: scores within 4e-5 of float32, half the memory, ~1.9x faster at 10k
    # panoramas (measured: bench/speed.py). "Flat" = float32; IVF/PQ strings = approximate.
    index_factory: str = Field(
        "SQfp16", description="FAISS factory string: SQfp16 (exhaustive), Flat, IVF1024,PQ32, ..."
    )
    index_nprobe: int = Field(16, ge=1, description="IVF lists visited per search.")
    # compact = coarse-to-fine (app/index/compact_index.py, docs/index-scale.md): ~1.2 KB of
    # RAM per panorama instead of 92 KB, windows memory-mapped from <data_dir>/index/.
    index_mode: Literal["exact", "compact"] = Field(
        "exact", description="exact: every window in RAM; compact: exact below "
        "index_compact_min_panoramas, then a coarse index + exact re-scoring from disk."
    )
    index_compact_min_panoramas: int = Field(
        20_000, ge=1, description="compact mode trains its coarse index at this many panoramas."
    )
    index_compact_factory: str = Field(
        "IVF{nlist},PQ32", description="FAISS factory of the coarse index ({nlist}: lists)."
    )
    index_compact_nlist: int = Field(0, ge=0, description="Coarse IVF lists; 0 = ~sqrt(vectors), <= 1024.")
    index_compact_nprobe: int = Field(16, ge=1, description="Coarse IVF lists visited per search.")
    index_compact_window_step: int = Field(
        6, ge=1, description="Every n-th window (per FOV, in yaw order) goes into the coarse index."
    )
    index_compact_candidates: int = Field(
        200, ge=1, description="Panoramas re-scored exactly after the coarse search."
    )
    default_query_fov_deg: float = Field(
        90.0, gt=0, lt=180, description="Query FOV when neither the request nor EXIF gives one."
    )
    # Defaults chosen by `panoloc eval run` (docs/eval-sanity.md): spatial re-scoring gave
    # the best R@1 and heading for ~5 ms; rendered verification cost ~230 ms for no gain there.
    spatial_rescoring: bool = Field(
        True, description="Re-score the top rerank_k by feature-map correlation (and heading)."
    )
    heading_verify: bool = Field(False, description="Verify top headings by rendered views.")
    heading_verify_results: int = Field(1, ge=0, description="How many top results to verify.")
    rerank_k: int = Field(10, ge=1, description="Candidates considered by re-ranking stages.")
    rerank_blend: float = Field(
        0.0, ge=0, le=1, description="0 = window score only, 1 = rendered-view score only."
    )
    position_merge_m: float = Field(3.0, ge=0, description="Panoramas closer are one position.")

    # --- worker and index freshness -------------------------------------------------------
    worker_lease_s: float = Field(60.0, gt=0, description="A job not renewed this long is re-claimed.")
    worker_poll_s: float = Field(0.5, gt=0, description="Idle worker polls the queue this often.")
    worker_max_attempts: int = Field(3, ge=1, description="Tries before a panorama is failed.")
    index_refresh_s: float = Field(1.0, gt=0, description="API polls the DB for changes.")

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
