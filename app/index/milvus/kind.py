"""`MilvusKind`: how Milvus backends (`backend.MilvusBackend`) are built (upserted in place, see
the backend's docstring), and their part of a snapshot (see `app.index.snapshot` for the
manifest). Milvus persists the rows itself, so there are no files: the manifest's ``milvus_uri`` and
``milvus_collection`` (`MilvusKind.snapshot_settings`) name the collection, and
``milvus_layouts`` (the distinct per-FOV window layouts) with ``milvus_layout_of`` (one index
per panorama, in ``panorama_ids`` order) give what RAM holds besides (`MilvusBackend.layouts`).

A restore checks the collection: it exists with the snapshot's dimension and holds every
usable panorama with its window count (its ``window == 0`` row: a panorama is written whole,
`MilvusBackend.write`); rows of other panoramas are left (another process may serve them).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from app.index.backend import BackendSnapshot, WindowItems, labels_for
from app.index.milvus.backend import Catalog, MilvusBackend
from app.index.milvus.client import MilvusCollection, MilvusConfig
from app.index.milvus.rows import Layout


def stage(backend: MilvusBackend) -> BackendSnapshot:
    distinct: dict[Layout, int] = {}
    of = [distinct.setdefault(backend.layouts[p], len(distinct)) for p in sorted(backend.windows)]
    layouts = [[[fov, n] for fov, n in layout] for layout in distinct]
    return BackendSnapshot({"milvus_layouts": layouts, "milvus_layout_of": of})


def held_rows(collection: MilvusCollection) -> dict[int, tuple[int, tuple[float, float]]]:
    """Panorama id -> ``(n_windows, (lat, lon))`` of every panorama the collection holds
    (none when there is no collection)."""
    if collection.existing_dim() is None:
        return {}
    collection.load()
    fields = ["panorama_id", "n_windows", "lat", "lon"]
    return {int(r["panorama_id"]): (int(r["n_windows"]), (float(r["lat"]), float(r["lon"])))
            for r in collection.scan("window == 0", fields)}


def restore(backend: MilvusBackend, manifest: dict[str, Any], usable: list[int]) -> MilvusBackend | str:
    """``backend`` (empty) holding ``usable`` as the manifest describes, checked against the
    collection; else the reason it cannot be."""
    if not usable:
        return backend
    collection = backend.collection
    dim = collection.existing_dim()
    if dim is None:
        return f"no Milvus collection {collection.config.collection} at {collection.config.uri}"
    if dim != manifest.get("dim"):
        return f"the Milvus collection holds {dim}-dim vectors, the snapshot {manifest.get('dim')}"
    layouts = [tuple((float(f), int(n)) for f, n in layout) for layout in manifest["milvus_layouts"]]
    of = [layouts[int(i)] for i in manifest["milvus_layout_of"]]
    if len(of) != len(usable):
        return "malformed Milvus layouts in the manifest"
    held = held_rows(collection)
    missing = [p for p in usable if p not in held]
    if missing:
        return f"the Milvus collection lacks {len(missing)} of the snapshot's panoramas (e.g. {missing[:5]})"
    wrong = [p for p, layout in zip(usable, of) if held[p][0] != sum(n for _, n in layout)]
    if wrong:
        return f"the Milvus collection holds other window counts for {len(wrong)} panoramas (e.g. {wrong[:5]})"
    backend.dim = dim
    for pid, layout in zip(usable, of):
        backend.hold(pid, layout, held[pid][1])
    return backend


class MilvusKind:
    """Backends on one collection (`MilvusConfig`), positions and the ready set from
    ``catalog``; one connection, made on first use and shared by its backends."""

    name = MilvusBackend.name
    #: a build upserts the windows as they stream, holding none
    streamed = True

    def __init__(self, config: MilvusConfig, catalog: Catalog):
        self.config, self.catalog = config, catalog
        self._collection: MilvusCollection | None = None

    @property
    def collection(self) -> MilvusCollection:
        if self._collection is None:
            self._collection = MilvusCollection(self.config)
        return self._collection

    @property
    def snapshot_settings(self) -> dict[str, Any]:
        return {"milvus_uri": self.config.uri, "milvus_collection": self.config.collection}

    def empty(self) -> MilvusBackend:
        return MilvusBackend(self.collection, self.catalog)

    def prepare(self, items: WindowItems, n_items: int) -> Callable[[], MilvusBackend]:
        """Phase 1 upserts the windows in batches of panoramas as they stream; phase 2 deletes
        what the rebuild left behind (module docstring) and flushes milvus-lite."""
        backend = self.empty()
        before = held_rows(backend.collection)
        batch: list[tuple[int, np.ndarray, np.ndarray]] = []
        for pid, x, fov in items:
            batch.append((int(pid), np.array(x, dtype=np.float32), np.asarray(fov)))
            if len(batch) >= 64:
                backend.write(batch)
                batch = []
        backend.write(batch)

        def finish() -> MilvusBackend:
            for pid, (n_before, _) in before.items():
                n = backend.windows.get(pid)
                if n is not None and n_before > n:
                    backend.collection.delete(f"pk in {labels_for(pid, n_before)[n:].tolist()}")
            extras = set(before) - set(backend.windows)
            ready = self.catalog.ready_ids() if extras else None
            gone = sorted(extras - ready if ready is not None else extras)
            for lo in range(0, len(gone), 1000):
                backend.collection.delete(f"panorama_id in {gone[lo:lo + 1000]}")
            backend.flush()
            return backend

        return finish

    def stage_snapshot(self, backend: MilvusBackend, index_dir: Path, token: str) -> BackendSnapshot:
        return stage(backend)  # no files: Milvus persists itself

    def restore(self, index_dir: Path, manifest: dict[str, Any], usable: list[int]) -> MilvusBackend | str:
        return restore(self.empty(), manifest, usable)
