"""PNGs decoded in strips of rows, and the strip machinery the other reduced decodes share
(`app.vision.imageio` is the entry point): a PNG's chunks walked without inflating a pixel
(`read_png_header`), its rows inflated and unfiltered a strip at a time, each strip turned
into 8-bit RGB, composited on `ALPHA_BACKGROUND` and shrunk (`Reducer`) before the next is
read, so no 16-bit or full-size RGBA copy is ever made."""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass

import cv2
import numpy as np
from PIL import Image

#: Background that transparent pixels are composited on (RGB).
ALPHA_BACKGROUND = (255, 255, 255)

#: Pixels (of the stored image) converted at once by the strip decoders: bounds their
#: transient buffers (raw rows, 8-bit RGB, the composite's wider integers) to a few MB.
STRIP_PIXELS = 1 << 18
#: Bytes per pixel of a strip's transient buffers, at most (the estimate of `decode_bytes`).
STRIP_BYTES_PER_PX = 48
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: PNG colour type -> channels (0 grey, 2 RGB, 3 palette, 4 grey + alpha, 6 RGBA).
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
#: Bytes per pixel of a PNG's filter (1, 2, 3, 4) -> the 8-bit colour type with the same
#: filter unit, which PIL decodes losslessly: the strips are unfiltered as that type.
_PNG_PROXY_TYPE = {1: 0, 2: 4, 3: 2, 4: 6}


