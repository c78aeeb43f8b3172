"""The exact backend's part of a snapshot (`faiss.exact.WindowIndex`, see `snapshot` for the
manifest and how it is written and loaded):

- ``faiss-fov<fov>.index``: one serialised FAISS sub-index per window FOV (e.g.
  ``faiss-fov90.00.index``), checked by SHA-256;
- manifest entries: ``window_counts`` (per panorama, in ``panorama_ids`` order) and ``fovs``:
  per FOV its file name, SHA-256, vector count and per-panorama window counts.

A version-1 snapshot (one ``faiss.index`` for all FOVs) is stale: it is rebuilt, and its file
removed by the next snapshot, as are FOV files of another FOV set.
"""

from __future__ import annotations

import contextlib
import hashlib
from pathlib import Path
from typing import Any

import faiss
import numpy as np

from app.index.backend import FOV_KEY_DECIMALS, BackendSnapshot, StagedFile, fov_key
from app.index.faiss.common import set_nprobe
from app.index.faiss.exact import WindowIndex


def fov_file_name(key: float) -> str:
    return f"faiss-fov{key:.{FOV_KEY_DECIMALS}f}.index"


def stage(windows: WindowIndex, index_dir: Path) -> BackendSnapshot:
    """The manifest entries and one FAISS blob per FOV of ``windows``, serialised in memory
    (the caller holds the index's lock; the files are written without it)."""
    ids = sorted(windows.windows)
    fovs: list[dict[str, Any]] = []
    files: list[StagedFile] = []
    for fov in windows.fovs_deg:
        index = windows.sub_indices[fov]
        counts = windows.fov_windows.get(fov, {})
        entry = {
            "fov_deg": fov,
            "file": fov_file_name(fov),
            "vector_count": int(index.ntotal),
            "window_counts": [counts.get(p, 0) for p in ids],
        }
        fovs.append(entry)
        files.append(StagedFile(index_dir / entry["file"], entry,
                                data=faiss.serialize_index(index).tobytes()))
    listed = {entry["file"] for entry in fovs}

    def cleanup() -> None:
        """FAISS files the manifest does not list (another FOV set, a version-1 file)."""
        for path in index_dir.glob("faiss*.index"):
            if path.name not in listed:
                with contextlib.suppress(OSError):
                    path.unlink()

    entries = {"window_counts": [windows.windows[p] for p in ids], "fovs": fovs}
    return BackendSnapshot(entries, files, cleanup)


def restore(index_dir: Path, manifest: dict[str, Any], usable: list[int], factory: str,
            nprobe: int) -> WindowIndex | str:
    """The `WindowIndex` the manifest describes, every FOV file verified; else the reason."""
    entries = manifest.get("fovs")
    if not isinstance(entries, list):
        return "the manifest lists no FOV files"
    windows = WindowIndex(factory, nprobe, dim=manifest.get("dim"))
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
    return windows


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
    set_nprobe(index, nprobe)
    return key, index, {p: c for p, c in zip(usable, counts) if c}
