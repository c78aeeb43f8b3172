"""The searchable index of panorama windows, derived from the stored descriptors.

- `facade.PanoramaIndex`: what callers use (rebuild, sync with the DB, remove, search,
  load_or_rebuild, snapshot), whatever the backend;
- `backend`: the index-backend interface (`IndexBackend`: add, remove, search; `BackendKind`:
  build, snapshot, restore); `backend_choice`: which backend serves, from ``index_mode``;
- `faiss_common`: FOV keys, FAISS labels and index creation shared by the FAISS backends;
- `faiss_exact.WindowIndex` (``faiss-exact``): every window in per-FOV FAISS sub-indices;
- `faiss_compact.CompactIndex` (``faiss-compact``): the coarse-to-fine index of
  ``index_mode=compact`` (a compressed coarse index in RAM, exact re-scoring from
  `window_store`'s memory-mapped int8 or float16 windows in `window_segments` files), built by
  `compact_build`; `faiss_kinds`: the two FAISS backend kinds;
- `snapshot`: the on-disk snapshot (manifest, checksums, atomic write, verified load), with
  each backend's part in `exact_snapshot` and `compact_snapshot`;
- `vectors`: descriptor files -> index vectors (loading, whitening);
- `ready_set`: the DB queries that say which panoramas the index should hold;
- `refresher.IndexRefresher`: the API's thread that syncs and snapshots;
- `maintenance`: ``panoloc reindex``.
"""

from app.index.facade import PanoramaIndex

__all__ = ["PanoramaIndex"]
