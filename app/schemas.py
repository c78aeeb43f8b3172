"""Response (and form) schemas of the HTTP API: one ``*Public`` family per resource.

Field names are part of the public contract (issue 3); fields may be added, never renamed.
"""

from __future__ import annotations

from datetime import date, datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from app.models import PanoramaStatus

#: A panorama's status in the API: a string, one of the `PanoramaStatus` values. A Literal
#: made from the enum (the names are written once, in the enum) rather than the enum itself,
#: which would change the OpenAPI document (a schema component) and the validation errors'
#: ``type`` ("enum" instead of "literal_error"); type checkers cannot read its members.
PanoramaStatusName = Literal[tuple(s.value for s in PanoramaStatus)]  # type: ignore[valid-type]


class PanoramaMetadataPublic(BaseModel):
    """The metadata a caller gives a panorama (at upload, or with ``PATCH``)."""

    model_config = ConfigDict(from_attributes=True)

    lat: float
    lon: float
    heading_deg: float | None = None
    captured_at: date | None = None
    external_id: str | None = None


class PanoramaCreatedPublic(BaseModel):
    """Answer of ``POST /panoramas``: 202 for a new panorama (or a failed one requeued by
    uploading it again), 200 for a known image."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "id": 17,
                    "status": "queued",
                    "status_url": "/panoramas/17",
                    "already_existed": False,
                    "sha256": "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08",
                }
            ]
        }
    )

    id: int
    status: PanoramaStatusName
    status_url: str = Field(description="Poll this URL until status is ready or failed.")
    already_existed: bool = Field(
        False, description="True when the same image (SHA-256) was uploaded before."
    )
    sha256: str
    requeued: bool = Field(
        False, description="The image had failed; uploading it again queued it anew (202)."
    )
    metadata_differs: bool = Field(
        False,
        description="The same image is stored with other metadata than sent (a field sent "
        "differs; fields left out are not compared). The stored metadata are kept and shown "
        "in `stored`; change them with PATCH /panoramas/{id}.",
    )
    differing_fields: list[str] = Field(
        default_factory=list, description="Which fields sent differ from the stored ones."
    )
    stored: PanoramaMetadataPublic | None = Field(
        None, description="The stored metadata, when the image existed already."
    )


class PanoramaPublic(BaseModel):
    """One panorama and its processing state."""

    model_config = ConfigDict(
        from_attributes=True,
        json_schema_extra={
            "examples": [
                {
                    "id": 17,
                    "status": "ready",
                    "error": None,
                    "lat": 52.37403,
                    "lon": 4.88969,
                    "heading_deg": 92.5,
                    "captured_at": "2021-06-04",
                    "external_id": "street-0042",
                    "created_at": "2024-05-01T10:00:00Z",
                    "updated_at": "2024-05-01T10:00:03Z",
                    "sha256": "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08",
                    "width_px": 4096,
                    "height_px": 2048,
                    "attempts": 1,
                    "view_url": "/panoramas/17/view?heading_deg=92.5&fov_deg=90",
                }
            ]
        },
    )

    id: int
    status: PanoramaStatusName
    error: str | None = Field(None, description="Why processing failed (status failed).")
    lat: float
    lon: float
    heading_deg: float | None = Field(
        None, description="Compass heading of the panorama's centre column, [0, 360)."
    )
    captured_at: date | None = Field(None, description="Day of capture.")
    external_id: str | None = None
    created_at: datetime | None = None
    updated_at: datetime | None = None
    sha256: str | None = None
    width_px: int | None = None
    height_px: int | None = None
    attempts: int | None = None
    view_url: str | None = Field(None, description="A perspective view at the centre heading.")


class PanoramaUpdate(BaseModel):
    """Body of ``PATCH /panoramas/{id}``: only the fields given change (``null`` clears
    heading_deg, captured_at or external_id). Validated like the upload's fields."""

    # strict: a JSON number for a number (the string "1_0" is not 10), unknown keys refused.
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [{"lat": 52.37411, "lon": 4.88972, "heading_deg": 95.0}]},
    )

    lat: float | None = Field(None, ge=-90, le=90, allow_inf_nan=False,
                              description="Latitude, WGS84 degrees")
    lon: float | None = Field(None, ge=-180, le=180, allow_inf_nan=False,
                              description="Longitude, WGS84 degrees")
    heading_deg: float | None = Field(
        None, allow_inf_nan=False,
        description="Compass heading of the centre column (0 = north, clockwise)",
    )
    captured_at: str | None = Field(
        None, description="ISO date or datetime of capture", examples=["2021-06-04"]
    )
    external_id: str | None = Field(None, max_length=200,
                                    description="Your own id for this panorama")


