"""The self-evaluation's report: what `run.run_self_eval` returns, the JSON the CLI writes
(``<data_dir>/stats/accuracy.json``, read by ``GET /stats/accuracy``) and its per-crop
outcomes beside it (``accuracy-outcomes.json``), both written atomically."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from app.core.files import atomic_write_bytes
from app.eval.self_eval.decision import Decision
from app.eval.self_eval.outcomes import CropOutcome, SummaryRow, table_markdown
from app.services.accuracy import outcomes_path, report_path

#: Version of the report's JSON layout.
REPORT_VERSION = 1


@dataclass
class SelfEvalReport:
    """A run's results: the table (``rows``), the decisions (every variant after the first
    against the first), the parameters and database counts, and every crop's outcome."""

    created_at: str
    wall_s: float
    parameters: dict
    database: dict
    variants: list[str]
    rows: list[SummaryRow]
    decisions: list[Decision] = field(default_factory=list)
    outcomes: list[CropOutcome] = field(default_factory=list)

    @property
    def table_markdown(self) -> str:
        return table_markdown(self.rows)

    def summary_dict(self) -> dict:
        """The report without the per-crop outcomes (``accuracy.json``)."""
        return {
            "version": REPORT_VERSION, "created_at": self.created_at, "wall_s": self.wall_s,
            "parameters": self.parameters, "database": self.database, "variants": self.variants,
            "rows": [asdict(r) for r in self.rows],
            "decisions": [_decision_dict(d) for d in self.decisions],
        }


def _decision_dict(decision: Decision) -> dict:
    out = asdict(decision)
    for kind, comparison in zip(out["kinds"], decision.kinds):
        kind["discordant"] = comparison.discordant
        kind["wins_beyond_noise"] = comparison.wins_beyond_noise
        kind["loses_beyond_noise"] = comparison.loses_beyond_noise
    return out


def write_report(report: SelfEvalReport, data_dir: Path) -> tuple[Path, Path]:
    """Write ``accuracy.json`` and ``accuracy-outcomes.json`` under ``data_dir`` atomically
    (the outcomes first: the report a reader sees never points at older outcomes)."""
    summary = report.summary_dict()
    summary["outcomes_file"] = outcomes_path(data_dir).relative_to(data_dir).as_posix()
    outcomes = {"created_at": report.created_at, "state_key": report.parameters.get("state_key"),
                "outcomes": [o.to_dict() for o in report.outcomes]}
    atomic_write_bytes(outcomes_path(data_dir), json.dumps(outcomes).encode())
    atomic_write_bytes(report_path(data_dir), json.dumps(summary, indent=2).encode())
    return report_path(data_dir), outcomes_path(data_dir)
