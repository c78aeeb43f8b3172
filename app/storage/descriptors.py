"""Per-panorama descriptor files, ``<data_dir>/descriptors/<panorama_id>.npz``: the source of
truth from which the FAISS index is derived. Each file records the model fingerprint that made
it, and optionally the panorama's local features (for geometric verification) with the
`LocalFeatureConfig` that made them. A `DescriptorCache` keeps the recently read ones in
memory for the ranking.

Two layouts, told apart by ``format_version``; `DescriptorStore.load` reads both, `save`
writes the current one (2). Bytes of a panorama of the default model (144 windows of 320
dimensions, a 320 x 16 x 48 band), measured on the shared panoramas in docs/index-scale.md:

- format 1: windows float32 (184 KB), band float16 (492 KB); about 740 KB with the local
  features;
- format 2: windows int8 with a float32 scale per window (47 KB), band 4 bits a value with a
  float32 scale per cell (126 KB), both by `app.storage.quantize` (which says what they
  cost: nothing the cross-capture and sanity benchmarks could measure); the fingerprint as
  UTF-8 bytes (a str array takes 4 bytes per character); about 236 KB with the local features.

A format-1 file stays as it is until `upgrade_format` re-encodes it (``panoloc reindex
--re-extract`` does, for every ready panorama of the current model: no CNN run, the decoded
float32 windows and float16 band quantised as a fresh extraction would be) or its panorama is
extracted again; `add_local_features` keeps a file's format.

Every write goes to ``<data_dir>/tmp`` first and is moved into place with ``os.replace``
(`app.core.files.atomic_write`), so a reader never sees a half-written file, and an
``OSError`` (disk full, read-only directory) becomes a `StorageError` that says what failed,
leaving nothing behind.
"""

from __future__ import annotations

import contextlib
import json
import logging
import zipfile
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from app.core.files import atomic_write, is_transient_os_error
from app.exceptions import StorageError
from app.storage.quantize import dequantize_band, dequantize_windows, quantize_band, quantize_windows
from app.vision.local.features import ARRAY_KEYS as LOCAL_ARRAY_KEYS
from app.vision.local.features import LocalFeatureConfig, PanoramaLocalFeatures
from app.vision.windows import WindowSet

if TYPE_CHECKING:  # importing it at run time would pull in torch (via the backbones)
    from app.vision.panorama import PanoramaFeatures

logger = logging.getLogger(__name__)

#: The layout `DescriptorStore.save` writes (see the module docstring); `load` reads every
#: layout up to it. A file without the entry is format 1.
DESCRIPTOR_FORMAT_VERSION = 2
READABLE_FORMAT_VERSIONS = (1, 2)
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


def _format_version(data) -> int:
    """The ``format_version`` of an open descriptor file; a file without the entry is format 1."""
    return int(data["format_version"]) if "format_version" in data.files else 1


