"""The cross-capture protocol: a tiny synthetic series set built into a dataset folder, run
with the tiny-test backbone — the left-out member is never returned for its own queries, the
dataset's correct radius is used, Recall@N comes per kind, the CROSS-CAPTURE label travels."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from app.core.config import Settings
from app.eval.cli import main as eval_main
from app.eval.cross_capture import asset_id, make_cross_capture
from app.eval.dataset import CROSS_CAPTURE_LABEL, load_dataset
from app.eval.make_queries import QueryRenderConfig
from app.eval.run import run_evaluation
from app.exceptions import InvalidInputError
from tests.support.fixtures import _fresh_engines  # noqa: F401  (autouse fixture)

# Members of one series ~50 m apart (0.00045° of latitude), series and distractors >= 10 km.
MEMBERS = [  # file, lat, lon, series, member, kind
    ("alpha_0.png", 47.0, 8.0, "alpha", "alpha_0", "time_of_day"),
    ("alpha_1.png", 47.00045, 8.0, "alpha", "alpha_1", "time_of_day"),
    ("beta_0.png", 47.1, 8.1, "beta", "beta_0", "viewpoint"),
    ("beta_1.png", 47.10045, 8.1, "beta", "beta_1", "viewpoint"),
]
CONFIG = QueryRenderConfig(n_per_pano=2, seed=3, width_px=96)


def _pano(seed: int, height: int = 128) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, size=(16, 32, 3), dtype=np.uint8)
    return cv2.resize(small, (2 * height, height), interpolation=cv2.INTER_CUBIC)


def _write(folder, rows, fields):
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / "manifest.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    """(series folder, distractor folder): 2 series of 2 members, 2 distractors of which one
    is a copy of ``alpha_0`` (the same source asset, another file)."""
    root = tmp_path_factory.mktemp("cc")
    series, distractors = root / "series", root / "distractors"
    rows = []
    for i, (file, lat, lon, s, member, kind) in enumerate(MEMBERS):
        series.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(series / file), _pano(i))
        rows.append({"file": file, "lat": lat, "lon": lon, "heading_deg": "", "series": s,
                     "member": member, "kind": kind, "position_source": "measured",
                     "source": f"repo@abc:hdri/{member}_1k.hdr"})
    _write(series, rows, list(rows[0]))
    drows = []
    for j, (name, source) in enumerate([("d_copy.png", "other@def:x/alpha_0_2k.hdr"),
                                        ("d_other.png", "other@def:x/elsewhere_1k.hdr")]):
        distractors.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(distractors / name), _pano(10 + j))
        drows.append({"file": name, "lat": 47.3 + 0.1 * j, "lon": 8.3, "source": source})
    _write(distractors, drows, list(drows[0]))
    return series, distractors


@pytest.fixture(scope="module")
def dataset(sources, tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "cc"
    make_cross_capture(*sources, out, CONFIG, progress=False)
    return out


@pytest.fixture(scope="module")
def settings():
    return Settings(backbone="tiny-test", pano_height_px=128, whitening_dim=16)


def test_absent_place_variant_leaves_out_the_whole_series(sources, tmp_path):
    """--leave-out series: each query's exclude_file lists every member of its series (the
    database does not hold its place), the same rendered queries as the default variant."""
    path = make_cross_capture(*sources, tmp_path / "absent", CONFIG, progress=False,
                              leave_out="series")
    ds = load_dataset(path.parent)
    series_of = {i: m[3] for i, m in enumerate(MEMBERS)}
    for q, excluded in zip(ds.queries, ds.excluded_indices()):
        assert excluded == {i for i, s in series_of.items() if s == q.extra["series"]}
        assert len(excluded) == 2
    assert json.loads((path.parent / "dataset.json").read_text())["leave_out"] == "series"
    with pytest.raises(InvalidInputError, match="leave_out must be one of capture, series"):
        make_cross_capture(*sources, tmp_path / "bad", CONFIG, progress=False, leave_out="place")


def test_dataset_folder_layout_label_and_left_out_copies(dataset, sources, tmp_path):
    text = (dataset / "queries.csv").read_text()
    assert text.startswith(f"# {CROSS_CAPTURE_LABEL}")
    ds = load_dataset(dataset)
    assert ds.cross_capture and not ds.sanity_check and ds.label == CROSS_CAPTURE_LABEL
    assert ds.threshold_m == 100.0
    # 4 members + 1 distractor: the copy of alpha_0 is no distractor (same capture)
    assert [p.name for p in ds.panoramas] == [m[0] for m in MEMBERS] + ["d_other.png"]
    assert len(ds.queries) == 8
    excluded = ds.excluded_indices()
    for i, q in enumerate(ds.queries):
        member = i // CONFIG.n_per_pano
        assert excluded[i] == {member}  # the member it was rendered from, and only that
        assert q.extra["kind"] == MEMBERS[member][5] and q.extra["series"] == MEMBERS[member][3]
        assert (q.lat, q.lon) == pytest.approx(MEMBERS[member][1:3])
        assert q.heading_deg is None  # members are not aligned: no heading to score
    assert ds.groups == [m[5] for m in MEMBERS for _ in range(CONFIG.n_per_pano)]
    info = json.loads((dataset / "dataset.json").read_text())
    assert info["distractor_copies_of_members"] == ["d_copy.png"]
    assert info["queries_per_kind"] == {"time_of_day": 4, "viewpoint": 4}
    assert info["series_with_synthetic_positions"] == []
    # same seed, same queries; the copy kept on request
    again = make_cross_capture(*sources, tmp_path / "again", CONFIG,
                               keep_distractor_copies=True, progress=False)
    assert again.exists() and [q.path.read_bytes() for q in load_dataset(again.parent).queries] == [
        q.path.read_bytes() for q in ds.queries]
    assert len(load_dataset(tmp_path / "again").panoramas) == 6


def test_run_leaves_the_member_out_uses_the_radius_and_reports_per_kind(dataset, settings,
                                                                        tmp_path):
    methods = ["views4", "whitening", "default"]
    summary = run_evaluation(dataset, tmp_path / "out", methods=methods, settings=settings,
                             progress=False)
    ds = load_dataset(dataset)
    excluded = ds.excluded_indices()
    for r in summary.results:
        for i, q in enumerate(r.per_query):
            # 5 panoramas, one left out: the other 4 are ranked, never the left-out one
            assert len(q["top"]) == 4 and not set(q["top"]) & excluded[i], (r.name, i)
            assert q["kind"] == ds.queries[i].extra["kind"]
        # within 100 m (the dataset's radius) the other member always counts: it is ranked
        assert r.recall_at[20] == 1.0
        assert set(r.recall_by_group) == {"time_of_day", "viewpoint"}
        assert all(g["n_queries"] == 4 and set(g["recall_at"]) == {1, 5, 10}
                   for g in r.recall_by_group.values())
    meta = json.loads(summary.json_path.read_text())["meta"]
    assert meta["threshold_m"] == 100.0 and meta["threshold_source"] == "dataset.json"
    assert meta["label"] == CROSS_CAPTURE_LABEL and meta["cross_capture"]
    assert meta["n_queries_with_exclusions"] == 8
    table = summary.table_path.read_text()
    assert table.startswith(f"**{CROSS_CAPTURE_LABEL}**") and "SANITY" not in table
    assert "Recall@N per query kind (queries: time_of_day: 4, viewpoint: 4)" in table
    assert ("| Method | time_of_day R@1 | time_of_day R@5 | time_of_day R@10 | viewpoint R@1 |"
            in table)
    # 25 m given on the command line: the only panorama that close is the left-out source,
    # so nothing is correct (had it been returned, every query would be)
    tight = run_evaluation(dataset, tmp_path / "tight", methods=["views4"], settings=settings,
                           threshold_m=25.0, progress=False)
    assert tight.results[0].recall_at[20] == 0.0
    assert json.loads(tight.json_path.read_text())["meta"]["threshold_source"] == "command line"


def test_service_answers_are_filtered_of_the_left_out_member(dataset, live_server, tmp_path):
    api = live_server(with_worker=True, pano_height_px=128, position_merge_m=0.0)
    summary = run_evaluation(dataset, tmp_path / "api", api_url=api, progress=False,
                             max_queries=4)
    (r,) = summary.results
    excluded = load_dataset(dataset).excluded_indices()
    assert r.n_queries == 4 and "filtered out" in r.notes
    for i, q in enumerate(r.per_query):
        assert q["top"] and not set(q["top"]) & excluded[i]
    assert r.recall_at[20] == 1.0 and set(r.recall_by_group) == {"time_of_day"}


def test_cli_builds_it(sources, tmp_path, capsys):
    series, distractors = sources
    assert eval_main(["make-cross-capture", "--series", str(series), "--distractors",
                      str(distractors), "--out", str(tmp_path / "c"), "--n-per-member", "1",
                      "--width-px", "64", "--threshold-m", "80", "--no-progress"]) == 0
    assert "queries.csv" in capsys.readouterr().out
    ds = load_dataset(tmp_path / "c")
    assert ds.threshold_m == 80.0 and len(ds.queries) == 4
    assert cv2.imread(str(ds.queries[0].path)).shape == (48, 64, 3)


def test_errors_name_the_problem(sources, tmp_path):
    series, distractors = sources
    with pytest.raises(InvalidInputError, match="within the correct radius"):
        # 10 km: a distractor would count as the right place
        make_cross_capture(series, distractors, tmp_path / "x", CONFIG, threshold_m=20_000,
                           progress=False)
    with pytest.raises(InvalidInputError, match="beyond the correct radius"):
        make_cross_capture(series, distractors, tmp_path / "y", CONFIG, threshold_m=30,
                           progress=False)
    # an exclude_file that names no panorama of the database fails at load
    bad = tmp_path / "bad"
    make_cross_capture(series, distractors, bad, QueryRenderConfig(n_per_pano=1, width_px=64),
                       progress=False)
    comment, *body = (bad / "queries.csv").read_text().splitlines(keepends=True)
    rows = list(csv.DictReader(body))
    rows[0]["exclude_file"] = "nowhere.jpg"
    with (bad / "queries.csv").open("w", newline="") as fh:
        fh.write(comment)
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    with pytest.raises(InvalidInputError, match="exclude_file 'nowhere.jpg' is not a panorama"):
        load_dataset(bad)
    (bad / "dataset.json").write_text('{"threshold_m": -1}')
    with pytest.raises(InvalidInputError, match="threshold_m=-1 must be a positive number"):
        load_dataset(bad)


def test_asset_id_drops_size_suffix_and_path():
    assert asset_id("pmndrs/drei-assets@4560:hdri/kiara_1_dawn_1k.hdr", "x") == "kiara_1_dawn"
    assert asset_id("o/r@1:jpg/hikers_cave_2k.jpg", "x") == "hikers_cave"
    assert asset_id("", "Fallback_Name") == "fallback_name"
