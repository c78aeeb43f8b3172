"""Refit the confidence model (``app.vision.ranking.confidence``) from evaluation outputs and print
its reliability table.

    python bench/calibrate_confidence.py RESULTS.json [RESULTS.json ...] [--method NAME]
        [--top-k 10] [--folds 5] [--write] [--heldout RESULTS.json ...]
        [--absent RESULTS.json ... [--blank RESULTS.json ...] [--prior-present 0.9]
         [--write-presence]]

Each file is a ``results.json`` of ``panoloc eval run`` (``app.eval.report.write_json``): per
query, the first results with the confidence model's features (``features``, see
``app.vision.ranking.confidence``) and whether each is within the dataset's correct radius
(``correct``). The fit is a logistic
regression (Newton, a small L2 penalty on the slopes) over every stored result of every
query (the top ``--top-k``): ``confidence`` is the probability of EACH result, not only the
first; the tables score what the service reports, its running minimum down each answer. The table compares predicted with observed rates in bins of the prediction, for the
top-1 results (one per query) and for all results: first with the module's current
coefficients (do they still hold on these files?), then with the refit, in-sample and out-of-fold
(``--folds`` contiguous blocks of queries per file: the evaluation's queries come in runs
from one panorama, so a block holds whole panoramas' queries). ``--write`` puts the new
coefficients into ``app/vision/ranking/confidence.py``; ``--heldout FILES`` prints the refit's tables on
files it was not fitted on.

The PRESENCE factor (``P(present | best score)``, see ``app.vision.ranking.confidence``):
``--absent FILES`` are evaluations of ABSENT-PLACE datasets (``panoloc eval make-cross-capture
--leave-out series``: every result wrong); their first results' scores make the background
(median and 1.4826 MAD). ``--blank FILES``: images of no place at all (noise, blank frames,
patterns: ``bench/blank_queries.py``), absent too but not part of the background (an absent
PLACE's best match is the background; a blank frame's lies below it). The hinge log-LR is
fitted on the first results' standings, present files (label 1) against absent and blank
ones (label 0), the two classes weighted equally (so its intercept is the log-LR and the prior
share of present places comes in only through ``--prior-present``). Tables of the product
(presence x the logistic above) follow: on the present files, on the absent and blank ones,
and the first-result confidences of each kind. ``--write-presence`` writes
``DEFAULT_BACKGROUND`` and ``DEFAULT_PRESENCE`` into the module (``--write`` the logistic).

``bench/calibrate.sh`` builds the datasets, evaluates them and runs this on all of them.

Calibrated for issue 10 on the cross-capture benchmark (twin-free) and the same-capture sanity
set, at 640 and 250 px, each as the benchmark and as a larger calibration set of other queries
(``bench/calibrate.sh``); see that module's docstring.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.vision.ranking.confidence import (  # noqa: E402
    DEFAULT_MODEL,
    DEFAULT_PRIOR_PRESENT,
    FEATURES,
    PRESENCE_FEATURES,
    Background,
    ConfidenceModel,
    PresenceModel,
    presence_features,
    probability,
)

MODULE = ROOT / "app" / "vision" / "ranking" / "confidence.py"


def load_rows(paths: list[Path], method: str | None, top_k: int) -> dict[str, np.ndarray]:
    """Rows (one per stored result) with the features, the label and where they come from."""
    out: dict[str, list] = {k: [] for k in (*FEATURES, "correct", "rank", "query", "file", "score")}
    for f, path in enumerate(paths):
        payload = json.loads(path.read_text())
        methods = payload["methods"]
        if method is not None:
            methods = [m for m in methods if m["name"] == method]
        elif len(methods) > 1:
            methods = [m for m in methods if m["name"] == "default pipeline"] or methods[:1]
        if not methods:
            raise SystemExit(f"{path}: no method named {method!r}")
        for q, entry in enumerate(methods[0]["per_query"]):
            results = entry.get("results") or []
            if results and set(FEATURES) - set(results[0].get("features", {})):
                raise SystemExit(f"{path}: results without this model's features (made through "
                                 "the API, or by an older version?)")
            for rank, r in enumerate(results[:top_k]):
                for k in FEATURES:
                    out[k].append(float(r["features"][k]))
                out["correct"].append(float(r["correct"]))
                out["score"].append(float(r["score"]))
                out["rank"].append(rank)
                out["query"].append(q)
                out["file"].append(f)
    return {k: np.asarray(v) for k, v in out.items()}


def design(rows: dict[str, np.ndarray]) -> np.ndarray:
    return np.column_stack([np.ones(len(rows["correct"]))] + [rows[k] for k in FEATURES])


def fit(X: np.ndarray, y: np.ndarray, l2: float = 1e-2, iters: int = 100,
        weights: np.ndarray | None = None) -> np.ndarray:
    """Logistic regression by Newton's method (rows weighted by ``weights``, default 1); the
    intercept is not penalised."""
    w = np.zeros(X.shape[1])
    c = np.ones(len(y)) if weights is None else weights
    penalty = l2 * np.eye(X.shape[1])
    penalty[0, 0] = 0.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(X @ w, -50, 50)))
        grad = X.T @ (c * (p - y)) + penalty @ w
        hess = (X * (c * p * (1 - p))[:, None]).T @ X + penalty + 1e-9 * np.eye(X.shape[1])
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return w


def to_model(w: np.ndarray) -> ConfidenceModel:
    return ConfidenceModel(*(round(float(v), 3) for v in w))


def predict(model: ConfidenceModel, rows: dict[str, np.ndarray]) -> np.ndarray:
    """The service's confidences: the logistic, then its running minimum down each answer
    (``app.vision.ranking.confidence.confidences``; rows of one answer are consecutive, best first)."""
    p = probability(rows, model)
    answer = rows["file"] * 1_000_000 + rows["query"]
    starts = np.flatnonzero(np.r_[True, answer[1:] != answer[:-1]])
    for a, b in zip(starts, np.r_[starts[1:], len(p)]):
        p[a:b] = np.minimum.accumulate(p[a:b])
    return p


def first_scores(rows: dict[str, np.ndarray]) -> np.ndarray:
    """Per row, the first result's score of its answer (rows of one answer consecutive)."""
    answer = rows["file"] * 1_000_000 + rows["query"]
    starts = np.flatnonzero(np.r_[True, answer[1:] != answer[:-1]])
    counts = np.diff(np.r_[starts, len(answer)])
    return np.repeat(rows["score"][starts], counts)


