"""`VisionModel` built from settings: the pooling a checkpoint was trained with, and the one
ranking call."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from app.core.config import Settings
from app.services.model import VisionModel
from app.vision.panorama import extract_panorama
from app.vision.ranking.candidates import Candidate, RankOptions
from app.vision.ranking.localize import rank_candidates
from tests.support.images import synthetic_panorama
from tests.vision.test_backbones import cirtorch_checkpoint, torchvision_vgg16_state


@pytest.fixture(scope="module")
def vgg_checkpoints(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("weights")
    state = torchvision_vgg16_state()
    features = {k: v for k, v in state.items() if k.startswith("features.")}
    paths = {"torchvision": tmp / "vgg16.pth", "cirtorch": tmp / "vgg16_gem.pth"}
    torch.save(state, paths["torchvision"])
    torch.save(cirtorch_checkpoint(features, 512, "vgg16"), paths["cirtorch"])  # pool.p = 2.7
    return paths


def _model(path, **overrides) -> VisionModel:
    settings = Settings(_env_file=None, backbone="vgg16", backbone_weights=path,
                        pano_height_px=128, **overrides)
    return VisionModel.from_settings(settings)


def test_gem_pools_with_the_checkpoints_learned_p_unless_gem_p_is_set(vgg_checkpoints):
    learned = _model(vgg_checkpoints["cirtorch"])
    assert learned.pooling.conf["p"] == pytest.approx(2.7)
    assert learned.fingerprint["pooling_conf"]["p"] == pytest.approx(2.7)
    chosen = _model(vgg_checkpoints["cirtorch"], gem_p=3.0)  # set explicitly: it wins
    assert chosen.pooling.conf["p"] == 3.0
    assert chosen.fingerprint_hash != learned.fingerprint_hash  # other descriptors
    assert _model(vgg_checkpoints["torchvision"]).pooling.conf["p"] == 3.0  # nothing learned
    assert _model(vgg_checkpoints["cirtorch"], pooling="mac").fingerprint["pooling_conf"] == {}


def test_the_cnn_dtype_is_not_in_the_fingerprint_and_auto_follows_the_cpu(monkeypatch):
    from app.vision.backbones import base

    def model(**overrides):
        return VisionModel.from_settings(Settings(_env_file=None, backbone="tiny-test",
                                                  pano_height_px=128, **overrides))

    f32, b16 = model(cnn_dtype="float32"), model(cnn_dtype="bfloat16")
    assert (f32.backbone.dtype, b16.backbone.dtype) == (torch.float32, torch.bfloat16)
    # Either precision's descriptors are searched together (bench/cnn_dtype.py).
    assert "cnn_dtype" not in f32.fingerprint and f32.fingerprint_hash == b16.fingerprint_hash
    assert model().backbone.dtype == torch.float32  # the default
    for native, dtype in ((True, torch.bfloat16), (False, torch.float32)):
        monkeypatch.setattr(base, "native_bfloat16", lambda device="cpu", n=native: n)
        assert model(cnn_dtype="auto").backbone.dtype == dtype
    monkeypatch.undo()
    assert not base.native_bfloat16("cuda")  # GPUs stay float32 until timed on one
    assert base.resolve_dtype("auto") in ("float32", "bfloat16")
    with pytest.raises(ValueError, match="unknown dtype"):
        base.resolve_dtype("float16")


def test_rank_is_rank_candidates_with_the_models_parts():
    model = VisionModel.from_settings(Settings(_env_file=None, backbone="tiny-test",
                                               pano_height_px=128))
    images = [synthetic_panorama(seed, height_px=128) for seed in range(2)]
    cands = []
    for key, image in enumerate(images):
        f = extract_panorama(image, model.backbone, model.pooling, model.pano_config,
                             model.window_config)
        cands.append(Candidate(key, f.windows, f.band, f.band_top_cell, f.map_height_cells,
                               load_image=lambda image=image: image))
    query = model.describe_query(images[1][32:96, 96:192], 67.5)
    for options in (model.rank_options, RankOptions(heading_verify=True, rerank_k=1)):
        direct = rank_candidates(query, cands, options, model.backbone, model.pooling,
                                 model.pano_width_px)
        ranked = model.rank(query, cands, None if options is model.rank_options else options)
        assert [(r.key, r.score, r.yaw_deg, r.stages) for r in ranked] == [
            (r.key, r.score, r.yaw_deg, r.stages) for r in direct]
        assert np.isfinite([r.score for r in ranked]).all()
