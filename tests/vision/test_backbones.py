"""Backbones: registry, strict weight loading in every supported layout, output shapes and
strides, weight-file errors, and that the bundled Lite0 really is ImageNet-pretrained."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from app.exceptions import ConfigurationError
from app.vision.backbones import BACKBONES, Backbone, create_backbone, register_backbone
from app.vision.backbones.efficientnet_lite import EfficientNetLite0, bundled_weights_path

DATA_DIR = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "cc0-panoramas"


def _image(h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


# --- state dicts written independently of our modules: the published key layouts ----------


def _conv(c_out: int, c_in: int, k: int, gen: torch.Generator) -> torch.Tensor:
    return torch.randn((c_out, c_in, k, k), generator=gen) * (2.0 / (c_in * k * k)) ** 0.5


def _bn(prefix: str, c: int) -> dict[str, torch.Tensor]:
    return {
        f"{prefix}.weight": torch.ones(c), f"{prefix}.bias": torch.zeros(c),
        f"{prefix}.running_mean": torch.zeros(c), f"{prefix}.running_var": torch.ones(c),
        f"{prefix}.num_batches_tracked": torch.tensor(0),
    }


def torchvision_vgg16_state(seed: int = 0) -> dict[str, torch.Tensor]:
    """Random weights with the keys and shapes of torchvision's ``vgg16().state_dict()``."""
    gen = torch.Generator().manual_seed(seed)
    convs = [(0, 3, 64), (2, 64, 64), (5, 64, 128), (7, 128, 128), (10, 128, 256),
             (12, 256, 256), (14, 256, 256), (17, 256, 512), (19, 512, 512), (21, 512, 512),
             (24, 512, 512), (26, 512, 512), (28, 512, 512)]
    state = {}
    for idx, c_in, c_out in convs:
        state[f"features.{idx}.weight"] = _conv(c_out, c_in, 3, gen)
        state[f"features.{idx}.bias"] = torch.zeros(c_out)
    # The classifier (~120M params in torchvision) must be ignored; small stand-ins suffice.
    state["classifier.0.weight"] = torch.zeros(8, 4)
    state["classifier.0.bias"] = torch.zeros(8)
    return state


def torchvision_resnet50_state(seed: int = 0) -> dict[str, torch.Tensor]:
    """Random weights with the keys and shapes of torchvision's ``resnet50().state_dict()``."""
    gen = torch.Generator().manual_seed(seed)
    state = {"conv1.weight": _conv(64, 3, 7, gen), **_bn("bn1", 64)}
    c_in = 64
    for layer, (blocks, width) in enumerate(zip((3, 4, 6, 3), (64, 128, 256, 512)), start=1):
        for b in range(blocks):
            p = f"layer{layer}.{b}"
            state[f"{p}.conv1.weight"] = _conv(width, c_in, 1, gen)
            state.update(_bn(f"{p}.bn1", width))
            state[f"{p}.conv2.weight"] = _conv(width, width, 3, gen)
            state.update(_bn(f"{p}.bn2", width))
            state[f"{p}.conv3.weight"] = _conv(width * 4, width, 1, gen) * 0.2
            state.update(_bn(f"{p}.bn3", width * 4))
            if b == 0:
                state[f"{p}.downsample.0.weight"] = _conv(width * 4, c_in, 1, gen)
                state.update(_bn(f"{p}.downsample.1", width * 4))
            c_in = width * 4
    state["fc.weight"] = torch.zeros(1000, 2048)
    state["fc.bias"] = torch.zeros(1000)
    return state


def cirtorch_checkpoint(features: dict[str, torch.Tensor], dim: int, arch: str) -> dict:
    """The cnnimageretrieval-pytorch checkpoint layout (GeM + learned whitening)."""
    state = dict(features)
    state["pool.p"] = torch.tensor([2.7])
    state["whiten.weight"] = torch.eye(dim)[:16].clone()
    state["whiten.bias"] = torch.arange(16, dtype=torch.float32)
    meta = {"architecture": arch, "pooling": "gem", "whitening": True, "local_whitening": False,
            "regional": False, "mean": [0.5, 0.4, 0.3], "std": [0.2, 0.25, 0.3], "outputdim": dim}
    return {"epoch": 10, "meta": meta, "state_dict": state}


