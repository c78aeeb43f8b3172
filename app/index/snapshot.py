"""The index snapshot in ``<data_dir>/index/``: its format, atomic writing, verified loading.

Files (each written with write + rename, `app.core.files.atomic_write`, the manifest last, so a
crash in between leaves a manifest whose checksums do not match and the snapshot is rebuilt,
never served wrong):

- ``faiss-fov<fov>.index``: one serialised FAISS sub-index per window FOV (e.g.
  ``faiss-fov90.00.index``);
- ``whitening.npz``: the PCA whitening (only when ``Settings.whitening``);
- ``manifest.json`` (version 2): fingerprint hash, factory string, sorted panorama ids with
  their window counts, vector count, dimension, the SHA-256 of the whitening file and, per FOV,
  its file name, SHA-256, vector count and per-panorama window counts. A version-1 snapshot
  (one ``faiss.index`` for all FOVs) is stale: it is rebuilt, and its file removed by the next
  snapshot.

A snapshot is loaded only when it was made by the same model with the same index settings
(`SnapshotKey`) for exactly the DB's usable ready set, and every file verifies.

A compact index (``index_mode=compact``, `compact_index`) has a manifest with ``"mode":
"compact"`` and files named with a token fresh for every snapshot (``compact-<token>-...``),
so a new snapshot never overwrites a file the current manifest lists:

- ``compact-<token>-fov<fov>.index``: the coarse FAISS index of each FOV;
- ``compact-<token>-template.index``: the trained empty coarse index (for FOVs seen later);
- ``compact-<token>-locations.npz``: panorama id -> window store segment, first row, count;
- ``seg-<token>.f16`` / ``.fov``: the window store's segments (`window_store`), immutable,
  checked by size (at 1M panoramas they are 92 GB: hashing them would take minutes).

The FAISS files and the locations are checked by SHA-256. Files no manifest lists are removed
once older than ``STALE_FILE_S`` (another process sharing the folder may be writing its own).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import secrets
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import faiss
import numpy as np

from app.core.files import atomic_write_bytes, fsync_file, sha256_file
from app.exceptions import StorageError
from app.index.compact_index import CompactConfig, CompactIndex
from app.index.faiss_index import FOV_KEY_DECIMALS, WindowIndex, fov_key
from app.index.window_store import WindowStore, remove_unlisted_segments
from app.vision.whitening import PCAWhitening

logger = logging.getLogger(__name__)

MANIFEST_VERSION = 2
MANIFEST_NAME = "manifest.json"
WHITENING_NAME = "whitening.npz"


@dataclass(frozen=True)
class SnapshotKey:
    """What a snapshot must have been made with to be served."""

    fingerprint_hash: str
    index_factory: str
    whitening: bool
    #: "compact": compact snapshots (made with ``compact_key``) load too; "exact": only exact.
    mode: str = "exact"
    compact_key: str = ""


STALE_FILE_S = 600.0
COMPACT_PREFIX = "compact-"


@dataclass
class Snapshot:
    """An index state as a snapshot holds it."""

    windows: WindowIndex | CompactIndex
    input_dim: int | None  # of the raw descriptors (and queries), before whitening
    whitening: PCAWhitening | None


def fov_file_name(key: float) -> str:
    return f"faiss-fov{key:.{FOV_KEY_DECIMALS}f}.index"


def serialise(key: SnapshotKey, state: Snapshot) -> tuple[dict[str, Any], list[bytes]]:
    """The manifest (checksums still to add) and one FAISS blob per FOV of ``state``; the
    caller holds the index's lock, `write` then runs without it."""
    windows = state.windows
    ids = sorted(windows.windows)
    fovs: list[dict[str, Any]] = []
    blobs: list[bytes] = []
    for fov in windows.fovs_deg:
        index = windows.sub_indices[fov]
        counts = windows.fov_windows.get(fov, {})
        fovs.append({
            "fov_deg": fov,
            "file": fov_file_name(fov),
            "vector_count": int(index.ntotal),
            "window_counts": [counts.get(p, 0) for p in ids],
        })
        blobs.append(faiss.serialize_index(index).tobytes())
    manifest: dict[str, Any] = {
        "version": MANIFEST_VERSION,
        "fingerprint_hash": key.fingerprint_hash,
        "index_factory": key.index_factory,
        "whitening": key.whitening,
        "panorama_ids": ids,
        "window_counts": [windows.windows[p] for p in ids],
        "vector_count": windows.n_vectors,
        "dim": windows.dim,
        "input_dim": state.input_dim,
        "fovs": fovs,
    }
    return manifest, blobs