def fit_presence(present_best: np.ndarray, absent_best: np.ndarray,
                 background: Background) -> PresenceModel:
    """The hinge log-LR of present against absent best scores, the classes weighted equally."""
    z = background.standing(np.r_[present_best, absent_best])
    f = presence_features(z)
    X = np.column_stack([np.ones(len(z))] + [f[k] for k in PRESENCE_FEATURES])
    y = np.r_[np.ones(len(present_best)), np.zeros(len(absent_best))]
    weights = np.where(y == 1, len(y) / (2 * len(present_best)), len(y) / (2 * len(absent_best)))
    return PresenceModel(*(round(float(v), 3) for v in fit(X, y, weights=weights)))


def out_of_fold(rows: dict[str, np.ndarray], folds: int) -> np.ndarray:
    """Each row predicted by a model fitted without its fold (contiguous query blocks)."""
    fold = np.zeros(len(rows["query"]), dtype=int)
    for f in np.unique(rows["file"]):
        m = rows["file"] == f
        n_q = rows["query"][m].max() + 1
        fold[m] = np.minimum(rows["query"][m] * folds // n_q, folds - 1)
    X, y, p = design(rows), rows["correct"], np.zeros(len(fold))
    for k in range(folds):
        test = fold == k
        model = to_model(fit(X[~test], y[~test]))
        p[test] = predict(model, {key: v[test] for key, v in rows.items()})
    return p


def reliability(p: np.ndarray, y: np.ndarray, edges: np.ndarray, min_n: int = 20) -> tuple[list[str], float]:
    lines, worst = [], 0.0
    for a, b in zip(edges[:-1], edges[1:]):
        m = (p >= a) & ((p < b) if b < 1 else (p <= b))
        if not m.any():
            continue
        gap = abs(p[m].mean() - y[m].mean()) * 100
        if m.sum() >= min_n:
            worst = max(worst, gap)
        flag = "" if m.sum() >= min_n else f"  (n < {min_n})"
        lines.append(f"    [{a:.1f}, {b:.1f}{']' if b >= 1 else ')'}  n={m.sum():5d}  predicted "
                     f"{p[m].mean() * 100:5.1f}  observed {y[m].mean() * 100:5.1f}  gap {gap:4.1f}{flag}")
    return lines, worst


def report(title: str, p: np.ndarray, rows: dict[str, np.ndarray]) -> float:
    y = rows["correct"]
    worst_all = 0.0
    for subset, mask in (("top-1 results (one per query)", rows["rank"] == 0),
                         ("all stored results", np.ones(len(y), bool))):
        for label, edges in (("10 bins", np.linspace(0, 1, 11)), ("5 bins", np.linspace(0, 1, 6))):
            lines, worst = reliability(p[mask], y[mask], edges)
            brier = float(np.mean((p[mask] - y[mask]) ** 2))
            print(f"  {title}, {subset}, {label}: worst gap (bins n >= 20) {worst:.1f} points, "
                  f"Brier {brier:.4f}")
            print("\n".join(lines))
            if label == "10 bins":
                worst_all = max(worst_all, worst)
    return worst_all


def write_presence(background: Background, presence: PresenceModel) -> None:
    text = MODULE.read_text()
    bline = (f"DEFAULT_BACKGROUND = Background(median={background.median:.4f}, "
             f"spread={background.spread:.4f}, n={background.n},\n    source={background.source!r})")
    pline = "DEFAULT_PRESENCE = PresenceModel(" + ", ".join(
        f"{k}={getattr(presence, k)}" for k in ("intercept", *PRESENCE_FEATURES)) + ")"
    for pattern, line in ((r"^DEFAULT_BACKGROUND = Background\(.*?\)$", bline),
                          (r"^DEFAULT_PRESENCE = PresenceModel\(.*?\)$", pline)):
        text, n = re.subn(pattern, lambda _, line=line: line, text, flags=re.M | re.S)
        if n != 1:
            raise SystemExit(f"{pattern} not found in {MODULE}")
        print(f"wrote {line}")
    MODULE.write_text(text)


def presence_report(args, rows: dict[str, np.ndarray], model: ConfidenceModel) -> None:
    """The presence factor: background, fit, the product's tables (module docstring)."""
    absent = load_rows(args.absent, args.method, args.top_k)
    blank = load_rows(args.blank, args.method, args.top_k) if args.blank else None
    for name, r in (("--absent", absent), ("--blank", blank)):
        if r is not None and r["correct"].any():
            raise SystemExit(f"a {name} file has right results: not an absent-place set?")
    absent_best = absent["score"][absent["rank"] == 0]
    background = Background.from_scores(
        absent_best, source=f"the best scores of {len(absent_best)} absent-place queries "
        f"({', '.join(p.parent.name for p in args.absent)}), bench/calibrate.sh")
    present_best = rows["score"][rows["rank"] == 0]
    blank_best = blank["score"][blank["rank"] == 0] if blank is not None else np.zeros(0)
    q = [0.05, 0.25, 0.5, 0.75, 0.95]
    print(f"background: median {background.median:.4f}, spread {background.spread:.4f} "
          f"(n {background.n}); best-score quantiles 5/25/50/75/95 %: absent "
          f"{np.quantile(absent_best, q).round(3).tolist()}, present right "
          f"{np.quantile(present_best[rows['correct'][rows['rank'] == 0] == 1], q).round(3).tolist()}, "
          f"present wrong {np.quantile(present_best[rows['correct'][rows['rank'] == 0] == 0], q).round(3).tolist()}"
          + (f", blank {np.quantile(blank_best, q).round(3).tolist()}" if len(blank_best) else ""))
    presence = fit_presence(present_best, np.r_[absent_best, blank_best], background)
    print(f"presence fit: {presence}, prior_present {args.prior_present}")
    above = {name: np.mean(background.standing(s) > 1.645) * 100
             for name, s in (("present right", present_best[rows["correct"][rows["rank"] == 0] == 1]),
                             ("present wrong", present_best[rows["correct"][rows["rank"] == 0] == 0]),
                             ("absent", absent_best), ("blank", blank_best)) if len(s)}
    print("best match above the background: " + ", ".join(f"{k} {v:.1f}%" for k, v in above.items()))

    def combined(r: dict[str, np.ndarray]) -> np.ndarray:
        z = background.standing(first_scores(r))
        return predict(model, r) * presence.probability(z, args.prior_present)

    sets = [("present files", rows), ("absent files", absent)] + ([("blank files", blank)] if blank else [])
    for name, r in sets:
        report(f"confidence with presence, {name}", combined(r), r)
    # The product is calibrated for a MIX: present and absent queries in the proportion
    # prior_present : 1 - prior_present (absent and blank files together as the absent part).
    present_p, present_y = combined(rows)[rows["rank"] == 0], rows["correct"][rows["rank"] == 0]
    others = [r for _, r in sets[1:]]
    absent_p = np.concatenate([combined(r)[r["rank"] == 0] for r in others])
    p_mix = np.r_[present_p, absent_p]
    y_mix = np.r_[present_y, np.zeros(len(absent_p))]
    w_mix = np.r_[np.full(len(present_p), args.prior_present / len(present_p)),
                  np.full(len(absent_p), (1 - args.prior_present) / len(absent_p))]
    print(f"  the product on the mix it assumes: first results of {len(present_p)} present and "
          f"{len(absent_p)} absent queries weighted {args.prior_present:g} : "
          f"{1 - args.prior_present:g}; Brier {np.average((p_mix - y_mix) ** 2, weights=w_mix):.4f}")
    edges = np.linspace(0, 1, 11)
    for a, b in zip(edges[:-1], edges[1:]):
        m = (p_mix >= a) & ((p_mix < b) if b < 1 else (p_mix <= b))
        if m.any():
            print(f"    [{a:.1f}, {b:.1f}{']' if b >= 1 else ')'}  present {int(m[:len(present_p)].sum()):4d} "
                  f"absent {int(m[len(present_p):].sum()):4d}  predicted "
                  f"{np.average(p_mix[m], weights=w_mix[m]) * 100:5.1f}  observed "
                  f"{np.average(y_mix[m], weights=w_mix[m]) * 100:5.1f}")
    for name, r in sets:
        top1 = r["rank"] == 0
        p_new, p_old = combined(r)[top1], predict(model, r)[top1]
        y = r["correct"][top1]
        line = (f"  {name}: first-result confidence with presence mean {p_new.mean():.3f} "
                f"(without {p_old.mean():.3f}), max {p_new.max():.3f}, below 0.2 "
                f"{np.mean(p_new < 0.2) * 100:.1f}% (without {np.mean(p_old < 0.2) * 100:.1f}%)")
        if y.any():
            line += (f"; right {p_new[y == 1].mean():.3f} (without {p_old[y == 1].mean():.3f}), "
                     f"wrong {p_new[y == 0].mean():.3f} (without {p_old[y == 0].mean():.3f})")
        print(line)
    if args.write_presence:
        write_presence(background, presence)


def write_module(model: ConfidenceModel) -> None:
    text = MODULE.read_text()
    args = ", ".join(f"{k}={getattr(model, k)}" for k in ("intercept", *FEATURES))
    line = f"DEFAULT_MODEL = ConfidenceModel(\n    {args},\n)"
    new, n = re.subn(r"^DEFAULT_MODEL = ConfidenceModel\(.*?\)$", lambda _: line, text,
                     flags=re.M | re.S)
    if n != 1:
        raise SystemExit(f"DEFAULT_MODEL line not found in {MODULE}")
    MODULE.write_text(new)
    print(f"wrote {line} into {MODULE.relative_to(ROOT)}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", nargs="+", type=Path)
    ap.add_argument("--method", default=None, help="method (row) name; default: 'default pipeline'")
    ap.add_argument("--top-k", type=int, default=10, help="results per query used (<= stored)")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--write", action="store_true", help="write the coefficients into the module")
    ap.add_argument("--heldout", nargs="+", type=Path, default=[],
                    help="results.json files NOT fitted on: the refit's table on them too")
    ap.add_argument("--absent", nargs="+", type=Path, default=[],
                    help="results.json of ABSENT-PLACE datasets (--leave-out series): the "
                    "background, and the absent class of the presence fit")
    ap.add_argument("--blank", nargs="+", type=Path, default=[],
                    help="results.json of images of no place (bench/blank_queries.py): "
                    "absent class of the presence fit, not the background")
    ap.add_argument("--prior-present", type=float, default=DEFAULT_PRIOR_PRESENT,
                    help="share of queries whose place the database holds (for the tables)")
    ap.add_argument("--write-presence", action="store_true",
                    help="write DEFAULT_BACKGROUND and DEFAULT_PRESENCE into the module")
    args = ap.parse_args(argv)
    if (args.blank or args.write_presence) and not args.absent:
        ap.error("--blank and --write-presence need --absent")

    rows = load_rows(args.results, args.method, args.top_k)
    y = rows["correct"]
    n_queries = int((rows["rank"] == 0).sum())
    print(f"{len(y)} results of {n_queries} queries from {len(args.results)} files; "
          f"{y.mean() * 100:.1f}% right (top-1: {y[rows['rank'] == 0].mean() * 100:.1f}%); "
          f"verified {int(rows['verified'].sum())}, with a fusion gain {int((rows['fusion'] > 0).sum())}")
    print(f"current (app/vision/ranking/confidence.py): {DEFAULT_MODEL}")
    worst_now = report("current coefficients", predict(DEFAULT_MODEL, rows), rows)
    model = to_model(fit(design(rows), y))
    print(f"fit: {model}")
    worst_in = report("in-sample", predict(model, rows), rows)
    worst_cv = report(f"{args.folds}-fold out-of-fold", out_of_fold(rows, args.folds), rows)
    top1 = rows["rank"] == 0
    p = predict(model, rows)
    for f, path in enumerate(args.results):
        m = top1 & (rows["file"] == f)
        print(f"  {path.parent.name}/{path.name}: top-1 mean predicted {p[m].mean() * 100:.1f} vs observed "
              f"{y[m].mean() * 100:.1f} (R@1), {m.sum()} queries")
    print(f"worst gap over bins with >= 20 (10 bins): current coefficients {worst_now:.1f}, refit "
          f"in-sample {worst_in:.1f}, out-of-fold {worst_cv:.1f} points")
    if args.heldout:
        held = load_rows(args.heldout, args.method, args.top_k)
        print(f"held out: {int((held['rank'] == 0).sum())} queries from {len(args.heldout)} files")
        worst_held = report("refit on the files above, held-out files", predict(model, held), held)
        print(f"worst gap over bins with >= 20 (10 bins), held-out files: {worst_held:.1f} points")
    if args.absent:
        # The presence factor multiplies the module's logistic (or the refit with --write).
        presence_report(args, rows, model if args.write else DEFAULT_MODEL)
    if args.write:
        write_module(model)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