class PanoramaListPublic(BaseModel):
    """A page of panoramas, newest first."""

    items: list[PanoramaPublic]
    total: int = Field(description="Number of panoramas matching the filter (all pages).")
    limit: int
    offset: int


class QueryResultPublic(BaseModel):
    """One position (a group of panoramas within ``position_merge_m``), best first."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "panorama_id": 17,
                    "lat": 52.37403,
                    "lon": 4.88969,
                    "score": 0.812,
                    "heading_deg": 131.2,
                    "fov_deg": 90.0,
                    "confidence": 0.87,
                    "heading_margin": 0.094,
                    "view_url": "/panoramas/17/view?heading_deg=131.2&fov_deg=90.0",
                    "yaw_deg": 38.7,
                    "member_panorama_ids": [17, 23],
                    "distance_m": None,
                }
            ]
        }
    )

    panorama_id: int = Field(description="The best panorama of this position.")
    lat: float
    lon: float
    score: float = Field(
        description="Match score, one scale in every answer and never rising down the list: "
        "in [-1, 1] the mean of the best window's and the feature-map correlation's cosines "
        "(plus a neighbour-fusion gain, capped at 1); in (1, 2) when geometric verification "
        "was decisive, 1 + inliers / (inliers + 50)."
    )
    heading_deg: float = Field(description="Compass heading of the match, [0, 360), 0 = north.")
    fov_deg: float = Field(description="Horizontal FOV of the matching window.")
    confidence: float = Field(
        description="Calibrated probability, [0, 1], that this position is the right place: "
        "P(the database holds the photo's place | the best score against the database's "
        "background) x P(right | held; from the score's margin over the other top-10 scores, "
        "the verification and the neighbour evidence); calibrated on the cross-capture and "
        "sanity benchmarks and their absent-place variant."
    )
    heading_margin: float = Field(
        description="How much the best heading's window score beats the best one >= 30 deg "
        "away (the heading's reliability, not the place's; about 0.01 is typical)."
    )
    view_url: str = Field(description="JPEG of the panorama at this heading, at the photo's FOV.")
    yaw_deg: float = Field(description="Heading relative to the panorama's centre column.")
    member_panorama_ids: list[int] = Field(
        description="All panoramas of this position (best first), e.g. captures of other years."
    )
    distance_m: float | None = Field(
        None, description="Distance from the GPS prior, when one was given."
    )


class QueryTimingsPublic(BaseModel):
    """Milliseconds per stage; extra stages (e.g. heading verification) may appear."""

    model_config = ConfigDict(extra="allow")

    decode: float
    cnn: float
    search: float
    total: float
    verify: float | None = Field(
        None, description="Geometric verification: the photo's local features (extracted while "
        "the index is searched, so partly hidden in total) plus matching and fitting the top "
        "candidates; null when it is off (PANOLOC_GEOMETRIC_VERIFICATION) or nothing was ranked.",
    )


class QueryResponsePublic(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "results": [QueryResultPublic.model_config["json_schema_extra"]["examples"][0]],
                    "timings_ms": {"decode": 6.1, "cnn": 38.0, "search": 1.2, "total": 52.3},
                    "model": "efficientnet-lite0+gem",
                    "fov_deg": 90.0,
                    "fov_source": "default",
                    "n_panoramas": 49,
                    "best_match_above_background": True,
                    "note": None,
                }
            ]
        }
    )

    results: list[QueryResultPublic]
    timings_ms: QueryTimingsPublic
    model: str = Field(description="Backbone and pooling that made the descriptors.")
    fov_deg: float = Field(description="Horizontal FOV assumed for the query photo.")
    fov_source: Literal["request", "exif", "default"]
    n_panoramas: int = Field(description="Panoramas in the index when the query ran.")
    best_match_above_background: bool | None = Field(
        None, description="Whether the best match's score stands above the database's "
        "background, the best score of photos of places the database does not hold (beyond "
        "its one-sided 95 % quantile); false: the place may not be in the database (every "
        "confidence is then low too); null without results.",
    )
    note: str | None = Field(
        None, description="Set when the answer needs a word of caution, e.g. that the best "
        "match is no better than the database's background.",
    )


class HealthPublic(BaseModel):
    status: Literal["ok"] = "ok"


class ReadinessPublic(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "status": "ready",
                    "checks": {"database": "ok", "model": "ok", "index": "ok", "storage": "ok"},
                }
            ]
        }
    )

    status: Literal["ready", "not ready"]
    checks: dict[str, str] = Field(description='Each part: "ok" or what is wrong.')
    learned_whitening: LearnedWhiteningPublic | None = Field(
        None, description="Detail, not a check: the learned whitening in use, if any.")


class ErrorPublic(BaseModel):
    """Every error response."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [{"detail": "lat must be between -90 and 90, got 123.0"}]
        }
    )

    detail: str