def write(
    index_dir: Path, manifest: dict[str, Any], blobs: list[bytes], whitening: PCAWhitening | None
) -> None:
    """Write the FOV files, the whitening, then the manifest; FAISS files the manifest does not
    list (another FOV set, a version-1 ``faiss.index``) are removed after it. `StorageError`
    when a file cannot be written."""
    fovs = manifest["fovs"]
    try:
        for entry, data in zip(fovs, blobs):
            atomic_write_bytes(index_dir / entry["file"], data)
            entry["sha256"] = hashlib.sha256(data).hexdigest()
        if whitening is not None:
            whitening.save(index_dir / WHITENING_NAME)  # atomic itself
            manifest["whitening_sha256"] = sha256_file(index_dir / WHITENING_NAME)
        atomic_write_bytes(index_dir / MANIFEST_NAME, json.dumps(manifest, indent=1).encode())
    except OSError as exc:
        raise StorageError(f"could not write the index snapshot to {index_dir}: {exc}") from exc
    listed = {entry["file"] for entry in fovs}
    for path in index_dir.glob("faiss*.index"):
        if path.name not in listed:
            with contextlib.suppress(OSError):
                path.unlink()
    logger.info(
        "index snapshot written: %d panoramas, %d vectors, %d FOV files",
        len(manifest["panorama_ids"]), manifest["vector_count"], len(fovs),
    )


def load(index_dir: Path, key: SnapshotKey, usable: list[int], nprobe: int,
         compact: CompactConfig | None = None) -> Snapshot | str:
    """The snapshot if it is exactly right for ``key`` and the DB's ``usable`` ready ids
    (sorted), every file verified; else the reason it is not. ``compact``: the config a
    compact snapshot is loaded with (when ``key.mode`` is "compact")."""
    try:
        manifest = json.loads((index_dir / MANIFEST_NAME).read_text())
    except FileNotFoundError:
        return "no snapshot"
    except (OSError, ValueError) as exc:
        return f"unreadable manifest ({exc})"
    if not isinstance(manifest, dict):
        return "manifest is not a JSON object"
    if (manifest.get("mode") == "compact" and key.mode == "compact" and compact is not None
            and manifest.get("version") == MANIFEST_VERSION):
        try:
            return _load_compact(index_dir, manifest, key, usable, compact)
        except (OSError, ValueError, KeyError, TypeError, RuntimeError) as exc:
            return f"compact snapshot does not load ({exc!r})"
    if manifest.get("version") != MANIFEST_VERSION:
        return f"manifest version {manifest.get('version')!r} != {MANIFEST_VERSION}"
    if manifest.get("fingerprint_hash") != key.fingerprint_hash:
        return "made by another model (fingerprint differs)"
    if manifest.get("mode", "exact") == "compact":
        return "made by a compact index (index_mode=exact now)"
    if manifest.get("index_factory") != key.index_factory or bool(manifest.get("whitening")) != bool(
        key.whitening
    ):
        return "made with other index settings (factory or whitening)"
    if usable != manifest.get("panorama_ids"):
        return "the DB's ready set differs from the snapshot's"
    whitening = None
    if key.whitening and manifest.get("whitening_sha256"):
        path = index_dir / WHITENING_NAME
        try:
            if sha256_file(path) != manifest["whitening_sha256"]:
                return "whitening file checksum mismatch"
            whitening = PCAWhitening.load(path)
        except (OSError, ValueError, KeyError) as exc:
            return f"unreadable whitening file ({exc})"
    entries = manifest.get("fovs")
    if not isinstance(entries, list):
        return "the manifest lists no FOV files"
    windows = WindowIndex(key.index_factory, nprobe, dim=manifest.get("dim"))
    for entry in entries:
        loaded = _load_fov_file(index_dir, entry, usable, nprobe)
        if isinstance(loaded, str):
            return loaded
        fov, index, counts = loaded
        if fov in windows.sub_indices:
            return f"FOV {fov} listed twice in the manifest"
        windows.sub_indices[fov], windows.fov_windows[fov] = index, counts
    try:
        vector_count = int(manifest.get("vector_count", -1))
        counts = [int(c) for c in manifest.get("window_counts", [])]
    except (TypeError, ValueError) as exc:
        return f"malformed counts in the manifest ({exc!r})"
    if sum(index.ntotal for index in windows.sub_indices.values()) != vector_count:
        return "index vector count differs from the manifest"
    if len(counts) != len(usable) or sum(counts) != vector_count or any(
        sum(fw.get(p, 0) for fw in windows.fov_windows.values()) != c for p, c in zip(usable, counts)
    ):
        return "window counts in the manifest are inconsistent"
    windows.windows = dict(zip(usable, counts))
    windows.n_vectors = vector_count
    return Snapshot(windows=windows, input_dim=manifest.get("input_dim"), whitening=whitening)


