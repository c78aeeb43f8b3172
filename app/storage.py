"""Files in the data directory: content-addressed original images and per-panorama descriptors.

- Images: ``<data_dir>/images/<sha256[:2]>/<sha256>.<ext>`` (the same bytes are stored once).
- Descriptors: ``<data_dir>/descriptors/<panorama_id>.npz``, the source of truth from which the
  FAISS index is derived; each file records the model fingerprint that made it, and
  optionally the panorama's local features (for geometric verification) with the
  `LocalFeatureConfig` that made them. A `DescriptorCache` keeps the recently read ones in
  memory for the ranking.

Every write goes to ``<data_dir>/tmp`` first and is moved into place with ``os.replace``
(`app.core.files.atomic_write`; an upload the API staged there is adopted by the rename alone,
`ImageStore.adopt`), so a reader never sees a half-written file, and an ``OSError`` (disk
full, read-only directory) becomes a `StorageError` that says what failed, leaving nothing
behind.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import io
import json
import logging
import os
import tempfile
import threading
import zipfile
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from app.core.config import Settings
from app.core.files import atomic_write, fsync_file, is_transient_os_error
from app.exceptions import StorageError
from app.vision.local_features import ARRAY_KEYS as LOCAL_ARRAY_KEYS
from app.vision.local_features import LocalFeatureConfig, PanoramaLocalFeatures
from app.vision.windows import WindowSet

if TYPE_CHECKING:  # importing it at run time would pull in torch (via the backbones)
    from app.vision.panorama import PanoramaFeatures

logger = logging.getLogger(__name__)

_CHUNK_BYTES = 1 << 20
#: Bumped when the descriptor file layout changes; older files are then re-extracted.
DESCRIPTOR_FORMAT_VERSION = 1
#: Key of the JSON `LocalFeatureConfig` stored next to the local feature arrays.
LOCAL_CONFIG_KEY = "local_config"


def local_config_json(config: LocalFeatureConfig) -> str:
    return json.dumps(asdict(config), sort_keys=True)


@contextlib.contextmanager
def _atomic_file(final_path: Path, tmp_dir: Path, what: str) -> Iterator[IO[bytes]]:
    """`atomic_write` through ``tmp_dir``, with any ``OSError`` as a `StorageError` that says
    what failed (the temporary file is removed)."""
    try:
        with atomic_write(final_path, tmp_dir) as fh:
            yield fh
    except OSError as exc:
        raise StorageError(
            f"could not write {what} to {final_path}: {exc.strerror or exc} "
            f"(check free disk space and that PANOLOC_DATA_DIR={tmp_dir.parent} is writable)",
            transient=is_transient_os_error(exc),
        ) from exc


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

        The bytes are hashed while they are copied to ``tmp_dir``, then the copy is
        `adopt`-ed (dropped if the same content is already stored).
        """
        if isinstance(source, (str, os.PathLike)):
            with open(source, "rb") as fh:
                return self.save_stream(fh, ext)
        if isinstance(source, (bytes, bytearray, memoryview)):
            source = io.BytesIO(bytes(source))
        digest = hashlib.sha256()
        try:
            self.tmp_dir.mkdir(parents=True, exist_ok=True)
            fd, tmp_name = tempfile.mkstemp(dir=self.tmp_dir, prefix=".", suffix=".upload")
        except OSError as exc:
            raise self._error(exc) from exc
        try:
            with os.fdopen(fd, "wb") as out:
                while chunk := source.read(_CHUNK_BYTES):
                    digest.update(chunk)
                    out.write(chunk)
        except BaseException as exc:
            with contextlib.suppress(OSError):
                os.unlink(tmp_name)
            if isinstance(exc, OSError):
                raise self._error(exc) from exc
            raise
        sha256 = digest.hexdigest()
        return sha256, self.adopt(Path(tmp_name), sha256, ext)

    def adopt(self, staged_path: Path, sha256: str, ext: str) -> str:
        """Rename a complete file from ``tmp_dir`` (the data directory's filesystem) into
        place, no copy; returns its path relative to ``data_dir``. ``sha256`` is its hash, as
        the caller computed it while writing it (not read again). The staged file is consumed:
        renamed, or deleted when the same content is stored already (that file is kept) or
        when storing fails (`StorageError`)."""
        relative = self.relative_path(sha256, ext)
        final_path = self.data_dir / relative
        adopted = False
        try:
            if not final_path.exists():
                final_path.parent.mkdir(parents=True, exist_ok=True)
                fsync_file(staged_path)  # on disk before it gets its permanent name
                os.replace(staged_path, final_path)
                adopted = True
            else:
                # The same bytes are stored already (perhaps left by a deleted panorama):
                # made young again, so the reconcile (`app.services.reconcile`), which spares
                # files younger than its grace period, cannot remove it before our row exists.
                with contextlib.suppress(OSError):
                    os.utime(final_path)
            return relative
        except OSError as exc:
            raise self._error(exc) from exc
        finally:
            if not adopted:
                with contextlib.suppress(OSError):
                    Path(staged_path).unlink()

    def _error(self, exc: OSError) -> StorageError:
        return StorageError(
            f"could not store the image in {self.images_dir}: {exc.strerror or exc} "
            f"(check free disk space and that PANOLOC_DATA_DIR={self.data_dir} is writable)",
            transient=is_transient_os_error(exc),
        )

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
    #: The panorama's local features when the file holds them, made with the store's current
    #: `LocalFeatureConfig`; None otherwise (geometric verification then skips it).
    local_features: PanoramaLocalFeatures | None = None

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
    """``<data_dir>/descriptors/<panorama_id>.npz``: windows (float32), band (float16 on disk,
    float32 when read), the model fingerprint and, optionally, local features
    (``local_lonlat_deg`` float16, ``local_sift`` uint8, ``local_config`` JSON).

    The local features are NOT part of the model fingerprint: files without them (or made
    with another ``local_config``) stay searchable; only their verification is skipped until
    ``panoloc reindex --re-extract`` adds current ones (`add_local_features`)."""

    def __init__(self, settings: Settings, local_config: LocalFeatureConfig | None = None):
        self.data_dir = Path(settings.data_dir)
        self.descriptors_dir = Path(settings.descriptors_dir)
        self.tmp_dir = Path(settings.uploads_tmp_dir)
        #: Local features stored with another config than this one load as None.
        self.local_config = local_config or LocalFeatureConfig()
        self._local_config_json = local_config_json(self.local_config)

    @staticmethod
    def relative_path(panorama_id: int) -> str:
        return f"descriptors/{int(panorama_id)}.npz"

    def path(self, panorama_id: int) -> Path:
        return self.data_dir / self.relative_path(panorama_id)

    def save(self, panorama_id: int, features: PanoramaFeatures, fingerprint: dict[str, Any],
             local_features: PanoramaLocalFeatures | None = None) -> str:
        """Write the descriptors (and the local features, made with ``self.local_config``, when
        given) atomically; returns the path relative to ``data_dir``."""
        windows = features.windows
        arrays = {
            "format_version": np.int32(DESCRIPTOR_FORMAT_VERSION),
            "descriptors": np.asarray(windows.descriptors, dtype=np.float32),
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
        if local_features is not None:
            arrays.update(self._local_arrays(local_features))
        return self._write(panorama_id, arrays)

    def _local_arrays(self, local_features: PanoramaLocalFeatures) -> dict[str, np.ndarray]:
        # The config as bytes (dtype S): a str array takes 4 bytes per character.
        config = np.array(self._local_config_json.encode())
        return {**local_features.to_arrays(), LOCAL_CONFIG_KEY: config}

    def _write(self, panorama_id: int, arrays: dict[str, np.ndarray]) -> str:
        with _atomic_file(self.path(panorama_id), self.tmp_dir, "descriptors") as fh:
            np.savez(fh, **arrays)
        return self.relative_path(panorama_id)

    def add_local_features(self, panorama_id: int, local_features: PanoramaLocalFeatures) -> None:
        """Rewrite a stored file with ``local_features`` (made with ``self.local_config``) in
        place of any it held, the rest unchanged (atomic, like `save`): a backfill that keeps
        the panorama searchable. `StorageError` when the file is missing or unreadable."""
        path = self.path(panorama_id)
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files
                          if k not in (*LOCAL_ARRAY_KEYS, LOCAL_CONFIG_KEY)}
        except FileNotFoundError as exc:
            raise StorageError(f"descriptor file {path} is missing") from exc
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise StorageError(f"descriptor file {path} is unreadable or corrupt: {exc}") from exc
        arrays.update(self._local_arrays(local_features))
        self._write(panorama_id, arrays)

    def has_current_local_features(self, panorama_id: int) -> bool:
        """True when the file holds local features made with ``self.local_config`` (reads
        only the config entry); False when they are absent or stale, or the file unreadable."""
        try:
            with np.load(self.path(panorama_id), allow_pickle=False) as data:
                return self._local_current(data)
        except (OSError, ValueError, KeyError, zipfile.BadZipFile):
            return False

    def _local_current(self, data) -> bool:
        if LOCAL_CONFIG_KEY not in data.files or any(k not in data.files for k in LOCAL_ARRAY_KEYS):
            return False
        try:
            return json.loads(data[LOCAL_CONFIG_KEY].item()) == json.loads(self._local_config_json)
        except (json.JSONDecodeError, TypeError, UnicodeDecodeError):
            return False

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
                    local_features=(PanoramaLocalFeatures.from_arrays(data)
                                    if self._local_current(data) else None),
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



class DescriptorCache:
    """A thread-safe LRU of loaded `StoredDescriptors` in front of a `DescriptorStore`: the
    ranking reads the same candidates' windows query after query. Whoever knows that a file
    changed or went away calls `forget` (the index does when it drops a panorama)."""

    def __init__(self, store: DescriptorStore, max_items: int = 512):
        self.store = store
        self.max_items = max_items
        self._lock = threading.Lock()
        self._items: collections.OrderedDict[int, StoredDescriptors] = collections.OrderedDict()

    def load(self, panorama_id: int) -> StoredDescriptors:
        """The stored descriptors of a panorama, from memory when cached (`StorageError` as
        `DescriptorStore.load`)."""
        pid = int(panorama_id)
        with self._lock:
            stored = self._items.get(pid)
            if stored is not None:
                self._items.move_to_end(pid)
                return stored
        stored = self.store.load(pid)  # outside the lock: file reads do not serialise
        with self._lock:
            self._items[pid] = stored
            while len(self._items) > self.max_items:
                self._items.popitem(last=False)
        return stored

    def forget(self, panorama_id: int) -> None:
        with self._lock:
            self._items.pop(int(panorama_id), None)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
