"""The descriptor file's quantisers: round trips within what the ranking can tell apart."""

from __future__ import annotations

import numpy as np
import pytest

from app.storage.quantize import dequantize_band, dequantize_windows, quantize_band, quantize_windows


def cell_cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = a.reshape(a.shape[0], -1), b.reshape(b.shape[0], -1)
    return (a * b).sum(0) / np.linalg.norm(a, axis=0) / np.linalg.norm(b, axis=0)


def test_windows_round_trip_keeps_inner_products():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(144, 320)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    codes, scale = quantize_windows(x)
    assert codes.dtype == np.int8 and scale.dtype == np.float32 and scale.shape == (144,)
    y = dequantize_windows(codes, scale)
    assert y.dtype == np.float32
    assert np.abs(y - x).max() <= scale.max() / 2 + 1e-7  # half a step at most
    q = x[:10] + 0.3 * rng.normal(size=(10, 320)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    moved = y @ q.T - x @ q.T  # what the window scores move by
    assert np.sqrt(np.mean(moved**2)) < 6e-4 and np.abs(moved).max() < 3e-3
    assert (np.sum(x * y, axis=1) / np.linalg.norm(y, axis=1)).min() > 0.9999
    np.testing.assert_array_equal(y.astype(np.float16).astype(np.float32), y)  # float16 exact


def test_windows_quantizer_is_idempotent_on_decoded_windows():
    """quantize(dequantize(codes, scale)) == (codes, scale): what the window store relies on
    to hold a descriptor file's windows as int8 exactly."""
    rng = np.random.default_rng(3)
    x = rng.normal(size=(20000, 320)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    x[:100] *= rng.uniform(1e-3, 1e3, size=(100, 1)).astype(np.float32)  # other magnitudes
    x[100] = 0.0

    def max_rule(v):  # max |v| / 127 rounded up to 4 significant bits
        mantissa, exponent = np.frexp(np.abs(v).max(axis=1) / 127)
        return np.ldexp(np.ceil(mantissa * 16) / 16, exponent).astype(np.float32)

    codes, scale = quantize_windows(x)
    np.testing.assert_array_equal(scale, max_rule(x))  # windows not decoded ones: that rule
    y = dequantize_windows(codes, scale)
    # The case the second try is for: the largest value rounded down to its code, times the
    # scale, is no more than 127 x the scale one 4-bit step below, which the rule then picks.
    assert (max_rule(y) < scale).sum() > 100
    again_codes, again_scale = quantize_windows(y)
    np.testing.assert_array_equal(again_scale, scale)
    np.testing.assert_array_equal(again_codes, codes)


def test_band_round_trip_keeps_cell_cosines():
    rng = np.random.default_rng(1)
    band = rng.normal(size=(320, 16, 48)).astype(np.float32) * rng.uniform(0.5, 5, (1, 16, 48))
    packed, scale = quantize_band(band)
    assert packed.dtype == np.uint8 and packed.shape == (160, 16, 48)  # two codes a byte
    assert scale.shape == (16, 48) and scale.dtype == np.float32
    back = dequantize_band(packed, scale, 320)
    assert back.shape == band.shape and back.dtype == np.float32
    cos = cell_cosines(band, back)
    assert cos.mean() > 0.99 and cos.min() > 0.98


def test_band_with_an_odd_channel_count_and_a_zero_cell():
    rng = np.random.default_rng(2)
    band = rng.normal(size=(5, 2, 3)).astype(np.float32)
    band[:, 1, 2] = 0.0
    packed, scale = quantize_band(band)
    assert packed.shape == (3, 2, 3) and scale[1, 2] == 0.0
    back = dequantize_band(packed, scale, 5)
    assert back.shape == (5, 2, 3)
    np.testing.assert_array_equal(back[:, 1, 2], 0.0)
    assert cell_cosines(band[:, 0], back[:, 0]).min() > 0.95


def test_values_beyond_the_clip_are_clamped_to_the_last_level():
    band = np.full((64, 1, 1), 3.0, np.float32)
    band[1::2] = -3.0
    band[0] = 100.0  # 8 x the cell's RMS: beyond the clip
    packed, scale = quantize_band(band)
    back = dequantize_band(packed, scale, 64)[:, 0, 0]
    assert back[0] == pytest.approx(7 * scale[0, 0]) and back[0] < 100.0 / 2
    assert back[1] == -back[2] and back[2] > 0


def test_bad_input_names_the_problem():
    with pytest.raises(ValueError, match="non-finite"):
        quantize_band(np.full((2, 1, 1), np.nan, np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        quantize_windows(np.array([[np.inf, 0.0]], np.float32))
    with pytest.raises(ValueError, match="K x Hb x W'"):
        quantize_band(np.zeros((2, 3), np.float32))
    packed, scale = quantize_band(np.ones((4, 1, 2), np.float32))
    with pytest.raises(ValueError, match="does not fit"):
        dequantize_band(packed, scale, 6)
