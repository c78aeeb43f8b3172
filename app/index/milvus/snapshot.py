"""The Milvus backend's part of a snapshot (`milvus_backend`; see `snapshot` for the manifest).
Milvus persists the rows itself, so there are no files: the manifest's ``milvus_uri`` and
``milvus_collection`` (`MilvusKind.snapshot_settings`) name the collection, and
``milvus_layouts`` (the distinct per-FOV window layouts) with ``milvus_layout_of`` (one index
per panorama, in ``panorama_ids`` order) give what RAM holds besides (`MilvusBackend.layouts`).

A restore checks the collection: it exists with the snapshot's dimension and holds every
usable panorama with its window count (its ``window == 0`` row: a panorama is written whole,
`MilvusBackend.write`); rows of other panoramas are left (another process may serve them).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from app.index.backend import BackendSnapshot
from app.index.milvus.client import MilvusCollection
from app.index.milvus.rows import Layout

if TYPE_CHECKING:
    from app.index.milvus.backend import MilvusBackend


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
