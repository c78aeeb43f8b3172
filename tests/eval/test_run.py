"""The whole harness on tiny synthetic panoramas with the tiny-test backbone: every row runs,
outputs are written, the sanity label travels, and the CLI works standalone."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from app.core.config import Settings
from app.eval import methods as M
from app.eval.cli import main as eval_main
from app.eval.make_queries import QueryRenderConfig, make_queries
from app.eval.run import run_evaluation
from app.services.model import VisionModel
from tests.support.fixtures import _fresh_engines  # noqa: F401  (autouse fixture)


def _pano(seed: int, height: int = 128) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, size=(16, 32, 3), dtype=np.uint8)
    return cv2.resize(small, (2 * height, height), interpolation=cv2.INTER_CUBIC)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    rows = ["file,lat,lon"]
    for i in range(3):
        cv2.imwrite(str(root / f"p{i}.png"), cv2.cvtColor(_pano(i), cv2.COLOR_RGB2BGR))
        rows.append(f"p{i}.png,47.0,{8 + i * 0.01}")
    (root / "panoramas.csv").write_text("\n".join(rows) + "\n")
    make_queries(root, root / "ds", QueryRenderConfig(n_per_pano=1, width_px=96), sanity=True,
                 progress=False)
    return root / "ds"


@pytest.fixture(scope="module")
def settings():
    return Settings(backbone="tiny-test", pano_height_px=128, whitening_dim=16)


def test_all_rows_in_one_run(dataset, settings, tmp_path, monkeypatch):
    calls = []
    extract_local = VisionModel.extract_panorama_local

    def counting(self, image):
        calls.append(image.shape)
        return extract_local(self, image)

    monkeypatch.setattr(VisionModel, "extract_panorama_local", counting)
    summary = run_evaluation(dataset, tmp_path / "out", settings=settings, progress=False)
    # three rows verify geometrically; each panorama's local features are extracted once,
    # from the original image (as the worker does)
    assert calls == [(128, 256, 3)] * 3
    names = [r.name for r in summary.results]
    assert names == [
        "4 views (cubemap)", "8 views", "paper sliding window, no wrap, stride 2",
        "paper sliding window, no wrap, stride 3", "+ wrap-around (seamless)",
        "+ multi-FOV windows", "multi-FOV + whitening", "multi-FOV + spatial re-scoring",
        "multi-FOV + heading verification & refinement by rendered views",
        "multi-FOV + spatial re-scoring + heading verification",
        "multi-FOV + geometric verification",
        "default pipeline",
        "default pipeline without geometric verification",
        "default pipeline without neighbour fusion",
        "default pipeline + re-ranking by rendered views (blend 0.5)",
        "default pipeline + learned whitening (forced on)",
    ]
    for r in summary.results:
        assert r.n_queries == 3 and r.extraction_s_per_pano > 0 and r.query_ms > 0
        assert all(0 <= v <= 1 for v in r.recall_curve)
        assert r.recall_curve == sorted(r.recall_curve) and r.recall_at[20] == 1.0  # 3 panoramas
    by = {r.name: r for r in summary.results}
    # the two paper rows share one CNN pass: same cost apart from the (cheap) pooling
    assert by["paper sliding window, no wrap, stride 2"].extraction_s_per_pano == pytest.approx(
        by["paper sliding window, no wrap, stride 3"].extraction_s_per_pano, rel=0.5)
    # the local features' cost counts in the rows that verify only
    assert (by["default pipeline"].extraction_s_per_pano
            > by["default pipeline without geometric verification"].extraction_s_per_pano)
    assert "SANITY CHECK (same capture)" in summary.table_path.read_text()
    meta = json.loads(summary.json_path.read_text())["meta"]
    assert meta["sanity_check"] and meta["n_queries"] == 3 and meta["backbone"] == "tiny-test"
    assert summary.plot_path.stat().st_size > 1000


def test_the_service_row_through_the_api(dataset, live_server, tmp_path):
    """``--api``: the panoramas are uploaded and waited for, then each query is sent."""
    api = live_server(with_worker=True)
    summary = run_evaluation(dataset, tmp_path / "out", api_url=api, progress=False)
    (row,) = summary.results
    assert row.name.startswith(f"service at {api} (") and row.n_queries == 3
    assert row.extraction_s_per_pano > 0 and row.query_ms > 0
    assert row.recall_at[20] == 1.0  # every one of the 3 panoramas was ranked
    assert json.loads(summary.json_path.read_text())["meta"]["api_url"] == api


def test_view_windows_are_the_view_yaws(dataset, settings):
    model = VisionModel.from_settings(settings)
    ws = M.view_windows(model, _pano(0), 8)
    np.testing.assert_allclose(ws.yaw_deg, np.arange(-180, 180, 45))
    assert len(ws) == 8 and np.allclose(np.linalg.norm(ws.descriptors, axis=1), 1, atol=1e-5)
    # the paper's sliding rows have no window crossing the seam
    sets, _ = M.windows_for(M.extract_sliding_pass(model, [_pano(0)], M.paper_pano_config(model)),
                            model, M.method_specs(model, False, ("paper-s2",))[0].window_config)
    assert np.all(sets[0].start_cell + sets[0].width_cells <= 256 // 32)


def test_cli_standalone_subset(dataset, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PANOLOC_BACKBONE", "tiny-test")
    monkeypatch.setenv("PANOLOC_PANO_HEIGHT_PX", "128")
    from app.core.config import get_settings

    get_settings.cache_clear()
    try:
        rc = eval_main(["run", str(dataset), "--out", str(tmp_path / "o"), "--methods",
                        "views4", "wrap", "--no-progress"])
    finally:
        get_settings.cache_clear()
    assert rc == 0
    out = capsys.readouterr().out
    assert "| 4 views (cubemap) |" in out and "| + wrap-around (seamless) |" in out
    assert "8 views" not in out
    assert eval_main(["run", str(tmp_path / "missing"), "--no-progress"]) == 2
