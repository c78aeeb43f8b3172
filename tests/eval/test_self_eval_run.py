"""The self-evaluation end to end on a small ingested database (tiny-test backbone, synthetic
panoramas): dropped panoramas are never candidates, same-date neighbours are hidden, a
panorama without a date is cross-position only, every variant ranks the same crops, the
state file resumes, and ``panoloc eval self`` writes the report."""

from __future__ import annotations

import json

from app.eval.self_eval.crops import render_crops
from app.eval.self_eval.run import SelfEvalConfig, SelfEvaluation, state_path
from app.eval.self_eval.sampling import ABSENT_PLACE, CROSS_POSITION, CROSS_TIME, SAME_CAPTURE
from app.eval.self_eval.variants import RankingVariant, VariantContext, service_variant
from app.vision.imageio import decode_image
from tests.support import (
    PANO_HEIGHT_PX,
)


def _evaluation(world, seed: int, variants=None, **config) -> SelfEvaluation:
    settings, engine, model, index, _ = world
    cfg = SelfEvalConfig(seed=seed, crops_per_size=1, neighbour_radius_m=30.0, **config)
    return SelfEvaluation(settings, engine, model, index, cfg, variants=variants)


def _spy(world, seen: list):
    """The service's ranking, recording the candidate ids it was given."""
    settings, engine, model, index, _ = world
    ev = _evaluation(world, seed=0)
    default = service_variant(VariantContext(model, index, ev.options, settings, engine))

    def rank(query, candidates):
        seen.append({int(c.key) for c in candidates})
        return default.rank(query, candidates)

    return RankingVariant("default", rank)


def test_dropped_panoramas_are_never_candidates(world):
    ids = world[-1]
    ev = _evaluation(world, seed=1)
    for pid in ids:
        row = ev.rows[pid]
        rgb = decode_image(ev.images.read_bytes(row.image_path), 1 << 26).rgb
        query = ev.describe(render_crops(rgb, pid, 1, seed=1)[0])
        with_it, _ = ev.source.candidates(query)
        without, rows = ev.source.candidates(query, frozenset({pid}))
        assert pid in {int(c.key) for c in with_it}  # a small database: every panorama
        assert pid not in {int(c.key) for c in without} and pid not in rows
        assert {int(c.key) for c in without} == set(ids) - {pid}


def test_kinds_hidden_neighbours_and_the_held_out_panorama(world):
    _, _, _, _, ids = world
    seen: list[set[int]] = []
    ev = _evaluation(world, seed=2, variants=[_spy(world, seen)])
    held = {h.panorama_id: h for h in ev.sample + ev.absent}
    assert {h.panorama_id for h in ev.sample} == set(ids[:6])  # 7 has no neighbour ...
    # ... and is held out as a photo of a place the database does not hold.
    assert [h.panorama_id for h in ev.absent] == [ids[6]]
    assert set(held[ids[6]].truths) == {ABSENT_PLACE}
    assert held[ids[6]].truths[ABSENT_PLACE].positives == frozenset()
    outcomes = ev.run().outcomes
    p1, p3, p4, p5 = ids[0], ids[2], ids[3], ids[4]
    kinds_of = {pid: {o.kind for o in outcomes if o.panorama_id == pid} for pid in held}
    assert kinds_of[p1] == {SAME_CAPTURE, CROSS_TIME, CROSS_POSITION}
    assert kinds_of[p5] == {SAME_CAPTURE, CROSS_POSITION}  # no captured_at
    for o in outcomes:
        ranked = {r["panorama"] for r in o.results}
        truth = held[o.panorama_id].truths[o.kind]
        assert not ranked & truth.dropped, (o.kind, o.panorama_id)
        if o.kind == SAME_CAPTURE:
            assert o.panorama_id in ranked
        else:
            assert o.panorama_id not in ranked
        assert all(r["right"] == (r["panorama"] in truth.positives) for r in o.results)
    ct1 = [o for o in outcomes if o.panorama_id == p1 and o.kind == CROSS_TIME]
    assert ct1 and all(p3 not in {r["panorama"] for r in o.results} for o in ct1)  # same date
    cp1 = [o for o in outcomes if o.panorama_id == p1 and o.kind == CROSS_POSITION]
    assert all(p3 in {r["panorama"] for r in o.results} for o in cp1)
    assert all(p4 not in {r["panorama"] for r in o.results} for o in cp1)  # merged with 1
    # one ranking per crop, kind and variant: 2 widths x 1 crop x the panorama's kinds
    assert len(seen) == 2 * sum(len(h.truths) for h in ev.sample + ev.absent) == len(outcomes)