@dataclass
class StoredDescriptors:
    """One panorama's descriptors as read back from its ``.npz`` file."""

    windows: WindowSet
    #: ``K x Hb x W'`` float32 feature band around the equator (stored as 4-bit codes, or
    #: float16 in a format-1 file).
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
    """``<data_dir>/descriptors/<panorama_id>.npz``: the windows (int8 codes + a scale per
    window), the band (4-bit codes + a scale per cell), both float32 when read, the model
    fingerprint and, optionally, local features (``local_lonlat_deg`` float16, ``local_sift``
    uint8, ``local_config`` JSON). Format-1 files (float32 windows, float16 band) read too.

    The local features are NOT part of the model fingerprint: files without them (or made
    with another ``local_config``) stay searchable; only their verification is skipped until
    ``panoloc reindex --re-extract`` adds current ones (`add_local_features`)."""

    def __init__(self, data_dir: Path | str, local_config: LocalFeatureConfig | None = None):
        self.data_dir = Path(data_dir)
        self.descriptors_dir = self.data_dir / "descriptors"  # as `Settings.descriptors_dir`
        self.tmp_dir = self.data_dir / "tmp"  # as `Settings.uploads_tmp_dir`: same file system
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
        arrays = self._descriptor_arrays(features, fingerprint)
        if local_features is not None:
            arrays.update(self._local_arrays(local_features))
        return self._write(panorama_id, arrays)

    @staticmethod
    def _descriptor_arrays(features: PanoramaFeatures, fingerprint: dict[str, Any]
                           ) -> dict[str, np.ndarray]:
        """The arrays of the current format, all but the local features."""
        windows = features.windows
        window_codes, window_scale = quantize_windows(windows.descriptors)
        band = np.asarray(features.band)
        band_codes, band_scale = quantize_band(band)
        arrays = {
            "format_version": np.int32(DESCRIPTOR_FORMAT_VERSION),
            "window_codes": window_codes,
            "window_scale": window_scale,
            "yaw_deg": np.asarray(windows.yaw_deg, dtype=np.float32),
            "fov_deg": np.asarray(windows.fov_deg, dtype=np.float32),
            "width_cells": np.asarray(windows.width_cells, dtype=np.int32),
            "start_cell": np.asarray(windows.start_cell, dtype=np.int32),
            "band_codes": band_codes,
            "band_scale": band_scale,
            "band_channels": np.int32(band.shape[0]),
            "band_top_cell": np.int32(features.band_top_cell),
            "map_height_cells": np.int32(features.map_height_cells),
            "map_width_cells": np.int32(features.map_width_cells),
            "width_px": np.int32(features.width_px),
            "height_px": np.int32(features.height_px),
            "fingerprint": np.array(json.dumps(fingerprint, sort_keys=True, default=str).encode()),
        }
        return arrays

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

    def upgrade_format(self, panorama_id: int) -> bool:
        """Rewrite a file of an older format in the current one (atomic, like `save`): its
        descriptors decoded and quantised again, its fingerprint and local features (arrays and
        config) as they were. False when it is in the current format already. `StorageError`
        when the file is missing or unreadable."""
        path = self.path(panorama_id)
        try:
            with np.load(path, allow_pickle=False) as data:  # read once
                if _format_version(data) == DESCRIPTOR_FORMAT_VERSION:
                    return False
                local = {k: data[k] for k in (*LOCAL_ARRAY_KEYS, LOCAL_CONFIG_KEY) if k in data.files}
                stored = self._parse(data, path)  # StorageError for a format it cannot read
        except FileNotFoundError as exc:
            raise StorageError(f"descriptor file {path} is missing") from exc
        except (OSError, KeyError, ValueError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
            raise StorageError(f"descriptor file {path} is unreadable or corrupt: {exc}") from exc
        arrays = self._descriptor_arrays(stored.to_features(), stored.fingerprint)
        arrays.update(local)
        self._write(panorama_id, arrays)
        return True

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
                return self._parse(data, path)
        except FileNotFoundError as exc:
            raise StorageError(f"descriptor file {path} is missing (run `panoloc reindex --re-extract`)") from exc
        except (OSError, KeyError, ValueError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
            raise StorageError(f"descriptor file {path} is unreadable or corrupt: {exc}") from exc

    def _parse(self, data, path: Path) -> StoredDescriptors:
        """The descriptors of an open file (``np.load``'s mapping) of any readable format."""
        version = _format_version(data)
        if version not in READABLE_FORMAT_VERSIONS:
            raise StorageError(
                f"descriptor file {path} has format {version}; this panoloc reads formats "
                f"{', '.join(map(str, READABLE_FORMAT_VERSIONS))} (was it written by a newer one?)")
        if version == 1:
            descriptors = data["descriptors"].astype(np.float32)
            band = data["band"].astype(np.float32)
        else:
            descriptors = dequantize_windows(data["window_codes"], data["window_scale"])
            band = dequantize_band(data["band_codes"], data["band_scale"],
                                   int(data["band_channels"]))
        windows = WindowSet(
            descriptors=descriptors,
            yaw_deg=data["yaw_deg"].astype(np.float32),
            fov_deg=data["fov_deg"].astype(np.float32),
            width_cells=data["width_cells"].astype(np.int64),
            start_cell=data["start_cell"].astype(np.int64),
        )
        return StoredDescriptors(
            windows=windows,
            band=band,
            band_top_cell=int(data["band_top_cell"]),
            map_height_cells=int(data["map_height_cells"]),
            map_width_cells=int(data["map_width_cells"]),
            width_px=int(data["width_px"]),
            height_px=int(data["height_px"]),
            # Format 1 stored the JSON as a str array, format 2 as bytes.
            fingerprint=json.loads(data["fingerprint"].item()),
            local_features=(PanoramaLocalFeatures.from_arrays(data)
                            if self._local_current(data) else None),
        )

    def exists(self, panorama_id: int) -> bool:
        return self.path(panorama_id).is_file()

    def delete(self, panorama_id: int) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.path(panorama_id).unlink()