def _load_fov_file(
    index_dir: Path, entry: Any, usable: list[int], nprobe: int
) -> tuple[float, faiss.Index, dict[int, int]] | str:
    """One FOV's sub-index from its manifest entry, verified; else the reason."""
    try:
        key = fov_key(entry["fov_deg"])
        name = str(entry["file"])
        expected_sha = str(entry["sha256"])
        vector_count = int(entry["vector_count"])
        counts = [int(c) for c in entry["window_counts"]]
    except (KeyError, TypeError, ValueError) as exc:
        return f"malformed FOV entry in the manifest ({exc!r})"
    if name != fov_file_name(key):  # also keeps the path inside index_dir
        return f"unexpected FOV file name {name!r}"
    try:
        data = (index_dir / name).read_bytes()
    except OSError as exc:
        return f"unreadable index file {name} ({exc})"
    if hashlib.sha256(data).hexdigest() != expected_sha:
        return f"index file {name} checksum mismatch (corrupt or partly written)"
    try:
        index = faiss.deserialize_index(np.frombuffer(data, dtype=np.uint8))
    except RuntimeError as exc:
        return f"index file {name} does not deserialise ({exc})"
    if index.ntotal != vector_count or len(counts) != len(usable) or sum(counts) != vector_count:
        return f"index file {name}: vector counts differ from the manifest"
    ivf = faiss.try_extract_index_ivf(index)
    if ivf is not None:
        ivf.nprobe = nprobe
    return key, index, {p: c for p, c in zip(usable, counts) if c}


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


# --- compact snapshots -------------------------------------------------------------------------

@dataclass
class StagedCompact:
    """A compact snapshot written to temporary files under the index's lock (`stage_compact`),
    to be checksummed, renamed and listed without it (`commit_compact`)."""

    manifest: dict[str, Any]
    files: list[tuple[Path, Path]]  # (temporary, final)
    whitening: PCAWhitening | None
    in_use_segments: set[str]


def _part_path(final: Path) -> Path:
    return final.with_name(f".{final.name}.{secrets.token_hex(4)}.part")


def stage_compact(index_dir: Path, key: SnapshotKey, state: Snapshot) -> StagedCompact:
    """Write ``state`` (a `CompactIndex`) to temporary files; the caller holds the index's
    lock (the FAISS indices are written from memory: ~1 s per GB)."""
    compact: CompactIndex = state.windows  # type: ignore[assignment]
    index_dir.mkdir(parents=True, exist_ok=True)
    store = compact.store
    store.flush()  # pending windows -> a segment, so the manifest can list every row
    store.ensure_files()
    token = secrets.token_hex(6)
    files: list[tuple[Path, Path]] = []

    def faiss_file(index, suffix: str) -> str:
        final = index_dir / f"{COMPACT_PREFIX}{token}-{suffix}.index"
        part = _part_path(final)
        faiss.write_index(index, str(part))
        files.append((part, final))
        return final.name

    ids = sorted(compact.windows)
    arrays = store.location_arrays()
    order = np.argsort(arrays["panorama_id"], kind="stable")
    arrays = {k: v[order] for k, v in arrays.items()}
    locations = index_dir / f"{COMPACT_PREFIX}{token}-locations.npz"
    part = _part_path(locations)
    with open(part, "wb") as fh:
        np.savez(fh, **arrays)
    files.append((part, locations))
    coarse = [{"fov_deg": fov, "file": faiss_file(compact.sub_indices[fov], f"fov{fov:.{FOV_KEY_DECIMALS}f}"),
               "vector_count": int(compact.sub_indices[fov].ntotal)} for fov in compact.fovs_deg]
    manifest: dict[str, Any] = {
        "version": MANIFEST_VERSION,
        "mode": "compact",
        "fingerprint_hash": key.fingerprint_hash,
        "index_factory": key.index_factory,
        "compact_key": key.compact_key,
        "whitening": key.whitening,
        "panorama_ids": ids,
        "vector_count": compact.n_vectors,
        "dim": compact.dim,
        "input_dim": state.input_dim,
        "store": store.describe(),
        "locations": {"file": locations.name},
        "template": {"file": faiss_file(compact.template, "template")},
        "coarse": coarse,
    }
    return StagedCompact(manifest, files, state.whitening, {s.name for s in store.segments})