def test_every_variant_ranks_the_same_crops_and_is_decided(world):
    ev = _evaluation(world, seed=3)
    default = ev.variants[0]

    def worst_first(query, candidates):
        return list(reversed(default.rank(query, candidates)))

    ev = _evaluation(world, seed=3, variants=[default, RankingVariant("reversed", worst_first)])
    report = ev.run()
    keys = {v: {o.pair_key for o in report.outcomes if o.variant == v} for v in report.variants}
    assert report.variants == ["default", "reversed"] and keys["default"] == keys["reversed"]
    (decision,) = report.decisions
    assert decision.variant == "reversed" and not decision.use_variant
    assert {r.variant for r in report.rows} == {"default", "reversed"}


def test_the_state_file_resumes(world):
    ev = _evaluation(world, seed=4, max_panoramas=3)
    first = ev.run()
    lines = ev.state.path.read_text().splitlines()
    # 3 with a neighbour + 1 without (absent-place): one line each.
    assert len(lines) == 4 and first.database["n_evaluated_now"] == 4

    def refuse(query, candidates):
        raise AssertionError("a done panorama was evaluated again")

    again = _evaluation(world, seed=4, max_panoramas=3, variants=[RankingVariant("default", refuse)])
    assert again.state.path == ev.state.path
    report = again.run()
    assert report.database["n_resumed"] == 4 and report.database["n_evaluated_now"] == 0
    assert [o.to_dict() for o in report.outcomes] == [o.to_dict() for o in first.outcomes]
    # a line cut short by a crash: that panorama alone is done again
    ev.state.path.write_text("\n".join(lines[:3]) + "\n" + lines[3][: len(lines[3]) // 2])
    redo = _evaluation(world, seed=4, max_panoramas=3).run()
    assert redo.database["n_evaluated_now"] == 1
    assert len(ev.state.path.read_text().splitlines()) == 5  # the torn line, then a whole one
    # other parameters: another state file
    assert _evaluation(world, seed=5, max_panoramas=3).state.path != ev.state.path


def test_panoloc_eval_self_writes_the_report(world, monkeypatch, capsys):
    from app.cli import main
    from app.core.config import get_settings
    from app.eval.self_eval import cli as self_cli

    settings = world[0]
    monkeypatch.setenv("PANOLOC_DATA_DIR", str(settings.data_dir))
    monkeypatch.setenv("PANOLOC_BACKBONE", "tiny-test")
    monkeypatch.setenv("PANOLOC_PANO_HEIGHT_PX", str(PANO_HEIGHT_PX))
    monkeypatch.setenv("PANOLOC_SELF_EVAL_NEIGHBOUR_RADIUS_M", "30")
    limited = []
    monkeypatch.setattr(self_cli, "limit_cpu", limited.append)  # not this test process
    get_settings.cache_clear()
    try:
        assert main(["eval", "self", "--seed", "6", "--crops-per-size", "1", "--no-progress",
                     "--nice", "3"]) == 0
        out = capsys.readouterr().out
        assert main(["eval", "self", "--variants", "nope", "--no-progress", "--nice", "0"]) == 2
        assert "unknown ranking variant" in capsys.readouterr().err
        assert main(["eval", "self", "--crops-per-size", "0", "--no-progress", "--nice", "0"]) == 2
        assert "crops_per_size must be in [1, 50], got 0" in capsys.readouterr().err
    finally:
        get_settings.cache_clear()
    assert limited == [3]  # the unknown variant was refused before any work
    assert "self-evaluation of 6 panoramas" in out and "1 without one (absent-place)" in out
    assert "| cross-time | 640 | default |" in out
    report = json.loads((settings.data_dir / "stats" / "accuracy.json").read_text())
    assert report["parameters"]["seed"] == 6 and report["parameters"]["neighbour_radius_m"] == 30
    assert {r["kind"] for r in report["rows"]} == {SAME_CAPTURE, CROSS_TIME, CROSS_POSITION}
    outcomes = json.loads((settings.data_dir / report["outcomes_file"]).read_text())["outcomes"]
    # The table's rows: every crop but the absent-place ones (no recall to report).
    assert sum(r["n_crops"] for r in report["rows"]) == len(
        [o for o in outcomes if o["kind"] != ABSENT_PLACE])
    key = report["parameters"]["state_key"]
    assert state_path(settings.data_dir, key).is_file()


def test_a_variant_may_rank_each_held_out_panorama_with_its_own_fit(world):
    ev = _evaluation(world, seed=7, max_panoramas=2)
    default = ev.variants[0]
    prepared, ranked_for = [], []

    def leave_out(held):
        prepared.append(held.panorama_id)

        def rank(query, candidates):
            ranked_for.append(held.panorama_id)
            return default.rank(query, candidates)

        return rank

    def never(query, candidates):
        raise AssertionError("rank is replaced by leave_out's")

    ev = _evaluation(world, seed=7, max_panoramas=2,
                     variants=[default, RankingVariant("fit-without-it", never, leave_out)])
    report = ev.run()
    # once each, in sample order (the absent-place ones last)
    assert prepared == [h.panorama_id for h in ev.sample + ev.absent]
    assert ranked_for == [o.panorama_id for o in report.outcomes if o.variant == "fit-without-it"]