def to_cirtorch_resnet_keys(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    names = {"conv1": "features.0", "bn1": "features.1", "layer1": "features.4",
             "layer2": "features.5", "layer3": "features.6", "layer4": "features.7"}
    out = {}
    for key, value in state.items():
        head, _, rest = key.partition(".")
        if head in names:
            out[f"{names[head]}.{rest}"] = value
    return out


# --- registry ------------------------------------------------------------------------------


def test_registry_has_the_builtins_and_unknown_names_list_them():
    assert {"efficientnet-lite0", "vgg16", "resnet50", "tiny-test"} <= set(BACKBONES)
    with pytest.raises(ValueError, match="unknown backbone 'nope'.*efficientnet-lite0.*resnet50.*tiny-test.*vgg16"):
        create_backbone("nope")


def test_unknown_conf_option_and_bad_layer_are_value_errors():
    with pytest.raises(ValueError, match="unknown option.*'colour'"):
        create_backbone("tiny-test", {"colour": 1})
    with pytest.raises(ValueError, match="unknown layer 'layer9'.*layer3.*layer4"):
        create_backbone("resnet50", {"layer": "layer9", "weights_path": "/nonexistent"})
    with pytest.raises(ValueError, match="unknown layer 'stem'"):
        create_backbone("efficientnet-lite0", {"layer": "stem"})


def test_register_rejects_duplicate_names():
    with pytest.raises(ValueError, match="already registered"):
        register_backbone(type("Dup", (Backbone,), {"name": "tiny-test"}))


# --- efficientnet-lite0 --------------------------------------------------------------------


@pytest.fixture(scope="module")
def lite0() -> Backbone:
    return create_backbone("efficientnet-lite0")


def test_lite0_bundled_state_dict_loads_strictly(lite0):
    state = torch.load(bundled_weights_path(), map_location="cpu", weights_only=True)
    net = EfficientNetLite0()
    net.load_state_dict(state, strict=True)  # raises on any missing/unexpected key or shape
    assert set(lite0.net.state_dict()) == set(state)
    for key in ("_conv_stem.weight", "_blocks.15._project_conv.weight", "_conv_head.weight", "_fc.bias"):
        assert torch.equal(lite0.net.state_dict()[key], state[key])
    assert (lite0.input_mean, lite0.input_std) == ((127.0,) * 3, (128.0,) * 3)


def test_lite0_in_bfloat16_computes_in_it_and_stays_close_to_float32(lite0):
    b16 = create_backbone("efficientnet-lite0", dtype="bfloat16")
    assert b16.dtype == torch.bfloat16 and lite0.dtype == torch.float32
    image = _image(256, 512, seed=3)
    a, b = lite0.feature_map(image), b16.feature_map(image)
    assert b.dtype == np.float32 and b.shape == a.shape
    cosine = np.sum(a * b, axis=0) / (np.linalg.norm(a, axis=0) * np.linalg.norm(b, axis=0) + 1e-12)
    assert cosine.min() > 0.98, cosine.min()  # a real panorama band: ~0.998 mean
    assert not np.array_equal(a, b)  # really another precision
    with pytest.raises(ValueError, match="unknown dtype"):
        create_backbone("tiny-test", dtype="float16")


@pytest.mark.parametrize(("layer", "channels"), [("head", 1280), ("blocks", 320)])
@pytest.mark.parametrize(("h", "w"), [(64, 128), (96, 320)])
def test_lite0_shapes(lite0, layer, channels, h, w):
    model = lite0 if layer == "blocks" else create_backbone("efficientnet-lite0", {"layer": layer})
    fmap = model.feature_map(_image(h, w))
    assert model.out_channels == channels and model.output_stride == 32
    assert fmap.shape == (channels, h // 32, w // 32) and fmap.dtype == np.float32
    assert np.isfinite(fmap).all()


def test_lite0_full_panorama_map_is_16_by_32_and_same_padding_rounds_up(lite0):
    assert lite0.conf["layer"] == "blocks"  # the default layer
    assert lite0.feature_map(_image(512, 1024)).shape == (320, 16, 32)
    # TF "SAME": ceil(n / 32) cells for sizes that are not multiples of the stride.
    assert lite0.feature_map(_image(100, 200)).shape == (320, 4, 7)


def test_lite0_batch_equals_single(lite0):
    images = np.stack([_image(64, 128, seed) for seed in range(2)])
    batch = lite0.feature_maps(images)
    assert np.allclose(batch[1], lite0.feature_map(images[1]), atol=1e-4)


@pytest.mark.parametrize("layer", ["blocks", "head"])
@pytest.mark.parametrize("onednn", [True, False])
def test_lite0_folded_network_equals_the_module_by_module_one(layer, onednn, monkeypatch):
    """`FoldedLite0` (BN folded, channels-last; oneDNN on the CPU, ``F.conv2d`` elsewhere, as
    on a GPU) computes the checkpoint's network: equal up to float rounding, odd sizes and
    batches included, and its buffers stay out of the state dict."""
    import app.vision.backbones.efficientnet_lite as lite

    if not onednn:
        monkeypatch.setattr(lite, "_onednn", lambda x: False)
    model = create_backbone("efficientnet-lite0", {"layer": layer})
    assert set(model.state_dict()) == {f"net.{k}" for k in model.net.state_dict()}
    for shape in [(2, 3, 96, 320), (1, 3, 97, 131)]:
        x = torch.randn(shape, generator=torch.Generator().manual_seed(0)) * 1.5
        with torch.inference_mode():
            reference = model.net.features(x, layer)
            folded = model(x)
        assert folded.shape == reference.shape and folded.is_contiguous()
        assert (folded - reference).abs().max() <= 1e-4 * reference.abs().max()
    # The same check on a folded copy of OTHER weights fails: the test can tell.
    other = lite.FoldedLite0(EfficientNetLite0().eval(), layer)
    with torch.inference_mode():
        assert (other(x) - reference).abs().max() > 0.1 * reference.abs().max()


# (panorama, column offset of a 256-px-wide crop of rows 128..384 at 1024x512, ImageNet
# class index, what it shows). Indices: 698 palace, 970 alp, 979 valley, 980 volcano.
PRETRAINED_CASES = [
    ("ph_immenstadter_horn.jpg", 0, 970, "alpine meadow below a mountain"),
    ("ph_blue_grotto.jpg", 768, 979, "pool in a rock gorge"),
    ("ph_st_peters_square_night.jpg", 256, 698, "St Peter's Square facade"),
    ("ph_kloofendal_overcast.jpg", 512, 980, "rocky hilltop"),
]


def _pretrained_crops() -> tuple[np.ndarray, torch.Tensor]:
    if not DATA_DIR.is_dir():
        pytest.skip(f"shared panoramas not found at {DATA_DIR}")
    crops = []
    for file, x0, _, _ in PRETRAINED_CASES:
        bgr = cv2.imread(str(DATA_DIR / file))
        if bgr is None:
            pytest.skip(f"panorama {file} missing from {DATA_DIR}")
        pano = cv2.resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), (1024, 512), interpolation=cv2.INTER_AREA)
        crop = np.roll(pano, -x0, axis=1)[128:384, :256]
        crops.append(cv2.resize(crop, (224, 224), interpolation=cv2.INTER_AREA))
    return np.stack(crops), torch.tensor([c for _, _, c, _ in PRETRAINED_CASES])