def commit_compact(index_dir: Path, staged: StagedCompact) -> None:
    """Checksum, fsync and rename the staged files, then write the manifest (last) and remove
    the files no manifest lists any more. `StorageError` when a file cannot be written."""
    manifest = staged.manifest
    sums: dict[str, str] = {}
    try:
        for part, final in staged.files:
            fsync_file(part)
            sums[final.name] = sha256_file(part)
            os.replace(part, final)
        for entry in [manifest["locations"], manifest["template"], *manifest["coarse"]]:
            entry["sha256"] = sums[entry["file"]]
        if staged.whitening is not None:
            staged.whitening.save(index_dir / WHITENING_NAME)
            manifest["whitening_sha256"] = sha256_file(index_dir / WHITENING_NAME)
        atomic_write_bytes(index_dir / MANIFEST_NAME, json.dumps(manifest).encode())
    except OSError as exc:
        for part, _ in staged.files:
            with contextlib.suppress(OSError):
                part.unlink()
        raise StorageError(f"could not write the index snapshot to {index_dir}: {exc}") from exc
    listed = {final.name for _, final in staged.files}
    cutoff = time.time() - STALE_FILE_S
    for path in list(index_dir.glob(f"{COMPACT_PREFIX}*")) + list(index_dir.glob("faiss*.index")):
        if path.name in listed:
            continue
        with contextlib.suppress(OSError):
            if path.name.startswith("faiss") or path.stat().st_mtime < cutoff:
                path.unlink()
    remove_unlisted_segments(index_dir, {s["name"] for s in manifest["store"]["segments"]},
                             staged.in_use_segments)
    logger.info("compact index snapshot written: %d panoramas, %d windows, %d coarse files",
                len(manifest["panorama_ids"]), manifest["vector_count"], len(manifest["coarse"]))


def _checked_file(index_dir: Path, entry: dict) -> Path:
    name = str(entry["file"])
    if not name.startswith(COMPACT_PREFIX) or "/" in name or "\\" in name:
        raise ValueError(f"unexpected file name {name!r}")
    path = index_dir / name
    if sha256_file(path) != entry["sha256"]:
        raise ValueError(f"{name}: checksum mismatch (corrupt or partly written)")
    return path


def _load_compact(index_dir: Path, manifest: dict, key: SnapshotKey, usable: list[int],
                  config: CompactConfig) -> Snapshot | str:
    if manifest.get("compact_key") != key.compact_key or bool(manifest.get("whitening")) != bool(key.whitening):
        return "made with other compact index settings (factory, lists, window step or whitening)"
    if usable != manifest.get("panorama_ids"):
        return "the DB's ready set differs from the snapshot's"
    whitening = None
    if key.whitening and manifest.get("whitening_sha256"):
        path = index_dir / WHITENING_NAME
        if sha256_file(path) != manifest["whitening_sha256"]:
            return "whitening file checksum mismatch"
        whitening = PCAWhitening.load(path)
    with np.load(_checked_file(index_dir, manifest["locations"]), allow_pickle=False) as data:
        arrays = {k: data[k] for k in ("panorama_id", "segment", "start", "count")}
    if arrays["panorama_id"].tolist() != usable:
        return "the window store's panoramas differ from the manifest's"
    store = WindowStore.restore(index_dir, manifest["store"], arrays)
    template = faiss.read_index(str(_checked_file(index_dir, manifest["template"])))
    index = CompactIndex(config, store, template)
    for entry in manifest["coarse"]:
        sub = faiss.read_index(str(_checked_file(index_dir, entry)))
        if sub.ntotal != int(entry["vector_count"]):
            return f"{entry['file']}: vector count differs from the manifest"
        index.sub_indices[fov_key(entry["fov_deg"])] = sub
    index.windows = dict(zip(usable, arrays["count"].tolist()))
    index.n_vectors = int(arrays["count"].sum())
    if index.n_vectors != int(manifest["vector_count"]):
        return "window counts in the manifest are inconsistent"
    return Snapshot(windows=index, input_dim=manifest.get("input_dim"), whitening=whitening)
