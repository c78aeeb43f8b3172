"""Files in the data directory: content-addressed original images and per-panorama descriptors.

- Images: ``<data_dir>/images/<sha256[:2]>/<sha256>.<ext>`` (the same bytes are stored once).
- Descriptors: ``<data_dir>/descriptors/<panorama_id>.npz``, the source of truth from which the
  FAISS index is derived; each file records the model fingerprint that made it.

Every write goes to ``<data_dir>/tmp`` first and is moved into place with ``os.replace``, so a
reader never sees a half-written file, and an ``OSError`` (disk full, read-only directory)
becomes a `StorageError` that says what failed, leaving nothing behind.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import tempfile
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from app.core.config import Settings
from app.exceptions import StorageError
from app.vision.windows import WindowSet

if TYPE_CHECKING:  # importing it at run time would pull in torch (via the backbones)
    from app.vision.panorama import PanoramaFeatures

logger = logging.getLogger(__name__)

_CHUNK_BYTES = 1 << 20
#: Bumped when the descriptor file layout changes; older files are then re-extracted.
DESCRIPTOR_FORMAT_VERSION = 1


@contextlib.contextmanager
def _atomic_file(final_path: Path, tmp_dir: Path, what: str) -> Iterator[IO[bytes]]:
    """Yield a temporary file in ``tmp_dir``; on success fsync it and rename onto
    ``final_path``. Any ``OSError`` becomes a `StorageError`; the temporary file is removed."""
    tmp_path: Path | None = None
    try:
        tmp_dir.mkdir(parents=True, exist_ok=True)
        final_path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(dir=tmp_dir, prefix=".", suffix=".part")
        tmp_path = Path(tmp_name)
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp_path, final_path)
        tmp_path = None
    except OSError as exc:
        raise StorageError(
            f"could not write {what} to {final_path}: {exc.strerror or exc} "
            f"(check free disk space and that PANOLOC_DATA_DIR={tmp_dir.parent} is writable)"
        ) from exc
    finally:
        if tmp_path is not None:
            with contextlib.suppress(OSError):
                tmp_path.unlink()


class ImageStore:
    """Original uploads, content addressed by SHA-256."""

    def __init__(self, settings: Settings):
        self.data_dir = Path(settings.data_dir)
        self.images_dir = Path(settings.images_dir)
        self.tmp_dir = Path(settings.uploads_tmp_dir)

    @staticmethod
    def relative_path(sha256: str, ext: str) -> str:
        ext = ext.lower().lstrip(".")
        return f"images/{sha256[:2]}/{sha256}.{ext}"

    def save_stream(self, source: IO[bytes] | bytes | str | os.PathLike, ext: str) -> tuple[str, str]:
        """Store a file object, bytes or a file path; returns ``(sha256, relative_path)``.

        The bytes are hashed while they are copied; if the same content is already stored the
        copy is dropped and the existing file is kept.
        """
        if isinstance(source, (str, os.PathLike)):
            with open(source, "rb") as fh:
                return self.save_stream(fh, ext)
        if isinstance(source, (bytes, bytearray, memoryview)):
            source = io.BytesIO(bytes(source))
        digest = hashlib.sha256()
        tmp_path: Path | None = None
        try:
            self.tmp_dir.mkdir(parents=True, exist_ok=True)
            fd, tmp_name = tempfile.mkstemp(dir=self.tmp_dir, prefix=".", suffix=".upload")
            tmp_path = Path(tmp_name)
            with os.fdopen(fd, "wb") as out:
                while chunk := source.read(_CHUNK_BYTES):
                    digest.update(chunk)
                    out.write(chunk)
                out.flush()
                os.fsync(out.fileno())
            sha256 = digest.hexdigest()
            relative = self.relative_path(sha256, ext)
            final_path = self.data_dir / relative
            if final_path.exists():
                return sha256, relative
            final_path.parent.mkdir(parents=True, exist_ok=True)
            os.replace(tmp_path, final_path)
            tmp_path = None
            return sha256, relative
        except OSError as exc:
            raise StorageError(
                f"could not store the image in {self.images_dir}: {exc.strerror or exc} "
                f"(check free disk space and that PANOLOC_DATA_DIR={self.data_dir} is writable)"
            ) from exc
        finally:
            if tmp_path is not None:
                with contextlib.suppress(OSError):
                    tmp_path.unlink()

    def path(self, relative: str) -> Path:
        """Absolute path of a stored image (``relative`` as saved in ``Panorama.image_path``)."""
        path = (self.data_dir / relative).resolve()
        if not path.is_relative_to(self.data_dir.resolve()):
            raise StorageError(f"image path {relative!r} points outside the data directory")
        return path

    def read_bytes(self, relative: str) -> bytes:
        return self.path(relative).read_bytes()

    def delete(self, relative: str) -> None:
        """Remove a stored image; a missing file is not an error."""
        with contextlib.suppress(FileNotFoundError):
            self.path(relative).unlink()


@dataclass
class StoredDescriptors:
    """One panorama's descriptors as read back from its ``.npz`` file."""

    windows: WindowSet
    #: ``K x Hb x W'`` float32 (stored as float16) feature band around the equator.
    band: np.ndarray
    band_top_cell: int
    map_height_cells: int
    map_width_cells: int
    width_px: int
    height_px: int
    fingerprint: dict[str, Any]

    @property
    def meta(self) -> dict[str, int]:
        return {
            "band_top_cell": self.band_top_cell,
            "map_height_cells": self.map_height_cells,
            "map_width_cells": self.map_width_cells,
            "width_px": self.width_px,
            "height_px": self.height_px,
        }

    def to_features(self) -> PanoramaFeatures:
        from app.vision.panorama import PanoramaFeatures

        return PanoramaFeatures(
            band=self.band,
            band_top_cell=self.band_top_cell,
            map_height_cells=self.map_height_cells,
            map_width_cells=self.map_width_cells,
            windows=self.windows,
            width_px=self.width_px,
            height_px=self.height_px,
        )


