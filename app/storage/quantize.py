"""The quantisers of the descriptor file (format 2, `app.storage.descriptors`): arrays in,
codes and scales out, and back. Pure numpy.

- Window descriptors: int8 per window (row), symmetric, scale ``max |x| / 127`` rounded UP to
  4 significant bits (at most 1/8 coarser). An L2-normalised 320-dimensional window keeps a
  cosine above 0.9999 with its original; its inner products with a unit query (the index, the
  window scores) move by about 4e-4 RMS. The rounded scale makes every decoded value (a 7-bit
  code times a 4-bit mantissa) exact in float16, so the float16 index (SQfp16) holds exactly
  what the file holds. Quantising decoded windows again gives their codes and scales back (see
  `quantize_windows`), so the compact index's window store holds them as int8 exactly
  (`app.index.faiss.window_segments`). (With a float32 scale the index's float16 rounding
  of ``code * scale`` errs alike for codes that share a mantissa, so the errors add up in an
  inner product: its scores strayed 2.4e-4 from the file's, above the 2e-4 tests/index allow.)
- Feature band: 4 bits per value, ONE scale per cell (the ``K`` channels of a band cell share
  it), symmetric levels ``-7..7`` with the scale set by the cell's RMS: values beyond
  ``BAND_CLIP_RMS`` RMS are clipped (for 15 levels that costs less than the wider steps a
  max-based scale takes; measured on the cross-capture panoramas, mean cell cosine 0.9931 vs
  0.9910). The spatial re-scoring compares cells by cosine, which a per-cell scale leaves as it
  is; the quantisation error is what remains, and it left R@1/5/10 unchanged on the
  cross-capture benchmarks (docs/index-scale.md, "Disk per panorama").

Two codes per byte: the low nibble holds channel ``2i``, the high nibble channel ``2i + 1``,
each as ``code + 8`` (1..15; 0 is never written).
"""

from __future__ import annotations

import numpy as np

#: Largest code of the 4-bit band (levels -7..7).
BAND_LEVELS = 7
#: The band's cell scale is this many times the cell's RMS over its channels, over BAND_LEVELS.
BAND_CLIP_RMS = 2.5
#: Largest code of the int8 windows (levels -127..127).
WINDOW_LEVELS = 127


def _check_finite(x: np.ndarray, what: str) -> None:
    if not np.isfinite(x).all():
        raise ValueError(f"{what} holds {int((~np.isfinite(x)).sum())} non-finite values; "
                         "cannot quantise it")


def quantize_windows(descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``N x D`` float -> (``N x D`` int8 codes, ``N`` float32 scales): ``x ~ code * scale``;
    idempotent: ``quantize_windows(dequantize_windows(codes, scale)) == (codes, scale)``."""
    x = np.asarray(descriptors, dtype=np.float32)
    if x.ndim != 2:
        raise ValueError(f"expected N x D window descriptors, got shape {x.shape}")
    _check_finite(x, "the window descriptors")
    mantissa, exponent = np.frexp(np.abs(x).max(axis=1, initial=0.0) / WINDOW_LEVELS)
    steps = np.ceil(mantissa * 16)  # the scale's 4-bit mantissa, in sixteenths (0: a zero row)
    top = steps == 16  # 16/16 is 8/16 of the next power of two: its step up is 9/16 of that
    steps[top], exponent[top] = 8, exponent[top] + 1
    scale = np.ldexp(steps / 16, exponent).astype(np.float32)
    codes = _window_codes(x, scale)
    # Idempotent: windows that are codes times a scale already (decoded from a file) get that
    # scale and those codes back. Rounding a row's largest value DOWN to its code can leave
    # ``code * scale`` at or below 127 times the 4-bit scale one step below, which the rule
    # above then picks (1.1% of unit windows), and whose codes do not give the values back.
    # Such a row (never a row that decodes exactly at ``scale``) takes the scale one step up.
    again = np.flatnonzero(~_decodes_to(codes, scale, x))
    if len(again):
        up = np.ldexp((steps[again] + 1) / 16, exponent[again]).astype(np.float32)
        up_codes = _window_codes(x[again], up)
        exact = _decodes_to(up_codes, up, x[again])
        codes[again[exact]], scale[again[exact]] = up_codes[exact], up[exact]
    return codes, scale


def _window_codes(x: np.ndarray, scale: np.ndarray) -> np.ndarray:
    safe = np.where(scale > 0, scale, 1.0)[:, None]
    return np.clip(np.rint(x / safe), -WINDOW_LEVELS, WINDOW_LEVELS).astype(np.int8)


def _decodes_to(codes: np.ndarray, scale: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Per row: do ``codes * scale`` give ``x`` back exactly?"""
    return (dequantize_windows(codes, scale) == x).all(axis=1)


def dequantize_windows(codes: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Inverse of `quantize_windows`: ``N x D`` float32."""
    return codes.astype(np.float32) * np.asarray(scale, dtype=np.float32)[:, None]


def quantize_band(band: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``K x Hb x W'`` float band -> (``ceil(K / 2) x Hb x W'`` uint8, two 4-bit codes a byte;
    ``Hb x W'`` float32 cell scales): ``band[k, r, c] ~ (code - 8) * scale[r, c]``. Channel-major
    like the band, so decoding needs no transpose."""
    band = np.asarray(band, dtype=np.float32)
    if band.ndim != 3 or min(band.shape) < 1:
        raise ValueError(f"expected a K x Hb x W' band, got shape {band.shape}")
    _check_finite(band, "the band")
    rms = np.sqrt(np.mean(np.square(band, dtype=np.float64), axis=0))  # Hb x W'
    scale = (BAND_CLIP_RMS * rms / BAND_LEVELS).astype(np.float32)
    safe = np.where(scale > 0, scale, 1.0)
    codes = (np.clip(np.rint(band / safe), -BAND_LEVELS, BAND_LEVELS) + 8).astype(np.uint8)
    if len(codes) % 2:  # an odd K: a zero code (value 0) completes the last byte
        codes = np.concatenate([codes, np.full((1, *codes.shape[1:]), 8, np.uint8)])
    return np.ascontiguousarray(codes[0::2] | (codes[1::2] << 4)), scale


def dequantize_band(packed: np.ndarray, scale: np.ndarray, n_channels: int) -> np.ndarray:
    """Inverse of `quantize_band`: ``n_channels x Hb x W'`` float32."""
    packed = np.asarray(packed, dtype=np.uint8)
    if packed.ndim != 3 or packed.shape[1:] != np.shape(scale) or len(packed) != (n_channels + 1) // 2:
        raise ValueError(f"packed band {packed.shape} does not fit scales {np.shape(scale)} "
                         f"and {n_channels} channels")
    band = np.empty((2 * len(packed), *packed.shape[1:]), dtype=np.float32)
    band[0::2] = packed & 0x0F
    band[1::2] = packed >> 4
    band -= 8
    band *= np.asarray(scale, np.float32)
    return band[:n_channels] if n_channels < len(band) else band
