"""Decoding uploads: formats, limits, corrupt files, modes, EXIF orientation and FOV."""

from __future__ import annotations

import io
import math
import struct
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

from app.exceptions import PayloadTooLargeError, UnsupportedMediaError
from app.vision.imageio import decode_image, encode_jpeg, probe_image
from app.vision.png_strips import ALPHA_BACKGROUND

BIG = 10**9


def _gradient(width: int = 64, height: int = 48) -> np.ndarray:
    y, x = np.mgrid[0:height, 0:width]
    return np.stack(
        [x * 255 // (width - 1), y * 255 // (height - 1), np.full_like(x, 128)], axis=2
    ).astype(np.uint8)


def _save(img: Image.Image, fmt: str, **kwargs) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format=fmt, **kwargs)
    return buf.getvalue()


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    return (
        struct.pack(">I", len(payload))
        + kind
        + payload
        + struct.pack(">I", zlib.crc32(kind + payload) & 0xFFFFFFFF)
    )


def _png_claiming(width: int, height: int) -> bytes:
    """A few-byte PNG whose IHDR claims ``width x height`` 8-bit RGB (the data is bogus)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 16))
        + _png_chunk(b"IEND", b"")
    )


def _exif_jpeg(rgb: np.ndarray, base: dict | None = None, sub: dict | None = None) -> bytes:
    exif = Image.Exif()
    for tag, value in (base or {}).items():
        exif[tag] = value
    if sub:
        ifd = exif.get_ifd(0x8769)
        ifd.update(sub)
    return _save(Image.fromarray(rgb), "JPEG", quality=95, exif=exif.tobytes())


# --- formats and refusals ------------------------------------------------------------------


def test_probe_reads_header_of_each_supported_format():
    rgb = _gradient()
    for fmt in ("JPEG", "PNG", "WEBP"):
        info = probe_image(_save(Image.fromarray(rgb), fmt))
        assert (info.width, info.height, info.format) == (64, 48, fmt)


@pytest.mark.parametrize(
    "data, needle",
    [
        (b"", "empty"),
        (b"this is text, named photo.jpg", "not a readable image"),
        (_save(Image.new("RGB", (8, 8)), "GIF"), "GIF is not supported"),
        (_save(Image.new("RGB", (8, 8)), "BMP"), "BMP is not supported"),
    ],
)
def test_non_images_are_unsupported_media(data, needle):
    with pytest.raises(UnsupportedMediaError, match=needle):
        probe_image(data)
    with pytest.raises(UnsupportedMediaError, match=needle):
        decode_image(data, max_pixels=BIG)


def test_truncated_jpeg_could_not_be_decoded():
    data = _save(Image.fromarray(_gradient(256, 256)), "JPEG")
    with pytest.raises(UnsupportedMediaError, match="could not be decoded"):
        decode_image(data[: len(data) // 2], max_pixels=BIG)
    with pytest.raises(UnsupportedMediaError, match="could not be decoded"):  # reduced: the same
        decode_image(data[: len(data) // 2], max_pixels=BIG, min_size_px=(64, 64))


def test_header_claiming_40000x20000_is_refused_without_decoding():
    data = _png_claiming(40000, 20000)
    assert len(data) < 100
    info = probe_image(data)
    assert (info.width, info.height) == (40000, 20000)
    with pytest.raises(PayloadTooLargeError) as err:
        decode_image(data, max_pixels=8192 * 4096, limit_setting="PANOLOC_MAX_PANORAMA_PIXELS")
    assert "PANOLOC_MAX_PANORAMA_PIXELS" in err.value.message
    assert str(8192 * 4096) in err.value.message
    assert err.value.limit == 8192 * 4096 and err.value.actual == 800_000_000


def test_limit_is_inclusive_and_names_the_query_setting_by_default():
    data = _save(Image.fromarray(_gradient(64, 48)), "PNG")
    assert decode_image(data, max_pixels=64 * 48).rgb.shape == (48, 64, 3)
    with pytest.raises(PayloadTooLargeError, match="PANOLOC_MAX_QUERY_PIXELS"):
        decode_image(data, max_pixels=64 * 48 - 1)


def test_gigapixel_header_is_refused_by_the_hard_ceiling():
    with pytest.raises(PayloadTooLargeError):
        probe_image(_png_claiming(60000, 30000))


# --- modes -----------------------------------------------------------------------------------


def test_rgb_jpeg_round_trip_with_encode_jpeg():
    rgb = _gradient()
    out = decode_image(encode_jpeg(rgb, quality=95), max_pixels=BIG)
    assert out.format == "JPEG" and out.rgb.dtype == np.uint8 and out.rgb.shape == rgb.shape
    assert (out.width, out.height) == (64, 48)
    assert np.abs(out.rgb.astype(int) - rgb).mean() < 3


def test_encode_jpeg_rejects_non_rgb():
    with pytest.raises(ValueError, match="uint8 RGB"):
        encode_jpeg(np.zeros((4, 4), np.uint8))


def test_16bit_png_is_scaled_not_clipped():
    grey16 = (np.arange(64 * 16, dtype=np.uint16).reshape(16, 64) * 64).astype(np.uint16)
    img = Image.fromarray(grey16)  # mode I;16
    assert img.mode.startswith("I;16")
    out = decode_image(_save(img, "PNG"), max_pixels=BIG)
    expected = np.rint(grey16 / 257.0).astype(np.uint8)
    assert out.rgb.shape == (16, 64, 3)
    np.testing.assert_array_equal(out.rgb[:, :, 0], expected)
    np.testing.assert_array_equal(out.rgb[:, :, 1], out.rgb[:, :, 2])
    assert out.rgb.max() > 200  # PIL's convert would clip nearly everything to 255


def test_cmyk_jpeg_becomes_rgb():
    cmyk = Image.new("CMYK", (32, 16), (0, 255, 255, 0))  # pure red in CMYK
    out = decode_image(_save(cmyk, "JPEG", quality=95), max_pixels=BIG)
    assert out.rgb.shape == (16, 32, 3)
    r, g, b = out.rgb[8, 16].astype(int)
    assert r > 200 and g < 60 and b < 60
    # A reduced decode leaves CMYK to PIL (libjpeg-turbo would not undo Adobe's inversion).
    reduced = decode_image(_save(cmyk, "JPEG", quality=95), max_pixels=BIG, min_size_px=(16, 8))
    assert reduced.rgb.shape == (8, 16, 3)
    r, g, b = reduced.rgb[4, 8].astype(int)
    assert r > 200 and g < 60 and b < 60


def test_rgba_png_is_composited_on_the_background():
    rgba = np.zeros((8, 8, 4), np.uint8)
    rgba[:, :4] = (10, 20, 30, 255)  # opaque left half
    rgba[:, 4:] = (200, 0, 0, 0)  # transparent right half
    out = decode_image(_save(Image.fromarray(rgba), "PNG"), max_pixels=BIG)
    assert tuple(out.rgb[0, 0]) == (10, 20, 30)
    assert tuple(out.rgb[0, 7]) == ALPHA_BACKGROUND


@pytest.mark.parametrize("mode", ["L", "LA", "P", "1"])
def test_grey_palette_and_bilevel_become_rgb(mode):
    img = Image.fromarray(_gradient()).convert(mode)
    out = decode_image(_save(img, "PNG"), max_pixels=BIG)
    assert out.rgb.shape == (48, 64, 3) and out.rgb.dtype == np.uint8


# --- EXIF orientation and FOV -----------------------------------------------------------------


def test_exif_orientation_6_rotates_to_upright():
    rgb = np.zeros((40, 80, 3), np.uint8)  # stored landscape, 80 wide
    rgb[:, :20] = (255, 0, 0)  # red on the stored left edge
    out = decode_image(_exif_jpeg(rgb, base={0x0112: 6}), max_pixels=BIG)
    # Orientation 6: rotate 90° clockwise to view -> portrait; the stored left edge is on top.
    assert (out.width, out.height) == (40, 80)
    assert out.rgb[5, 20, 0] > 200 and out.rgb[75, 20, 0] < 60


def test_a_jpeg_is_decoded_at_the_smallest_eighth_that_keeps_the_size_asked_for():
    rng = np.random.default_rng(0)
    big = cv2.resize(rng.integers(0, 256, (64, 128, 3), dtype=np.uint8), (1600, 800),
                     interpolation=cv2.INTER_CUBIC)
    jpeg = _save(Image.fromarray(big), "JPEG", quality=95)
    sizes = {want: decode_image(jpeg, BIG, min_size_px=want).rgb.shape[:2]
             for want in [(3000, 1500), (1536, 768), (1400, 700), (1000, 500), (800, 400),
                          (700, 350), (600, 300), (300, 150), (150, 75), (10, 5)]}
    # libjpeg-turbo scales by m/8 (sides rounded up): 1600 x 800 at 8/8, 7/8, 5/8, 4/8, 3/8, ...
    assert sizes == {(3000, 1500): (800, 1600), (1536, 768): (800, 1600), (1400, 700): (700, 1400),
                     (1000, 500): (500, 1000), (800, 400): (400, 800), (700, 350): (400, 800),
                     (600, 300): (300, 600), (300, 150): (200, 400), (150, 75): (100, 200),
                     (10, 5): (100, 200)}
    # Close to the full decode resized down the same way (DCT scaling is an area filter),
    # whether the scaling is a power of two or not.
    full = decode_image(jpeg, BIG).rgb
    for want in [(400, 200), (600, 300)]:
        reduced = decode_image(jpeg, BIG, min_size_px=want).rgb
        resized = cv2.resize(full, want, interpolation=cv2.INTER_AREA)
        assert np.abs(reduced.astype(int) - resized).mean() < 2.0, want
    # At 8/8 it is the full decode itself, pixel for pixel.
    assert np.array_equal(decode_image(jpeg, BIG, min_size_px=(1600, 800)).rgb, full)
    # Other formats are reduced by whole blocks (here 4 x 4); the pixel limit is judged on the
    # full size.
    assert decode_image(_save(Image.fromarray(big), "PNG"), BIG, min_size_px=(400, 200)).width == 400
    with pytest.raises(PayloadTooLargeError):
        decode_image(jpeg, 1600 * 800 - 1, min_size_px=(400, 200))


@pytest.mark.parametrize("orientation", range(1, 9))
def test_a_reduced_decode_turns_every_exif_orientation_as_the_full_decode(orientation):
    rgb = cv2.resize(np.random.default_rng(orientation).integers(0, 256, (6, 10, 3), dtype=np.uint8),
                     (80, 48), interpolation=cv2.INTER_NEAREST)
    jpeg = _exif_jpeg(rgb, base={0x0112: orientation})
    full = decode_image(jpeg, BIG)  # PIL's decode and exif_transpose
    reduced = decode_image(jpeg, BIG, min_size_px=(full.width, full.height))  # at 8/8
    assert (reduced.width, reduced.height) == (full.width, full.height)
    assert np.array_equal(reduced.rgb, full.rgb)
    assert reduced.rgb.flags.c_contiguous


def test_a_grey_jpeg_decodes_reduced_to_rgb():
    grey = cv2.resize(_gradient(64, 32)[:, :, 0], (640, 320))
    out = decode_image(_save(Image.fromarray(grey), "JPEG", quality=95), BIG, min_size_px=(240, 120))
    assert out.rgb.shape == (120, 240, 3)  # 3/8
    assert np.array_equal(out.rgb[..., 0], out.rgb[..., 2])


def test_a_reduced_decode_turns_by_the_exif_orientation_and_keeps_the_upright_size():
    rgb = np.zeros((800, 400, 3), np.uint8)  # stored portrait; orientation 6 -> 800 x 400 upright
    rgb[:100] = (255, 0, 0)  # red along the stored top edge -> the upright right edge
    jpeg = _exif_jpeg(rgb, base={0x0112: 6})
    out = decode_image(jpeg, BIG, min_size_px=(400, 200))  # upright: 1/2 keeps 400 x 200
    assert (out.width, out.height) == (400, 200)
    assert out.rgb[100, 390, 0] > 200 and out.rgb[100, 10, 0] < 60


def test_exif_fov_from_35mm_equivalent_landscape_and_portrait():
    rgb = np.zeros((40, 60, 3), np.uint8)  # 3:2 landscape
    out = decode_image(_exif_jpeg(rgb, sub={0xA405: 28}), max_pixels=BIG)
    assert out.exif_fov_deg == pytest.approx(math.degrees(2 * math.atan(18 / 28)), abs=0.05)
    # Same photo stored rotated (orientation 6): upright it is portrait, so the 24 mm side.
    out = decode_image(_exif_jpeg(rgb, base={0x0112: 6}, sub={0xA405: 28}), max_pixels=BIG)
    assert out.exif_fov_deg == pytest.approx(math.degrees(2 * math.atan(12 / 28)), abs=0.05)


def test_exif_fov_from_focal_length_and_focal_plane_resolution():
    rgb = np.zeros((30, 40, 3), np.uint8)
    # 40 px over a sensor of 40/8 = 5 mm (8 px/mm, unit 4 = mm), focal length 2.5 mm: 90°.
    sub = {0x920A: 2.5, 0xA20E: 8.0, 0xA20F: 8.0, 0xA210: 4}
    out = decode_image(_exif_jpeg(rgb, sub=sub), max_pixels=BIG)
    assert out.exif_fov_deg == pytest.approx(90.0, abs=0.01)
    # Inch units: 40 px at 203.2 px/inch = 5 mm.
    sub = {0x920A: 2.5, 0xA20E: 203.2, 0xA20F: 203.2, 0xA210: 2}
    out = decode_image(_exif_jpeg(rgb, sub=sub), max_pixels=BIG)
    assert out.exif_fov_deg == pytest.approx(90.0, abs=0.01)


def test_no_or_incomplete_exif_gives_no_fov():
    rgb = np.zeros((30, 40, 3), np.uint8)
    assert decode_image(encode_jpeg(rgb), max_pixels=BIG).exif_fov_deg is None
    # A focal length alone says nothing about the angle.
    out = decode_image(_exif_jpeg(rgb, sub={0x920A: 4.2}), max_pixels=BIG)
    assert out.exif_fov_deg is None


# --- bounded memory: PNG in strips, reduced decodes, the estimate ---------------------------


def _png_filtered(rows: np.ndarray, width: int, color_type: int, bit_depth: int = 8,
                  trns: bytes | None = None, palette: bytes | None = None) -> bytes:
    """A PNG whose rows (``H x row_bytes`` uint8, raw samples) are filtered with the five
    filter types in turn (0 None, 1 Sub, 2 Up, 3 Average, 4 Paeth), as encoders mix them."""
    height, row_bytes = rows.shape
    channels = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}[color_type]
    bpp = max(1, channels * bit_depth // 8)
    out = bytearray()
    prior = np.zeros(row_bytes, np.int32)
    for y in range(height):
        cur = rows[y].astype(np.int32)
        left = np.concatenate([np.zeros(bpp, np.int32), cur[:-bpp]])
        up_left = np.concatenate([np.zeros(bpp, np.int32), prior[:-bpp]])
        kind = y % 5
        if kind == 0:
            filtered = cur
        elif kind == 1:
            filtered = cur - left
        elif kind == 2:
            filtered = cur - prior
        elif kind == 3:
            filtered = cur - (left + prior) // 2
        else:
            p = left + prior - up_left
            pa, pb, pc = np.abs(p - left), np.abs(p - prior), np.abs(p - up_left)
            pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, prior, up_left))
            filtered = cur - pred
        out += bytes([kind]) + (filtered % 256).astype(np.uint8).tobytes()
        prior = cur
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, color_type, 0, 0, 0)
    chunks = _png_chunk(b"IHDR", ihdr)
    if palette is not None:
        chunks += _png_chunk(b"PLTE", palette)
    if trns is not None:
        chunks += _png_chunk(b"tRNS", trns)
    return (b"\x89PNG\r\n\x1a\n" + chunks + _png_chunk(b"IDAT", zlib.compress(bytes(out)))
            + _png_chunk(b"IEND", b""))


def _pil_reference(data: bytes) -> np.ndarray:
    """What PIL makes of the whole image (16-bit scaled by 1/257, alpha composited on the
    background): the decode the strips must reproduce."""
    img = Image.open(io.BytesIO(data))
    img.load()
    if img.mode.startswith("I;16"):
        grey = np.rint(np.asarray(img).astype(np.float64) / 257.0).astype(np.uint8)
        return np.repeat(grey[:, :, None], 3, axis=2)
    rgba = np.asarray(img.convert("RGBA")).astype(np.int32)
    a = rgba[:, :, 3:]
    return ((rgba[:, :, :3] * a + 255 * (255 - a) + 127) // 255).astype(np.uint8)


@pytest.mark.parametrize("color_type, bit_depth", [
    (0, 1), (0, 2), (0, 4), (0, 8), (0, 16), (2, 8), (3, 4), (3, 8), (4, 8), (4, 16), (6, 8),
])
def test_a_png_decoded_in_strips_equals_the_whole_image_decode(monkeypatch, color_type, bit_depth):
    import app.vision.imageio as imageio
    import app.vision.png_strips as png_strips

    monkeypatch.setattr(png_strips, "STRIP_PIXELS", 37 * 3)  # 1 row a strip... several filters each
    rng = np.random.default_rng(color_type * 100 + bit_depth)
    width, height = 37, 23
    channels = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}[color_type]
    row_bytes = (width * channels * bit_depth + 7) // 8
    rows = rng.integers(0, 256, (height, row_bytes), dtype=np.uint8)
    if bit_depth < 8:  # the padding bits past the last pixel are zero
        rows[:, -1] &= (0xFF << ((8 - width * channels * bit_depth % 8) % 8)) & 0xFF
    palette = bytes(rng.integers(0, 256, 3 * 256, dtype=np.uint8)) if color_type == 3 else None
    trns = bytes(rng.integers(0, 256, 16, dtype=np.uint8)) if color_type == 3 else None
    data = _png_filtered(rows, width, color_type, bit_depth, trns=trns, palette=palette)
    assert imageio.probe_image(data).png_strips
    out = decode_image(data, BIG).rgb
    reference = _pil_reference(data)
    assert out.shape == reference.shape == (height, width, 3)
    # The composite's rounding; PIL truncates 16-bit alpha to its high byte, we round it.
    assert np.abs(out.astype(int) - reference).max() <= (2 if bit_depth == 16 else 1)


def test_a_reduced_png_is_the_area_average_of_the_full_one_whatever_the_strips(monkeypatch):
    import app.vision.png_strips as png_strips

    rgba = np.random.default_rng(3).integers(0, 256, (96, 160, 4), dtype=np.uint8)
    data = _save(Image.fromarray(rgba, "RGBA"), "PNG")
    full = decode_image(data, BIG).rgb
    expected = cv2.resize(full, (40, 24), interpolation=cv2.INTER_AREA)  # 4 x 4 blocks
    for strip_px in (160 * 4, 160 * 12, 1 << 18):
        monkeypatch.setattr(png_strips, "STRIP_PIXELS", strip_px)
        reduced = decode_image(data, BIG, min_size_px=(40, 24)).rgb
        np.testing.assert_array_equal(reduced, expected)


def test_png_exif_orientation_is_read_from_its_chunk_and_applied():
    rgb = np.zeros((20, 40, 3), np.uint8)
    rgb[:, :20] = 255  # left half white
    exif = Image.Exif()
    exif[0x0112] = 6
    data = _save(Image.fromarray(rgb), "PNG", exif=exif.tobytes())
    info = probe_image(data)
    assert info.orientation == 6 and info.upright_size == (20, 40)
    out = decode_image(data, BIG).rgb
    assert out.shape == (40, 20, 3)
    assert out[0, 0].tolist() == [255, 255, 255] and out[-1, 0].tolist() == [0, 0, 0]


def test_truncated_png_could_not_be_decoded():
    data = _save(Image.fromarray(np.random.default_rng(1).integers(0, 256, (64, 64, 3),
                                                                    dtype=np.uint8)), "PNG")
    with pytest.raises(UnsupportedMediaError, match="could not be decoded"):
        decode_image(data[: len(data) // 2], max_pixels=BIG)


def test_the_decode_estimate_follows_the_path_and_the_reduction():
    rgb = np.zeros((10, 10, 3), np.uint8)
    big_grey16 = probe_image(_png_claiming(6000, 6000)).__class__(
        width=6000, height=6000, format="PNG", mode="I;16", png_strips=True)
    # Reduced to 750 x 750 in strips: a few MB, not the 0.9 GB a full 16-bit decode took.
    assert big_grey16.decoded_size((725, 725)) == (750, 750)
    assert big_grey16.decode_bytes((725, 725)) < 20 << 20
    jpeg = probe_image(encode_jpeg(rgb)).__class__(width=6000, height=6000, format="JPEG", mode="RGB")
    assert jpeg.decoded_size((725, 725)) == (750, 750)
    assert jpeg.decode_bytes((725, 725)) < 5 << 20
    webp = jpeg.__class__(width=6000, height=6000, format="WEBP", mode="RGBA")
    assert webp.decode_bytes((725, 725)) >= 6000 * 6000 * 4  # one full-size buffer, honestly


_PEAK_CHILD = """
import sys
from app.vision.imageio import decode_image
data = open(sys.argv[1], "rb").read()
def kib(field):
    for line in open("/proc/self/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1])
open("/proc/self/clear_refs", "w").write("5")  # VmHWM := VmRSS
before = kib("VmRSS")
out = decode_image(data, 10**9, min_size_px=(int(sys.argv[2]), int(sys.argv[3]))).rgb
print(out.shape[1], out.shape[0], (kib("VmHWM") - before) // 1024)
"""


@pytest.mark.parametrize("kind", ["grey16", "rgba"])
def test_decoding_a_large_png_for_a_small_size_stays_small_in_a_child_process(tmp_path, kind):
    """Measured, not assumed: PIL's buffers are C memory, so the peak RSS of a child process.
    Before the strip decoder a 4000 x 4000 16-bit PNG cost +400 MB (float64 copies) and an
    RGBA one +400 MB (RGBA, composite and RGB copies) for any size asked for."""
    import subprocess
    import sys

    from tests.support import REPO_ROOT

    y, x = np.mgrid[0:4000, 0:4000]
    if kind == "grey16":
        img = Image.fromarray(((x * 7 + y * 3) % 65536).astype(np.uint16))
    else:
        img = Image.fromarray(np.dstack([x % 256, y % 256, (x + y) % 256, (x // 10) % 256])
                              .astype(np.uint8), "RGBA")
    path = tmp_path / "big.png"
    img.save(path)
    result = subprocess.run([sys.executable, "-c", _PEAK_CHILD, str(path), "500", "500"],
                            capture_output=True, text=True, timeout=120, cwd=REPO_ROOT,
                            env={"PYTHONPATH": str(REPO_ROOT), "PATH": "/usr/bin:/bin"})
    assert result.returncode == 0, result.stderr
    width, height, peak_mb = (int(v) for v in result.stdout.split())
    assert peak_mb < 40, f"+{peak_mb} MB to decode a 4000 x 4000 {kind} PNG for 500 x 500"
    assert (width, height) == (500, 500)


def test_the_webp_estimate_knows_lossy_opaque_from_alpha_and_lossless():
    rgb = _gradient(64, 48)
    lossy = probe_image(_save(Image.fromarray(rgb), "WEBP", quality=50))
    alpha = probe_image(_save(Image.fromarray(np.dstack([rgb, rgb[:, :, :1]]), "RGBA"), "WEBP"))
    lossless = probe_image(_save(Image.fromarray(rgb), "WEBP", lossless=True))
    assert (lossy.webp_lossy_opaque, alpha.webp_lossy_opaque, lossless.webp_lossy_opaque) == (
        True, False, False)
    big = {name: info.__class__(**{**info.__dict__, "width": 6000, "height": 6000}).decode_bytes(
        (750, 750)) for name, info in (("lossy", lossy), ("alpha", alpha))}
    assert big["lossy"] < 150 << 20 < big["alpha"]  # PANOLOC_MAX_QUERY_DECODE_MB's default


def test_a_16_bit_rgba_png_decoded_by_pil_is_composited_on_the_background():
    """16-bit RGBA is not strip-decodable: PIL decodes it, and its alpha is composited on
    `ALPHA_BACKGROUND` (a transparent pixel comes out white, an opaque one its colour)."""
    rows = np.zeros((4, 8 * 8), np.uint8)  # 8 px x 4 rows, 8 bytes a pixel (RGBA, 16 bit)
    px = rows.reshape(4, 8, 4, 2)
    px[:, :, 0, :] = 200  # R = 0xC8C8 -> 200
    px[:, :4, 3, :] = 255  # the left half opaque, the right half transparent
    data = _png_filtered(rows, 8, color_type=6, bit_depth=16)
    rgb = decode_image(data, BIG).rgb
    assert rgb.shape == (4, 8, 3)
    assert (rgb[:, :4] == (200, 0, 0)).all()
    assert (rgb[:, 4:] == ALPHA_BACKGROUND).all()