class FieldErrorPublic(BaseModel):
    """One field that failed the request's validation."""

    loc: list[str | int] = Field(description='Where: e.g. ["body", "lat"] or ["query", "limit"].')
    msg: str
    type: str | None = Field(None, description='The kind of error, e.g. "missing".')


class ValidationErrorPublic(ErrorPublic):
    """A 422: ``detail`` says what is wrong in one line; ``errors`` lists each field when the
    request failed the schema (absent when a value was refused by the service itself, e.g. a
    panorama that is not 2:1)."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [{
                "detail": "lat: Input should be less than or equal to 90",
                "errors": [{"loc": ["body", "lat"],
                            "msg": "Input should be less than or equal to 90",
                            "type": "less_than_equal"}],
            }]
        }
    )

    errors: list[FieldErrorPublic] | None = None


# --- the self-evaluation (GET /stats/accuracy) -------------------------------------------------


class AccuracyRowPublic(BaseModel):
    """One kind of the self-evaluation at one crop width under one ranking variant."""

    kind: Literal["same-capture", "cross-time", "cross-position"]
    width_px: int = Field(description="Width of the query crops (px).")
    variant: str = Field(description='The ranking compared ("default": the service\'s own).')
    n_crops: int
    n_panoramas: int = Field(description="Held-out panoramas the crops came from.")
    r_at_1: float = Field(description="Share of crops whose first position is right (0-1).")
    r_at_1_ci95: tuple[float, float] = Field(description="Wilson 95% interval of r_at_1.")
    r_at_5: float = Field(description="Share of crops with a right position in the first 5.")
    r_at_5_ci95: tuple[float, float]


class AccuracyKindComparisonPublic(BaseModel):
    """A decision's paired numbers on one kind: crops ranked by both, R@1 of each, the crops
    only the variant got right (``wins``) or only the baseline (``losses``), and the exact
    one-sided sign test's p of "better" and "worse"."""

    kind: str
    n_crops: int
    baseline_r_at_1: float
    variant_r_at_1: float
    wins: int
    losses: int
    discordant: int
    p_better: float
    p_worse: float
    wins_beyond_noise: bool
    loses_beyond_noise: bool


class AccuracyDecisionPublic(BaseModel):
    """Whether a ranking variant beat the baseline on this database, why, and when."""

    baseline: str
    variant: str
    use_variant: bool
    reason: str
    decided_at: datetime
    kinds: list[AccuracyKindComparisonPublic]


class LearnedWhiteningPublic(BaseModel):
    """The database's learned whitening (`PANOLOC_LEARNED_WHITENING`): whether a fit is in
    use, what it was learned from, and the self-evaluation's decision that put it there or
    kept it out."""

    mode: Literal["auto", "on", "off"]
    in_use: bool = Field(description="A fit is blended into the ranking's window scores now.")
    confidence_calibration: str | None = Field(
        None, description="Where `confidence`'s calibration comes from when it is this "
        "database's own (its self-evaluation); null: the built-in one.")
    fit: str | None = Field(None, description="The fit in use (auto) or the latest (on).")
    provenance: dict | None = Field(
        None, description="What the fit in use was learned from: pairs, panoramas, date.")
    decision: str | None = Field(None, description="The latest decision, with its numbers.")
    decided_at: str | None = None


class AccuracyReportPublic(BaseModel):
    """The latest self-evaluation (``panoloc eval self``): crops of held-out panoramas queried
    against the rest of the database, per kind (same-capture: the stored panorama must be
    found; cross-time: another date's capture of its place, same-date ones hidden;
    cross-position: a capture at least the merge radius away), crop width and variant."""

    created_at: datetime
    wall_s: float = Field(description="Seconds the run that wrote this took.")
    parameters: dict = Field(description="Seed, sample size, crops, radius, model.")
    database: dict = Field(description="Panoramas indexed, with neighbours, sampled.")
    variants: list[str]
    rows: list[AccuracyRowPublic]
    decisions: list[AccuracyDecisionPublic] = Field(
        default_factory=list, description="Each variant after the first against the first.")
    outcomes_file: str | None = Field(
        None, description="The per-crop outcomes, relative to the data directory.")
    learned_whitening: LearnedWhiteningPublic | None = Field(
        None, description="The learned whitening's state now (filled by the service).")
