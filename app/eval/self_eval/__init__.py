"""The self-evaluation: the database measures itself (``panoloc eval self``,
``GET /stats/accuracy``).

Held-out panoramas (`sampling`: those with a neighbour, seeded), crops rendered from them
(`crops`), ranked against the live index with that panorama (same-capture) or without it and
its hidden neighbours (cross-time, cross-position) by one or more ranking variants
(`variants`), reported per kind x width x variant (`outcomes`, `report`); a variant replaces
the baseline only when it wins beyond noise (`decision`). `run` puts it together, resumable.
"""

from app.eval.self_eval.decision import Decision, KindComparison, decide, sign_test_p
from app.eval.self_eval.outcomes import (
    CropOutcome,
    SummaryRow,
    summarize,
    wilson_interval,
)
from app.eval.self_eval.report import SelfEvalReport, write_report
from app.eval.self_eval.run import SelfEvalConfig, SelfEvaluation, run_self_eval
from app.eval.self_eval.sampling import (
    CROSS_POSITION,
    CROSS_TIME,
    KINDS,
    SAME_CAPTURE,
    auto_radius_m,
    sample_held_out,
)
from app.eval.self_eval.variants import (
    DEFAULT_VARIANT,
    RankingVariant,
    VariantContext,
    register_variant,
    service_variant,
)

__all__ = [
    "CROSS_POSITION", "CROSS_TIME", "DEFAULT_VARIANT", "KINDS", "SAME_CAPTURE", "CropOutcome",
    "Decision", "KindComparison", "RankingVariant", "SelfEvalConfig", "SelfEvalReport",
    "SelfEvaluation", "SummaryRow", "VariantContext", "auto_radius_m", "decide",
    "register_variant", "run_self_eval", "sample_held_out", "service_variant", "sign_test_p",
    "summarize", "wilson_interval", "write_report",
]