def test_lite0_is_imagenet_pretrained_on_real_photos(lite0):
    crops, classes = _pretrained_crops()
    probs = lite0.classify(lite0.preprocess(crops))
    p_ref = probs[torch.arange(len(classes)), classes]
    assert torch.equal(probs.argmax(dim=1), classes), f"top-1 {probs.argmax(dim=1).tolist()}"
    assert (p_ref > 0.4).all(), f"confidence of the expected classes {p_ref.tolist()}"

    # The same check on a randomly initialised copy fails: the test can tell.
    torch.manual_seed(0)
    random_net = EfficientNetLite0().eval()
    with torch.inference_mode():
        random_probs = random_net(lite0.preprocess(crops)).softmax(dim=1)
    assert (random_probs[torch.arange(len(classes)), classes] < 0.05).all()


# --- vgg16 ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def vgg_files(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("vgg")
    state = torchvision_vgg16_state()
    features = {k: v for k, v in state.items() if k.startswith("features.")}
    paths = {"torchvision": tmp / "vgg16_tv.pth", "cirtorch": tmp / "vgg16_gem.pth"}
    torch.save(state, paths["torchvision"])
    torch.save(cirtorch_checkpoint(features, 512, "vgg16"), paths["cirtorch"])
    return paths


@pytest.mark.parametrize("layout", ["torchvision", "cirtorch"])
def test_vgg16_loads_both_layouts_with_stride_16(vgg_files, layout):
    model = create_backbone("vgg16", {"weights_path": vgg_files[layout]})
    assert torch.equal(model.features[28].weight, torchvision_vgg16_state()["features.28.weight"])
    assert model.output_stride == 16 and model.out_channels == 512
    for h, w in [(64, 128), (32, 96)]:
        fmap = model.feature_map(_image(h, w))
        assert fmap.shape == (512, h // 16, w // 16)
        assert (fmap >= 0).all() and fmap.max() > 0  # ends with conv5_3's ReLU
    if layout == "torchvision":
        assert model.learned_gem_p is None
        assert model.input_mean == pytest.approx((123.675, 116.28, 103.53))
    else:
        assert model.learned_gem_p == pytest.approx(2.7)
        assert model.input_mean == pytest.approx((127.5, 102.0, 76.5))  # meta mean x 255
        assert model.input_std == pytest.approx((51.0, 63.75, 76.5))


# --- resnet50 ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def resnet_files(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("resnet")
    state = torchvision_resnet50_state()
    paths = {"torchvision": tmp / "r50_tv.pth", "cirtorch": tmp / "r50_gem.pth"}
    torch.save(state, paths["torchvision"])
    torch.save(cirtorch_checkpoint(to_cirtorch_resnet_keys(state), 2048, "resnet50"), paths["cirtorch"])
    return paths


@pytest.mark.parametrize("layout", ["torchvision", "cirtorch"])
@pytest.mark.parametrize(("layer", "channels", "stride"), [("layer3", 1024, 16), ("layer4", 2048, 32)])
def test_resnet50_layers_and_layouts(resnet_files, layout, layer, channels, stride):
    model = create_backbone("resnet50", {"weights_path": resnet_files[layout], "layer": layer})
    expected = torchvision_resnet50_state()
    assert torch.equal(model.layer3[5].conv2.weight, expected["layer3.5.conv2.weight"])
    assert torch.equal(model.conv1.weight, expected["conv1.weight"])
    assert model.out_channels == channels and model.output_stride == stride
    for h, w in [(64, 128), (96, 160)]:
        fmap = model.feature_map(_image(h, w))
        assert fmap.shape == (channels, h // stride, w // stride)
        assert np.isfinite(fmap).all()
    assert (model.learned_gem_p is not None) == (layout == "cirtorch")


def test_resnet50_default_layer_is_layer4(resnet_files):
    model = create_backbone("resnet50", {"weights_path": resnet_files["torchvision"]})
    assert (model.layer, model.out_channels, model.output_stride) == ("layer4", 2048, 32)


# --- weight-file errors --------------------------------------------------------------------


@pytest.mark.parametrize("name", ["vgg16", "resnet50"])
def test_required_weights_missing_names_the_setting(name, tmp_path):
    with pytest.raises(ConfigurationError, match="PANOLOC_BACKBONE_WEIGHTS"):
        create_backbone(name)
    missing = tmp_path / "nope.pth"
    with pytest.raises(ConfigurationError, match=r"nope\.pth.*does not exist.*PANOLOC_BACKBONE_WEIGHTS"):
        create_backbone(name, {"weights_path": missing})


def test_unreadable_weights_file(tmp_path):
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"this is not a checkpoint")
    with pytest.raises(ConfigurationError, match=r"garbage\.pth.*not a readable.*PANOLOC_BACKBONE_WEIGHTS"):
        create_backbone("vgg16", {"weights_path": garbage})
    with pytest.raises(ConfigurationError, match=r"garbage\.pth"):
        create_backbone("efficientnet-lite0", {"weights_path": garbage})


def test_state_dict_of_another_architecture_lists_keys(vgg_files, tmp_path):
    with pytest.raises(ConfigurationError, match=r"missing keys \d+ \[.*conv1\.weight.*unexpected keys \d+ \[.*features\.0\.bias"):
        create_backbone("resnet50", {"weights_path": vgg_files["torchvision"]})
    partial = torchvision_vgg16_state()
    del partial["features.28.weight"]
    partial["features.28.weight"] = torch.zeros(512, 512, 1, 1)
    path = tmp_path / "wrong_shape.pth"
    torch.save(partial, path)
    with pytest.raises(ConfigurationError, match=r"shape mismatches 1 \[features\.28\.weight"):
        create_backbone("vgg16", {"weights_path": path})


# --- tiny-test -----------------------------------------------------------------------------


def test_tiny_is_deterministic_and_stride_32():
    a, b = create_backbone("tiny-test"), create_backbone("tiny-test")
    image = _image(256, 512)
    fmap = a.feature_map(image)
    assert fmap.shape == (64, 8, 16) and a.out_channels == 64 and a.output_stride == 32
    assert np.array_equal(fmap, b.feature_map(image))
    assert not np.array_equal(fmap, create_backbone("tiny-test", {"seed": 1}).feature_map(image))
    with pytest.raises(ConfigurationError, match="takes no weights file"):
        create_backbone("tiny-test", {"weights_path": "/some/file.pth"})


def test_tiny_discriminates_images():
    """Overlapping crops of one random texture match better than crops of another."""
    model = create_backbone("tiny-test")
    base = cv2.resize(_image(32, 96, 1), (384, 128), interpolation=cv2.INTER_CUBIC)
    other = cv2.resize(_image(32, 96, 2), (384, 128), interpolation=cv2.INTER_CUBIC)

    def gem(img: np.ndarray) -> np.ndarray:
        d = (np.clip(model.feature_map(np.ascontiguousarray(img)), 1e-6, None) ** 3).mean((1, 2)) ** (1 / 3)
        return d / np.linalg.norm(d)

    query = gem(base[:, :256])
    assert query @ gem(base[:, 64:320]) > query @ gem(other[:, 64:320])


def test_cirtorch_checkpoint_with_numpy_whitening_in_meta(tmp_path):
    """Such files (meta["Lw"] holds numpy arrays) are refused by the tensors-only loader."""
    features = {k: v for k, v in torchvision_vgg16_state().items() if k.startswith("features.")}
    ckpt = cirtorch_checkpoint(features, 512, "vgg16")
    ckpt["meta"]["Lw"] = {"retrieval-SfM-120k": {"ss": {"m": np.zeros((512, 1)), "P": np.eye(512)}}}
    path = tmp_path / "vgg16_lw.pth"
    torch.save(ckpt, path)
    model = create_backbone("vgg16", {"weights_path": path})
    assert model.learned_gem_p == pytest.approx(2.7)
    assert model.input_mean == pytest.approx((127.5, 102.0, 76.5))  # the meta was read
