"""The one `Settings` object of panoloc.

Every setting is read from a `PANOLOC_<NAME>` environment variable or a `.env` file in the
working directory (`DATABASE_URL` is accepted without the prefix too). Code reaches settings
through `get_settings()` (the API through the `SettingsDep` dependency, fed by
`create_app(settings)`, so tests pass their own); nothing reads the environment anywhere else.

Where a setting means the same as an option of the vision core (panorama size, windows,
pooling, ranking), its default is read from that option's own default, written once there.
"""

from __future__ import annotations

import json
import logging
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AliasChoices, Field, SecretStr, ValidationInfo, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from app.vision.panorama import ASPECT_TOLERANCE, PanoramaConfig
from app.vision.pooling import GeM
from app.vision.query import DEFAULT_QUERY_FOV_DEG
from app.vision.ranking.candidates import RankOptions
from app.vision.ranking.confidence import DEFAULT_PRIOR_PRESENT
from app.vision.whitening import DEFAULT_DIM as DEFAULT_WHITENING_DIM
from app.vision.windows import WindowConfig

logger = logging.getLogger(__name__)

_PANORAMA, _WINDOWS, _RANK = PanoramaConfig(), WindowConfig(), RankOptions()
_VERIFY = _RANK.verify_config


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
    upload_spool_dir: Path | None = Field(
        None,
        description="Where a request's uploaded file is spooled while the form is parsed (those "
        "over 1 MB go to disk); default `<data_dir>/tmp`, never the system temp dir.",
    )

    # --- security and limits --------------------------------------------------------------
    api_key: SecretStr | None = Field(
        None, description="If set, write endpoints need X-API-Key (empty = unset, with a warning)."
    )
    query_api_key: SecretStr | None = Field(
        None, description="If set, POST /query needs X-API-Key equal to it (or to api_key)."
    )
    read_api_key: SecretStr | None = Field(
        None, description="If set, reads (GET /panoramas..., views, /metrics) need X-API-Key "
        "equal to it, to query_api_key or to api_key; unset: reads are public.",
    )
    cors_allow_origins: Annotated[list[str], NoDecode] = Field(
        [], description="Web origins allowed to call the API from a browser (CORS), "
        "comma-separated, e.g. https://maps.example.org; empty: no CORS headers.",
    )
    max_upload_bytes: int = Field(50 * 1024 * 1024, gt=0, description="Largest accepted upload.")
    max_panorama_pixels: int = Field(
        8192 * 4096, gt=0, description="Largest panorama, width*height, checked from the header."
    )
    max_query_pixels: int = Field(
        6000 * 6000, gt=0, description="Largest query photo, width*height, checked from the header."
    )
    # The query is resized to the panoramas' pixels per degree keeping its aspect, so a thin
    # strip becomes huge (10x1000 px -> 384x38400 px: 22 s and +2.8 GB): both limits below
    # bound the CNN's work per query; beyond them a query is refused with a 422.
    max_query_aspect: float = Field(
        4.0, ge=1,
        description="Longest side / shortest side of a query photo (after EXIF rotation).",
    )
    # 1 Mpx holds a 9:16 portrait photo at the widest FOV (170°) of the default 1536 px wide
    # panoramas (736 x 1280 px): Lite0 takes 1.5-2 s for it on one CPU thread and the
    # process peaks at ~0.7 GB (measured); at 2 Mpx it was 5 s and 1 GB.
    max_query_resized_pixels: int = Field(
        1_000_000, gt=0,
        description="Largest query photo, width*height, once resized to the panoramas' scale.",
    )
    max_view_width_px: int = Field(
        2048, ge=16, description="Widest rendered view (GET /panoramas/{id}/view, 4:3)."
    )
    aspect_tolerance: float = Field(
        ASPECT_TOLERANCE, ge=0, description="Allowed relative deviation from 2:1."
    )
    min_panorama_height_px: int = Field(
        64, ge=1, description="Smallest panorama height (px, after EXIF rotation); width is 2x."
    )
    max_pending_queries: int = Field(
        16, ge=1, description="Queries admitted at once (running or waiting for the model); "
        "more get 503 with Retry-After.",
    )
    # Bytes in flight, estimated from each image's header before it is decoded (the upload,
    # the decode's peak, a view's rendering): with the default, 16 queries at once stayed
    # under +0.6 GB (bench/request_memory.py).
    memory_budget_mb: int = Field(
        1024, ge=64, le=1 << 20, description="Memory that queries and views in flight may "
        "hold together (MB); what does not fit gets 503 with Retry-After.",
    )
    # A WebP, an interlaced PNG and a 16-bit RGB(A) PNG cannot be decoded at reduced scale (a
    # 6000 x 6000 WebP with alpha took +276 MB): a photo whose decode would hold more is
    # refused (413) from its header; JPEG and other PNGs are decoded small and never are.
    max_query_decode_mb: int = Field(
        150, ge=16, le=1 << 20, description="Largest decode of one query photo (MB), "
        "estimated from its header; more gets 413.",
    )
    view_cache_mb: int = Field(
        256, ge=0, le=1 << 20, description="Downscaled panoramas kept for views and "
        "rendered re-ranking (MB; 0: none kept).",
    )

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
    # Measured 2026-12-24 on two 2-core AMD EPYCs with AVX512-BF16: bfloat16 ingests 1.57-1.66x
    # faster (two workers: 4.70 vs 2.99 panoramas/s on one, 14.66 vs 8.82 on the other), the
    # shared benchmarks' R@1 the same within a query or two, R@5 1-4 queries of 216 lower
    # (README "Speed", bench/cnn_dtype.py). float32 stays the default: accuracy first, and
    # float32 reaches 4 panoramas/s on the second machine. Without native bfloat16 oneDNN would
    # emulate it (untimed: no such CPU here), hence float32 there under auto.
    cnn_dtype: Literal["float32", "bfloat16", "auto"] = Field(
        "float32",
        description="Precision the CNN computes in; auto: bfloat16 on a CPU that computes it "
        "natively (AVX512-BF16 or AMX: ingestion ~1.6x faster), float32 elsewhere (GPUs included). "
        "Not in the descriptors' fingerprint: the two agree within a window cosine of 0.99 (median 0.9995).",
    )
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
    # Measured (issue 10): never lowered R@1 on any benchmark, heading error 0.9 -> 0.02 deg
    # where a candidate verifies; ~8-17 ms CPU per query, ~120 ms and 63 KB per panorama.
    geometric_verification: bool = Field(
        _RANK.geometric_verification,
        description="Verify the top verify_k by local features (SIFT) and a robust geometric "
        "fit: decisively verified ones move first, with the fitted heading. Panoramas are "
        "ingested with local features while it is on.",
    )
    verify_k: int = Field(_RANK.verify_k, ge=1, description="Candidates geometrically verified.")
    verify_min_inliers: int = Field(
        _VERIFY.min_inliers, ge=0,
        description="Geometric verification: a candidate is verified with at least this many "
        "inliers ...",
    )
    verify_z_min: float = Field(
        _VERIFY.z_min, ge=0,
        description="... and at least this many robust deviations above the median inliers of the "
        "other verified candidates (their chance level).",
    )
    position_merge_m: float = Field(3.0, ge=0, description="Panoramas closer are one position.")
    neighbour_fusion: bool = Field(
        True, description="Break near-ties by evidence from neighbouring panoramas."
    )
    fusion_correlation: float = Field(
        _RANK.fusion_correlation, ge=0, le=1,
        description="Share of a neighbour's evidence that repeats a candidate's own (0-1).",
    )
    confidence_prior_present: float = Field(
        DEFAULT_PRIOR_PRESENT, gt=0, lt=1,
        description="Share of queries whose place the database holds, assumed by confidence "
        "(0-1 exclusive): its P(present | best score) factor, see app/vision/ranking/confidence.py.",
    )

    # --- self-evaluation (`panoloc eval self`, GET /stats/accuracy) ---------------------------
    self_eval_max_panoramas: int = Field(
        200, ge=1, le=100_000,
        description="Self-evaluation: panoramas held out (sampled among those with a "
        "neighbour), 1-100000.",
    )
    self_eval_crops_per_size: int = Field(
        2, ge=1, le=50,
        description="Self-evaluation: query crops per held-out panorama at each width (250 "
        "and 640 px), 1-50.",
    )
    self_eval_seed: int = Field(
        0, ge=0, le=2**32 - 1, description="Self-evaluation: seed of the sample and the crops."
    )
    self_eval_neighbour_radius_m: float = Field(
        0.0, ge=0, le=1000,
        description="Self-evaluation: panoramas this close (m) are neighbours, 0-1000; 0 = "
        "auto: 0.9 x the median nearest-neighbour spacing, within 15-100 m.",
    )

    # --- learned whitening of the database (issue 19; app/services/learned.py) ----------------
    learned_whitening: Literal["auto", "on", "off"] = Field(
        "auto",
        description="Learned whitening from neighbouring captures: auto = used only when the "
        "self-evaluation shows it wins (panoloc eval learn, or the background learner); on = "
        "the latest fit whatever the decision; off = never.",
    )
    learned_weight: float = Field(
        _RANK.learned_weight, ge=0, le=1,
        description="Weight of the learned cosine in every window score (0-1).",
    )
    learned_shrinkage: float = Field(
        0.1, ge=0, le=1,
        description="Shrinkage of the pair-difference covariance toward the identity (0-1).",
    )
    learned_dim: int = Field(
        0, ge=0, le=4096, description="Dimensions the learned whitening keeps; 0 = all."
    )
    learned_radius_m: float = Field(
        15.0, gt=0, le=1000,
        description="Panoramas this close (m) give the learned whitening its pairs (0-1000).",
    )
    learned_pairs: Literal["all", "cross-date"] = Field(
        "all", description="Pairs from all neighbours, or only from captures of other dates."
    )
    learned_min_pairs: int = Field(
        50, ge=1, le=10_000_000,
        description="Fewer matching window pairs than this: no fit, today's ranking kept.",
    )
    learned_max_panorama_pairs: int = Field(
        2000, ge=1, le=1_000_000,
        description="Neighbouring panorama pairs read per fit at most (a seeded sample).",
    )
    learned_refit_share: float = Field(
        0.1, gt=0, le=10,
        description="Learn again when the ready count moved by this share since the last fit.",
    )
    learned_check_s: float = Field(
        60.0, ge=0, le=86_400,
        description="The API's background learner checks this often whether to learn (and "
        "only while no upload is queued or processing); 0 = no background learner.",
    )

    # --- index -------------------------------------------------------------------------
    # SQfp16: every window is compared (exhaustive, exact inner products) with the vectors
    # stored at float16: scores within 4e-5 of float32, half the memory, ~1.9x faster at 10k
    # panoramas (measured: bench/speed.py). "Flat" = float32; IVF/PQ strings = approximate.
    index_factory: str = Field(
        "SQfp16", description="FAISS factory string: SQfp16 (exhaustive), Flat, IVF1024,PQ32, ..."
    )
    index_nprobe: int = Field(16, ge=1, description="IVF lists visited per search.")
    # compact = coarse-to-fine (app/index/faiss/compact.py, docs/index-scale.md): ~1.2 KB of
    # RAM per panorama instead of 92 KB, windows memory-mapped from <data_dir>/index/.
    index_mode: Literal["exact", "compact"] = Field(
        "exact", description="exact: every window in RAM; compact: exact below "
        "index_compact_min_panoramas, then a coarse index + exact re-scoring from disk."
    )
    index_compact_min_panoramas: int = Field(
        20_000, ge=1, description="compact mode trains its coarse index at this many panoramas."
    )
    index_compact_factory: str = Field(
        "IVF{nlist},PQ32",
        description="FAISS factory of the coarse index ({nlist}: lists; e.g. PQ64x4fs: 4-bit "
        "fast-scan codes, faster, less recall at 1M: docs/index-scale.md).",
    )
    index_compact_nlist: int = Field(0, ge=0, description="Coarse IVF lists; 0 = ~sqrt(vectors), <= 1024.")
    index_compact_nprobe: int = Field(
        0, ge=0, description="Coarse IVF lists visited per search; 0 = 1/16 of the lists, at least 16 "
        "(16 at 10k panoramas, 64 from ~100k: docs/index-scale.md)."
    )
    index_compact_window_step: int = Field(
        6, ge=1, description="Every n-th window (per FOV, in yaw order) goes into the coarse index."
    )
    index_compact_candidates: int = Field(
        200, ge=1, description="Panoramas re-scored exactly after the coarse search."
    )
    # Milvus instead of in-process FAISS (app/index/milvus/backend.py): several API processes
    # share one collection; the GPS prior is a filter expression in the engine.
    index_uri: str = Field(
        "", description="Milvus index: a path ending in `.db` runs the embedded milvus-lite "
        "engine, `http://host:19530` talks to a Milvus server; empty: in-process FAISS "
        "(index_mode).",
    )
    index_token: SecretStr | None = Field(
        None, description="Milvus credentials (`user:password` or an API key), if it needs them."
    )
    index_collection: str = Field(
        "panoloc_windows", pattern=r"^[A-Za-z_][A-Za-z0-9_]{0,254}$",
        description="Milvus collection of the window vectors (one row per window).",
    )
    index_milvus_index_type: Literal["HNSW", "IVF_FLAT", "FLAT"] = Field(
        "HNSW", description="Vector index of the collection on a Milvus server, made when the "
        "collection is created (milvus-lite: always FLAT, exact).",
    )
    index_timeout_s: float = Field(10.0, gt=0, description="Milvus connection and call timeout.")
    index_refresh_s: float = Field(1.0, gt=0, description="API polls the DB for changes.")

    # --- worker and background loops -------------------------------------------------------
    worker_lease_s: float = Field(60.0, gt=0, description="A job not renewed this long is re-claimed.")
    worker_poll_s: float = Field(0.5, gt=0, description="Idle worker polls the queue this often.")
    worker_max_attempts: int = Field(3, ge=1, description="Tries before a panorama is failed.")
    worker_batch_size: int = Field(
        0, ge=0, le=256,
        description="Panoramas a worker claims and runs through the CNN at once (one call); "
        "0 = 1 on the CPU (no faster there), 8 on a GPU.",
    )
    # 1: one worker per core scales best (2-thread torch on this 2-core VM cost 2-3x the
    # CPU per panorama, bench/ingest_throughput.py); a worker's SIFT runs on a second thread.
    worker_threads: int = Field(
        1, ge=0,
        description="torch and OpenCV threads of a standalone worker process (run one worker "
        "per core); 0 = the libraries' default, every core.",
    )
    worker_retry_backoff_s: float = Field(
        1.0, gt=0,
        description="First pause after a storage error (disk full, read-only); doubles each "
        "time. Such errors are retried, not counted as attempts.",
    )
    worker_retry_backoff_max_s: float = Field(
        60.0, gt=0, description="Longest pause between retries after storage errors."
    )
    reconcile_interval_s: float = Field(
        600.0, gt=0,
        description="API checks files against the DB this often (and at start): orphans "
        "removed, ready rows without descriptors re-queued.",
    )
    orphan_grace_s: float = Field(
        900.0, ge=0,
        description="Temporary files and images without a row are removed once this old.",
    )
    worker_metrics_port: int | None = Field(
        None, ge=1, le=65535,
        description="A standalone worker serves its Prometheus metrics on this port (127.0.0.1"
        " unless worker_metrics_host); unset: none.",
    )
    worker_metrics_host: str = Field("127.0.0.1", description="Address of the worker's metrics.")

    # --- HTTP server (`panoloc serve`, app.server) -------------------------------------------
    http_header_timeout_s: float = Field(
        10.0, gt=0, le=3600,
        description="A connection whose request head is not complete this long after it opened "
        "(or after its previous response) is closed.",
    )
    http_body_timeout_s: float = Field(
        30.0, gt=0, le=3600,
        description="A request body that sends nothing for this long is cut (the connection "
        "closed).",
    )
    http_keep_alive_s: float = Field(
        5.0, gt=0, le=3600, description="An idle keep-alive connection is closed after this."
    )
    http_max_connections: int = Field(
        2048, ge=16, le=1_000_000,
        description="Open client connections at most; beyond, a new one closes the one that "
        "has waited longest for its request head (capped by the open-files limit).",
    )

    map_tile_url: str | None = Field(
        None,
        description="Base-map tile URL of the web page, e.g. "
        "https://tile.openstreetmap.org/{z}/{x}/{y}.png; unset: none (the page works offline).",
    )

    log_level: str = Field("INFO", description="Python logging level.")
    log_json: bool = Field(False, description="Log one JSON object per line instead of text.")

    @field_validator("api_key", "query_api_key", "read_api_key", mode="before")
    @classmethod
    def _empty_key_is_unset(cls, value: object, info: ValidationInfo) -> object:
        # `PANOLOC_API_KEY=` (e.g. a blank line in .env or compose) used to require a key
        # nobody could send, locking every write while /readyz said ok.
        if isinstance(value, SecretStr):
            text = value.get_secret_value()
        else:
            text = value if isinstance(value, str) else None
        if text is not None and not text.strip():
            logger.warning("PANOLOC_%s is set but empty: treated as unset (no key required)",
                           info.field_name.upper())
            return None
        if text is not None and text != text.strip():
            # A trailing newline (`echo key > file`, a compose or .env quirk) used to lock
            # out every client: no HTTP header can carry it. Refused rather than stripped, so
            # the key in force is exactly the one written.
            raise ValueError(
                f"PANOLOC_{info.field_name.upper()} starts or ends with whitespace (a space, "
                "tab or newline); a client cannot send that in X-API-Key: remove it from the "
                "value"
            )
        return value

    @field_validator("cors_allow_origins", mode="before")
    @classmethod
    def _comma_separated(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):  # a JSON list, like the other list settings
                return json.loads(text)
            return [part.strip() for part in text.split(",") if part.strip()]
        return value

    @field_validator("cors_allow_origins")
    @classmethod
    def _origins(cls, value: list[str]) -> list[str]:
        for origin in value:
            if origin != "*" and not origin.startswith(("http://", "https://")):
                raise ValueError(f"cors_allow_origins: {origin!r} is not an origin such as "
                                 "https://example.org")
        return [origin.rstrip("/") for origin in value]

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

    @property
    def spool_dir(self) -> Path:
        """Where the form parser spools uploaded files (`app.api.spool`)."""
        return self.upload_spool_dir or self.uploads_tmp_dir


@lru_cache
def get_settings() -> Settings:
    return Settings()
