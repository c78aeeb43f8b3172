"""Is a ranking variant better than the baseline on this database? (`decide`)

Paired: the two variants ranked the SAME crops (the same candidates); per kind, only the
crops whose R@1 differs count (the discordant ones): ``wins`` (the variant right, the
baseline wrong) and ``losses``. "Beyond noise" is an exact one-sided sign test on them: under
"no difference" each discordant crop is a win with probability 1/2, and the variant wins
(loses) beyond noise when P(X >= wins) (P(X >= losses)), X ~ Binomial(wins + losses, 1/2),
is below ``ALPHA`` = 0.05. (Crops of one panorama are not independent; the test treats them
as if they were, so it errs towards seeing an effect: the minimum counts below and the
same-capture cap keep that in check.)

The variant is used when
1. some cross kind (cross-time, cross-position) has at least ``MIN_CROSS_CROPS`` paired crops
   (else: too few crops, keep the baseline),
2. it wins beyond noise on cross-time or cross-position, with at least ``MIN_DISCORDANT``
   discordant crops there (5 is the fewest with which a sign test can reach p < 0.05:
   0.5^5 = 0.031),
3. it loses beyond noise on no kind, and
4. on same-capture it loses no more than ``MAX_SAME_CAPTURE_NET_LOSS`` (1 in 100) of the
   paired crops, net (losses - wins).
Otherwise the baseline is kept; the `Decision` says which rule decided, with the numbers.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from app.eval.self_eval.outcomes import CropOutcome
from app.eval.self_eval.sampling import CROSS_KINDS, KINDS, SAME_CAPTURE

ALPHA = 0.05
MIN_DISCORDANT = 5
MIN_CROSS_CROPS = 20
MAX_SAME_CAPTURE_NET_LOSS = 0.01


def sign_test_p(successes: int, trials: int) -> float:
    """Exact one-sided sign test: P(X >= successes), X ~ Binomial(trials, 1/2); 1.0 when
    ``trials = 0``."""
    if trials <= 0 or successes <= 0:
        return 1.0
    return sum(math.comb(trials, k) for k in range(successes, trials + 1)) / 2 ** trials


@dataclass(frozen=True)
class KindComparison:
    """One kind's paired numbers: crops ranked by both, R@1 of each, wins, losses, and the
    one-sided sign-test p-values of "the variant is better" and "... is worse"."""

    kind: str
    n_crops: int
    baseline_r_at_1: float
    variant_r_at_1: float
    wins: int
    losses: int
    p_better: float
    p_worse: float

    @property
    def discordant(self) -> int:
        return self.wins + self.losses

    @property
    def wins_beyond_noise(self) -> bool:
        return self.discordant >= MIN_DISCORDANT and self.p_better < ALPHA

    @property
    def loses_beyond_noise(self) -> bool:
        return self.discordant >= MIN_DISCORDANT and self.p_worse < ALPHA


@dataclass(frozen=True)
class Decision:
    """The outcome of `decide`: use the variant or keep the baseline, why, with the numbers
    per kind, and when (``decided_at``, ISO 8601 UTC)."""

    baseline: str
    variant: str
    use_variant: bool
    reason: str
    decided_at: str
    kinds: list[KindComparison] = field(default_factory=list)


def compare_kind(kind: str, baseline: dict, variant: dict) -> KindComparison:
    """Paired R@1 of one kind; ``baseline``/``variant``: pair key -> `CropOutcome`."""
    keys = sorted(set(baseline) & set(variant))
    base_right = [baseline[k].right_at(1) for k in keys]
    var_right = [variant[k].right_at(1) for k in keys]
    wins = sum(v and not b for b, v in zip(base_right, var_right))
    losses = sum(b and not v for b, v in zip(base_right, var_right))
    n = len(keys)
    return KindComparison(
        kind=kind, n_crops=n,
        baseline_r_at_1=sum(base_right) / n if n else 0.0,
        variant_r_at_1=sum(var_right) / n if n else 0.0,
        wins=wins, losses=losses,
        p_better=sign_test_p(wins, wins + losses), p_worse=sign_test_p(losses, wins + losses),
    )


def _by_kind(outcomes: Sequence[CropOutcome]) -> dict[str, dict]:
    out: dict[str, dict] = {kind: {} for kind in KINDS}
    for o in outcomes:
        out.setdefault(o.kind, {})[o.pair_key] = o
    return out


def decide(baseline: Sequence[CropOutcome], variant: Sequence[CropOutcome],
           decided_at: dt.datetime | None = None) -> Decision:
    """Use ``variant`` instead of ``baseline``? (the rules: the module docstring). Each list
    holds one variant's outcomes; crops only one of them ranked are left out."""
    when = (decided_at or dt.datetime.now(dt.UTC)).isoformat(timespec="seconds")
    names = {o.variant for o in baseline}, {o.variant for o in variant}
    base_name = next(iter(names[0]), "baseline")
    var_name = next(iter(names[1]), "variant")
    base, var = _by_kind(baseline), _by_kind(variant)
    kinds = [compare_kind(k, base[k], var[k]) for k in KINDS]
    by = {k.kind: k for k in kinds}

    def keep(reason: str) -> Decision:
        return Decision(base_name, var_name, False, f"keep {base_name}: {reason}", when, kinds)

    def numbers(k: KindComparison) -> str:
        return (f"{k.kind} R@1 {100 * k.baseline_r_at_1:.1f} -> {100 * k.variant_r_at_1:.1f} "
                f"(n {k.n_crops}, {k.wins} won, {k.losses} lost, p {k.p_better:.3g} better / "
                f"{k.p_worse:.3g} worse)")

    cross = [by[k] for k in CROSS_KINDS]
    if not any(k.n_crops >= MIN_CROSS_CROPS for k in cross):
        return keep("too few crops to judge: " + ", ".join(
            f"{k.kind} n {k.n_crops}" for k in cross) + f" (at least {MIN_CROSS_CROPS} "
            "paired crops of one cross kind needed; more panoramas with neighbours, or more "
            "crops per panorama)")
    losing = [k for k in kinds if k.loses_beyond_noise]
    if losing:
        return keep("loses beyond noise on " + "; ".join(numbers(k) for k in losing))
    same = by[SAME_CAPTURE]
    net_loss = same.losses - same.wins
    if net_loss > MAX_SAME_CAPTURE_NET_LOSS * same.n_crops:
        return keep(f"same-capture loses {net_loss} of {same.n_crops} crops net, more than 1 "
                    f"in 100 ({numbers(same)})")
    winning = [k for k in cross if k.n_crops >= MIN_CROSS_CROPS and k.wins_beyond_noise]
    if not winning:
        judged = [k for k in cross if k.n_crops >= MIN_CROSS_CROPS]
        if all(k.discordant < MIN_DISCORDANT for k in judged):
            return keep("too few crops where the two differ: " + "; ".join(
                numbers(k) for k in judged) + f" (at least {MIN_DISCORDANT} needed)")
        return keep("no win beyond noise (sign test p < 0.05) on a cross kind: "
                    + "; ".join(numbers(k) for k in judged))
    return Decision(base_name, var_name, True,
                    f"use {var_name}: wins beyond noise on " + "; ".join(numbers(k) for k in winning)
                    + f"; same-capture {numbers(same)}", when, kinds)