class DescriptorStore:
    """``<data_dir>/descriptors/<panorama_id>.npz``: windows, band and the model fingerprint.

    ``half_precision`` stores the window descriptors as float16 too (the band always is);
    they are read back as float32 either way.
    """

    def __init__(self, settings: Settings, half_precision: bool = False):
        self.data_dir = Path(settings.data_dir)
        self.descriptors_dir = Path(settings.descriptors_dir)
        self.tmp_dir = Path(settings.uploads_tmp_dir)
        self.half_precision = half_precision

    @staticmethod
    def relative_path(panorama_id: int) -> str:
        return f"descriptors/{int(panorama_id)}.npz"

    def path(self, panorama_id: int) -> Path:
        return self.data_dir / self.relative_path(panorama_id)

    def save(self, panorama_id: int, features: PanoramaFeatures, fingerprint: dict[str, Any]) -> str:
        """Write the descriptors atomically; returns the path relative to ``data_dir``."""
        windows = features.windows
        desc_dtype = np.float16 if self.half_precision else np.float32
        arrays = {
            "format_version": np.int32(DESCRIPTOR_FORMAT_VERSION),
            "descriptors": np.asarray(windows.descriptors, dtype=desc_dtype),
            "yaw_deg": np.asarray(windows.yaw_deg, dtype=np.float32),
            "fov_deg": np.asarray(windows.fov_deg, dtype=np.float32),
            "width_cells": np.asarray(windows.width_cells, dtype=np.int32),
            "start_cell": np.asarray(windows.start_cell, dtype=np.int32),
            "band": np.asarray(features.band, dtype=np.float16),
            "band_top_cell": np.int32(features.band_top_cell),
            "map_height_cells": np.int32(features.map_height_cells),
            "map_width_cells": np.int32(features.map_width_cells),
            "width_px": np.int32(features.width_px),
            "height_px": np.int32(features.height_px),
            "fingerprint": np.array(json.dumps(fingerprint, sort_keys=True, default=str)),
        }
        with _atomic_file(self.path(panorama_id), self.tmp_dir, "descriptors") as fh:
            np.savez(fh, **arrays)
        return self.relative_path(panorama_id)

    def load(self, panorama_id: int) -> StoredDescriptors:
        """Read a descriptor file; a missing or unreadable one raises `StorageError`."""
        path = self.path(panorama_id)
        try:
            with np.load(path, allow_pickle=False) as data:
                windows = WindowSet(
                    descriptors=data["descriptors"].astype(np.float32),
                    yaw_deg=data["yaw_deg"].astype(np.float32),
                    fov_deg=data["fov_deg"].astype(np.float32),
                    width_cells=data["width_cells"].astype(np.int64),
                    start_cell=data["start_cell"].astype(np.int64),
                )
                return StoredDescriptors(
                    windows=windows,
                    band=data["band"].astype(np.float32),
                    band_top_cell=int(data["band_top_cell"]),
                    map_height_cells=int(data["map_height_cells"]),
                    map_width_cells=int(data["map_width_cells"]),
                    width_px=int(data["width_px"]),
                    height_px=int(data["height_px"]),
                    fingerprint=json.loads(str(data["fingerprint"])),
                )
        except FileNotFoundError as exc:
            raise StorageError(f"descriptor file {path} is missing (run `panoloc reindex --re-extract`)") from exc
        except (OSError, KeyError, ValueError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
            raise StorageError(f"descriptor file {path} is unreadable or corrupt: {exc}") from exc

    def exists(self, panorama_id: int) -> bool:
        return self.path(panorama_id).is_file()

    def delete(self, panorama_id: int) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.path(panorama_id).unlink()