@dataclass(frozen=True)
class PngHeader:
    """What the strip decoder needs of a PNG: IHDR, the palette and transparency chunks,
    the eXIf payload and the IDAT payloads (views into the upload, not copies)."""

    width: int
    height: int
    bit_depth: int
    color_type: int
    interlaced: bool
    palette: bytes | None
    transparency: bytes | None
    exif: bytes | None
    idat: tuple[memoryview, ...]

    @property
    def filter_bytes_per_px(self) -> int:
        return max(1, _PNG_CHANNELS[self.color_type] * self.bit_depth // 8)

    @property
    def row_bytes(self) -> int:
        return (self.width * _PNG_CHANNELS[self.color_type] * self.bit_depth + 7) // 8

    @property
    def strip_decodable(self) -> bool:
        """Non-interlaced, and its filter unit is that of an 8-bit type (all but 16-bit RGB
        and RGBA, 6 and 8 bytes a pixel)."""
        return not self.interlaced and self.filter_bytes_per_px in _PNG_PROXY_TYPE


def read_png_header(data: bytes) -> PngHeader | None:
    """Walk a PNG's chunks (no pixel is inflated); None where it is not a well-formed PNG of
    a known colour type and depth (PIL then decodes it, or says why not)."""
    view = memoryview(data)
    if bytes(view[:8]) != _PNG_SIGNATURE:
        return None
    pos, ihdr, palette, transparency, exif, idat = 8, None, None, None, None, []
    while pos + 8 <= len(data):
        length, kind = struct.unpack(">I4s", view[pos:pos + 8])
        payload = view[pos + 8:pos + 8 + length]
        if len(payload) < length:
            break  # truncated: the IDATs so far are what there is
        if kind == b"IHDR" and length >= 13:
            ihdr = struct.unpack(">IIBBBBB", payload[:13])
        elif kind == b"PLTE":
            palette = bytes(payload)
        elif kind == b"tRNS":
            transparency = bytes(payload)
        elif kind == b"eXIf":
            exif = bytes(payload)
        elif kind == b"IDAT":
            idat.append(payload)
        elif kind == b"IEND":
            break
        pos += 12 + length
    if ihdr is None:
        return None
    width, height, depth, color_type, _compression, _filter, interlace = ihdr
    if color_type not in _PNG_CHANNELS or depth not in (1, 2, 4, 8, 16) or width < 1 or height < 1:
        return None
    if (color_type in (2, 4, 6) and depth < 8) or (color_type == 3 and depth == 16):
        return None
    return PngHeader(width, height, depth, color_type, bool(interlace), palette, transparency,
                     exif, tuple(idat))


class Reducer:
    """Averages ``factor x factor`` blocks of RGB strips (rows a multiple of ``factor``,
    but the last) into one ``ceil(H / factor) x ceil(W / factor)`` image, strip by strip:
    INTER_AREA on whole blocks, so the result does not depend on where the strips end."""

    def __init__(self, width: int, height: int, factor: int):
        self.factor = factor
        self.out_w = -(-width // factor)
        self.out = np.empty((-(-height // factor), self.out_w, 3), np.uint8)  # HxWx3
        self.row = 0

    def add(self, rgb: np.ndarray) -> None:
        rows = -(-rgb.shape[0] // self.factor)
        if self.factor == 1:
            self.out[self.row:self.row + rows] = rgb
        else:
            self.out[self.row:self.row + rows] = cv2.resize(
                rgb, (self.out_w, rows), interpolation=cv2.INTER_AREA)
        self.row += rows


def strip_rows(width: int, factor: int) -> int:
    return max(factor, STRIP_PIXELS // max(1, width) // factor * factor)


def composite_on_background(rgb: np.ndarray, alpha: np.ndarray | None) -> np.ndarray:
    """``rgb`` (HxWx3 uint8) over `ALPHA_BACKGROUND` by ``alpha`` (HxW uint8, or None)."""
    if alpha is None or alpha.min(initial=255) == 255:
        return rgb
    # At most 255 * 255 + 127 < 2 ** 16: uint16 holds it.
    a = alpha.astype(np.uint16)[:, :, None]
    background = np.array(ALPHA_BACKGROUND, np.uint16)
    out = (rgb.astype(np.uint16) * a + background * (255 - a) + 127) // 255
    return out.astype(np.uint8)


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    return (struct.pack(">I", len(payload)) + kind + payload
            + struct.pack(">I", zlib.crc32(payload, zlib.crc32(kind)) & 0xFFFFFFFF))


class _PngRows:
    """The PNG's filtered rows (filter byte + row bytes), inflated a strip at a time: a
    small file that inflates to gigabytes never does all at once."""

    def __init__(self, png: PngHeader):
        self.stride = 1 + png.row_bytes
        self._chunks = iter(png.idat)
        self._inflate = zlib.decompressobj()
        self._pending = b""
        self._buffer = bytearray()

    def take(self, rows: int) -> bytes:
        need = rows * self.stride
        while len(self._buffer) < need:
            if not self._pending:
                if self._inflate.eof:
                    break
                self._pending = next(self._chunks, None)
                if self._pending is None:
                    break
            try:
                self._buffer += self._inflate.decompress(self._pending, need - len(self._buffer))
            except zlib.error as exc:
                raise ValueError(f"corrupt image data ({exc})") from exc
            self._pending = self._inflate.unconsumed_tail
        if len(self._buffer) < need:
            raise ValueError("image file is truncated")
        out = bytes(self._buffer[:need])
        del self._buffer[:need]
        return out


def _png_pixels(png: PngHeader, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Unfiltered PNG rows (``rows x row_bytes`` uint8) -> 8-bit RGB and alpha (None: opaque),
    16-bit samples rounded to 8 bits (``v / 257``), 1-4 bit grey scaled to 0..255."""
    rows, width, depth = raw.shape[0], png.width, png.bit_depth
    ct, trns = png.color_type, png.transparency

    def samples(channels: int) -> np.ndarray:  # rows x width x channels, as integers
        if depth == 16:
            pairs = raw.reshape(rows, width, channels, 2).astype(np.uint16)
            return (pairs[..., 0] << 8) | pairs[..., 1]
        if depth == 8:
            return raw.reshape(rows, width, channels)
        bits = np.unpackbits(raw, axis=1)[:, :width * depth].reshape(rows, width, depth)
        weights = (1 << np.arange(depth - 1, -1, -1)).astype(np.uint8)
        return (bits * weights).sum(axis=2, dtype=np.uint8)[:, :, None]

    def to8(values: np.ndarray) -> np.ndarray:
        if depth == 16:
            return ((values.astype(np.uint32) + 128) // 257).astype(np.uint8)
        if depth < 8:
            return (values * (255 // ((1 << depth) - 1))).astype(np.uint8)
        return values.astype(np.uint8)

    if ct == 3:
        index = samples(1)[:, :, 0]
        table = np.zeros((256, 3), np.uint8)
        if png.palette:
            entries = np.frombuffer(png.palette[:768], np.uint8)
            entries = entries[:len(entries) // 3 * 3].reshape(-1, 3)
            table[:len(entries)] = entries
        rgb = table[index]
        if not trns:
            return rgb, None
        alpha_table = np.full(256, 255, np.uint8)
        alpha_table[:min(256, len(trns))] = np.frombuffer(trns[:256], np.uint8)
        return rgb, alpha_table[index]
    channels = _PNG_CHANNELS[ct]
    values = samples(channels)
    colour = values[:, :, :3] if ct in (2, 6) else values[:, :, :1]
    alpha = None
    if ct in (4, 6):
        alpha = to8(values[:, :, -1])
    elif trns and len(trns) >= 2 * colour.shape[2]:
        key = np.array(struct.unpack(f">{colour.shape[2]}H", trns[:2 * colour.shape[2]]))
        alpha = np.where((colour == key).all(axis=2), 0, 255).astype(np.uint8)
    rgb = to8(colour)
    if rgb.shape[2] == 1:
        rgb = np.repeat(rgb, 3, axis=2)
    return np.ascontiguousarray(rgb), alpha


def decode_png_strips(png: PngHeader, factor: int) -> np.ndarray:
    """A non-interlaced PNG, a strip of rows at a time: its filtered rows are inflated
    (`_PngRows`) and wrapped, behind the previous strip's last row (unfiltered, filter
    type 0), into a small PNG of the 8-bit colour type with the same filter unit
    (`_PNG_PROXY_TYPE`), which PIL unfilters; its bytes are the original rows, turned into
    8-bit RGB (`_png_pixels`), composited and reduced (`Reducer`) before the next strip."""
    proxy_type = _PNG_PROXY_TYPE[png.filter_bytes_per_px]
    proxy_width = png.row_bytes // _PNG_CHANNELS[proxy_type]
    rows_in = _PngRows(png)
    reducer = Reducer(png.width, png.height, factor)
    step = strip_rows(png.width, factor)
    previous: bytes | None = None
    for top_row in range(0, png.height, step):
        rows = min(step, png.height - top_row)
        filtered = rows_in.take(rows)
        prefix = b"" if previous is None else b"\x00" + previous
        ihdr = struct.pack(">IIBBBBB", proxy_width, rows + (previous is not None), 8,
                           proxy_type, 0, 0, 0)
        strip_png = (_PNG_SIGNATURE + _png_chunk(b"IHDR", ihdr)
                     + _png_chunk(b"IDAT", zlib.compress(prefix + filtered, 0))
                     + _png_chunk(b"IEND", b""))
        with Image.open(io.BytesIO(strip_png)) as strip:
            raw = np.asarray(strip).reshape(strip.height, png.row_bytes)
        if previous is not None:
            raw = raw[1:]
        previous = raw[-1].tobytes()
        rgb, alpha = _png_pixels(png, raw)
        reducer.add(composite_on_background(rgb, alpha))
    return reducer.out
