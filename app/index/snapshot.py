"""The index snapshot in ``<data_dir>/index/``: the manifest, atomic writing, verified loading,
for every backend (each backend kind adds its own entries and files: `exact_snapshot`,
`compact_snapshot`).

``manifest.json`` (version 2) is written last, after every file it lists (each with write +
rename, `app.core.files.atomic_write`), so a crash in between leaves a manifest whose
checksums do not match and the snapshot is rebuilt, never served wrong. It holds the backend
(``backend``: its kind's name; ``mode`` in snapshots written before it was named), the model's
fingerprint hash, the kind's settings (`BackendKind.snapshot_settings`: ``index_factory`` of
the exact kind, ``compact_key`` of the compact one), whether it whitens (``whitening.npz``
and its SHA-256 then), the sorted panorama ids, the vector count, the dimensions, and the
backend's entries.

A snapshot is loaded only when its backend is one the index's mode may serve (compact mode
serves exact snapshots too, then converts them), made by the same model with the same
settings (`SnapshotKey`, the kind's settings) for exactly the DB's usable ready set, and
every file verifies. Temporary files of a writer that was killed are swept on start
(`remove_stale_part_files`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import secrets
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.core.files import atomic_write_bytes, fsync_file, sha256_file
from app.exceptions import StorageError
from app.index.backend import BackendKind, IndexBackend, StagedFile
from app.index.whitening_file import load_whitening, save_whitening
from app.vision.whitening import PCAWhitening

logger = logging.getLogger(__name__)

MANIFEST_VERSION = 2
MANIFEST_NAME = "manifest.json"
WHITENING_NAME = "whitening.npz"
#: The backend of a version-2 manifest written before manifests named it (its ``mode``).
_BACKEND_OF_MODE = {"exact": "faiss-exact", "compact": "faiss-compact"}


@dataclass(frozen=True)
class SnapshotKey:
    """What a snapshot must have been made with to be served (besides its kind's settings)."""

    fingerprint_hash: str
    whitening: bool


@dataclass
class Snapshot:
    """An index state as a snapshot holds it."""

    backend: IndexBackend
    input_dim: int | None  # of the raw descriptors (and queries), before whitening
    whitening: PCAWhitening | None


@dataclass
class StagedSnapshot:
    """A snapshot prepared under the index's lock (`stage`), written without it (`commit`)."""

    manifest: dict[str, Any]
    files: list[StagedFile]
    whitening: PCAWhitening | None
    cleanup: Callable[[], None]  # after the manifest: the files no manifest lists any more


def stage(index_dir: Path, key: SnapshotKey, state: Snapshot, kind: BackendKind) -> StagedSnapshot:
    """The manifest (checksums still to add) and the files of ``state``, made by ``kind``;
    the caller holds the index's lock. `StorageError` when a file cannot be written."""
    backend = state.backend
    try:
        index_dir.mkdir(parents=True, exist_ok=True)
        part = kind.stage_snapshot(backend, index_dir, secrets.token_hex(6))
    except OSError as exc:
        raise StorageError(f"could not write the index snapshot to {index_dir}: {exc}") from exc
    manifest: dict[str, Any] = {
        "version": MANIFEST_VERSION,
        "backend": kind.name,
        "fingerprint_hash": key.fingerprint_hash,
        **kind.snapshot_settings,
        "whitening": key.whitening,
        "panorama_ids": sorted(backend.windows),
        "vector_count": len(backend),
        "dim": backend.dim,
        "input_dim": state.input_dim,
        **part.entries,
    }
    return StagedSnapshot(manifest, part.files, state.whitening, part.cleanup)


def commit(index_dir: Path, staged: StagedSnapshot) -> None:
    """Write (or fsync and rename) the staged files with their checksums, the whitening, then
    the manifest (last); then remove the files no manifest lists any more. `StorageError` when
    a file cannot be written (the temporary files are removed, the old snapshot stays)."""
    manifest = staged.manifest
    try:
        for file in staged.files:
            if file.data is not None:
                atomic_write_bytes(file.final, file.data)
                file.entry["sha256"] = hashlib.sha256(file.data).hexdigest()
            else:
                fsync_file(file.part)
                file.entry["sha256"] = sha256_file(file.part)
                os.replace(file.part, file.final)
        if staged.whitening is not None:
            save_whitening(staged.whitening, index_dir / WHITENING_NAME)  # atomic itself
            manifest["whitening_sha256"] = sha256_file(index_dir / WHITENING_NAME)
        atomic_write_bytes(index_dir / MANIFEST_NAME, json.dumps(manifest).encode())
    except OSError as exc:
        for file in staged.files:
            if file.part is not None:
                with contextlib.suppress(OSError):
                    file.part.unlink()
        raise StorageError(f"could not write the index snapshot to {index_dir}: {exc}") from exc
    staged.cleanup()
    logger.info("index snapshot written (%s): %d panoramas, %d vectors, %d files",
                manifest["backend"], len(manifest["panorama_ids"]), manifest["vector_count"],
                len(staged.files))


def load(index_dir: Path, key: SnapshotKey, usable: list[int],
         kinds: Mapping[str, BackendKind]) -> Snapshot | str:
    """The snapshot if it is exactly right for ``key`` and the DB's ``usable`` ready ids
    (sorted), made by one of ``kinds`` (name -> kind) and every file verified; else the
    reason it is not."""
    try:
        manifest = json.loads((index_dir / MANIFEST_NAME).read_text())
    except FileNotFoundError:
        return "no snapshot"
    except (OSError, ValueError) as exc:
        return f"unreadable manifest ({exc})"
    if not isinstance(manifest, dict):
        return "manifest is not a JSON object"
    if manifest.get("version") != MANIFEST_VERSION:
        return f"manifest version {manifest.get('version')!r} != {MANIFEST_VERSION}"
    if manifest.get("fingerprint_hash") != key.fingerprint_hash:
        return "made by another model (fingerprint differs)"
    name = manifest.get("backend") or _BACKEND_OF_MODE.get(manifest.get("mode", "exact"))
    kind = kinds.get(name)
    if kind is None:
        return f"made by the {name} backend, which this index mode does not serve"
    differing = [f for f, value in kind.snapshot_settings.items() if manifest.get(f) != value]
    if differing or bool(manifest.get("whitening")) != bool(key.whitening):
        return f"made with other {name} settings ({', '.join(differing) or 'whitening'})"
    if usable != manifest.get("panorama_ids"):
        return "the DB's ready set differs from the snapshot's"
    whitening = None
    if key.whitening and manifest.get("whitening_sha256"):
        path = index_dir / WHITENING_NAME
        try:
            if sha256_file(path) != manifest["whitening_sha256"]:
                return "whitening file checksum mismatch"
            whitening = load_whitening(path)
        except (OSError, ValueError, KeyError) as exc:
            return f"unreadable whitening file ({exc})"
    try:
        backend = kind.restore(index_dir, manifest, usable)
    except (OSError, ValueError, KeyError, TypeError, RuntimeError) as exc:
        return f"{name} snapshot does not load ({exc!r})"
    if isinstance(backend, str):
        return backend
    return Snapshot(backend=backend, input_dim=manifest.get("input_dim"), whitening=whitening)


def remove_stale_part_files(index_dir: Path, older_than_s: float = 600.0) -> None:
    """Delete temporary snapshot files left by a process killed while writing them. Only
    old ones: another API process sharing the data directory may be writing one now."""
    cutoff = time.time() - older_than_s
    for part in index_dir.glob(".*.part"):
        try:
            if part.stat().st_mtime < cutoff:
                part.unlink()
                logger.info("removed a leftover partial snapshot file %s", part.name)
        except OSError:  # gone already, or not ours to delete: harmless
            pass
