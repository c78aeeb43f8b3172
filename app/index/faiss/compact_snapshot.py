"""The compact backend's part of a snapshot (`faiss.compact.CompactIndex`; see `snapshot` for
the manifest and how it is written and loaded). Its files are named with a token fresh for
every snapshot (``compact-<token>-...``), so a new snapshot never overwrites a file the
current manifest lists:

- ``compact-<token>-fov<fov>.index``: the coarse FAISS index of each FOV;
- ``compact-<token>-template.index``: the trained empty coarse index (for FOVs seen later);
- ``compact-<token>-locations.npz``: panorama id -> window store segment, first row, count;
- ``seg-<token>.i8`` + ``.scale`` (int8) or ``.f16`` (float16, and every segment of a snapshot
  written before int8 segments: still loaded) / ``.fov``: the window store's segments
  (`window_segments`; the manifest's entry of each gives its encoding), immutable, checked by
  size (at 1M panoramas they are 47 GB in int8: hashing them would take minutes).

The FAISS files and the locations are checked by SHA-256. Files no manifest lists are removed
once older than ``STALE_FILE_S`` (another process sharing the folder may be writing its own).
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Any

import faiss
import numpy as np

from app.core.files import sha256_file
from app.index.backend import FOV_KEY_DECIMALS, BackendSnapshot, StagedFile, fov_key, part_path
from app.index.faiss.compact import CompactConfig, CompactIndex
from app.index.faiss.window_segments import remove_unlisted_segments
from app.index.faiss.window_store import WindowStore

STALE_FILE_S = 600.0
COMPACT_PREFIX = "compact-"


def stage(compact: CompactIndex, index_dir: Path, token: str) -> BackendSnapshot:
    """Write ``compact`` to temporary files; the caller holds the index's lock (the FAISS
    indices are written from memory: ~1 s per GB). The pending windows are flushed to a
    segment first, so the manifest lists every row."""
    store = compact.store
    store.flush()
    store.ensure_files()
    files: list[StagedFile] = []

    def faiss_file(index: faiss.Index, suffix: str, entry: dict[str, Any]) -> dict[str, Any]:
        """Write ``index`` to a temporary file; ``entry`` (returned) names it."""
        final = index_dir / f"{COMPACT_PREFIX}{token}-{suffix}.index"
        part = part_path(final)
        faiss.write_index(index, str(part))
        entry["file"] = final.name
        files.append(StagedFile(final, entry, part=part))
        return entry

    arrays = store.location_arrays()
    order = np.argsort(arrays["panorama_id"], kind="stable")
    locations = index_dir / f"{COMPACT_PREFIX}{token}-locations.npz"
    part = part_path(locations)
    with open(part, "wb") as fh:
        np.savez(fh, **{k: v[order] for k, v in arrays.items()})
    locations_entry = {"file": locations.name}
    files.append(StagedFile(locations, locations_entry, part=part))
    coarse = [faiss_file(sub, f"fov{fov:.{FOV_KEY_DECIMALS}f}",
                         {"fov_deg": fov, "vector_count": int(sub.ntotal)})
              for fov, sub in sorted(compact.sub_indices.items())]
    template = faiss_file(compact.template, "template", {})
    described = store.describe()
    in_use = {s.name for s in store.segments}
    listed = {f.final.name for f in files}

    def cleanup() -> None:
        """Older compact files and any exact FAISS file no manifest lists; old segments."""
        cutoff = time.time() - STALE_FILE_S
        for path in list(index_dir.glob(f"{COMPACT_PREFIX}*")) + list(index_dir.glob("faiss*.index")):
            if path.name in listed:
                continue
            with contextlib.suppress(OSError):
                if path.name.startswith("faiss") or path.stat().st_mtime < cutoff:
                    path.unlink()
        remove_unlisted_segments(index_dir, {s["name"] for s in described["segments"]}, in_use)

    entries = {"store": described, "locations": locations_entry,
               "template": template, "coarse": coarse}
    return BackendSnapshot(entries, files, cleanup)


def _checked_file(index_dir: Path, entry: dict) -> Path:
    name = str(entry["file"])
    if not name.startswith(COMPACT_PREFIX) or "/" in name or "\\" in name:
        raise ValueError(f"unexpected file name {name!r}")
    path = index_dir / name
    if sha256_file(path) != entry["sha256"]:
        raise ValueError(f"{name}: checksum mismatch (corrupt or partly written)")
    return path


def restore(index_dir: Path, manifest: dict[str, Any], usable: list[int],
            config: CompactConfig) -> CompactIndex | str:
    """The `CompactIndex` the manifest describes, its files verified; else the reason (or an
    `OSError`, `ValueError`, `KeyError` from a damaged file)."""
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
    return index
