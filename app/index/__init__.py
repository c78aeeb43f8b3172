"""The searchable index of panorama windows, derived from the stored descriptors.

- `facade.PanoramaIndex`: what callers use (rebuild, sync with the DB, remove, search,
  load_or_rebuild, snapshot), whatever the backend; it holds a `serving.ServingIndex` (the
  serving backend behind the lock, the whitening, the search, the move to another backend);
- `backend`: the index-backend interface (`IndexBackend`: add, remove, search; `BackendKind`:
  build, snapshot, restore) and what every backend keys windows by (`labels_for`, `fov_key`,
  `fov_groups`); `backend_choice`: which backend serves, from ``index_mode``;
- `faiss/`: the FAISS backends: `exact.WindowIndex` (``faiss-exact``: every window in per-FOV
  sub-indices) and `compact.CompactIndex` (``faiss-compact``: the coarse-to-fine index of
  ``index_mode=compact``, a compressed coarse index in RAM, exact re-scoring from
  `window_store`'s memory-mapped int8 or float16 windows in `window_segments` files, scored
  by `row_scorer`, built by `compact_build`); `kinds`: the two kinds; `exact_snapshot`,
  `compact_snapshot`: their part of a snapshot; `common`: FAISS index creation;
- `milvus/`: the Milvus backend (`backend.MilvusBackend`, `kind.MilvusKind` with its snapshot
  entry, `client`: pymilvus, `rows`); it imports no FAISS code;
- `snapshot`: the on-disk snapshot (manifest, checksums, atomic write, verified load);
- `vectors`: descriptor files -> index vectors (loading, whitening, `to_search_space`);
- `ready_set`: the DB queries that say which panoramas the index should hold.

The threads and commands that drive it are services: `app.services.index_refresher`
(the API's sync and snapshot thread) and `app.services.maintenance` (``panoloc reindex``).
"""

from app.index.facade import PanoramaIndex

__all__ = ["PanoramaIndex"]
