"""``GET /stats/accuracy``: the latest self-evaluation of this database (``panoloc eval
self``). Thin: the key check, then the accuracy service."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import AnyKeyDep, LearnedDep, SettingsDep
from app.schemas import AccuracyReportPublic, ErrorPublic, LearnedWhiteningPublic
from app.services.accuracy import latest_accuracy

router = APIRouter(prefix="/stats", tags=["stats"])


@router.get(
    "/accuracy",
    response_model=AccuracyReportPublic,
    summary="How well this database localizes itself: the latest self-evaluation",
    dependencies=[AnyKeyDep],
    responses={401: {"model": ErrorPublic}, 403: {"model": ErrorPublic},
               404: {"model": ErrorPublic, "description": "No self-evaluation has run yet"},
               503: {"model": ErrorPublic, "description": "The report cannot be read"}},
)
def get_accuracy(settings: SettingsDep, learned: LearnedDep) -> AccuracyReportPublic:
    # A plain def (the thread pool): it reads a file.
    report = latest_accuracy(settings)
    return report.model_copy(
        update={"learned_whitening": LearnedWhiteningPublic(**learned.status())})
