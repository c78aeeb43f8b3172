"""The searchable index of panorama windows, derived from the stored descriptors.

- `facade.PanoramaIndex`: what callers use (rebuild, sync with the DB, remove, search,
  load_or_rebuild, snapshot);
- `faiss_index`: the per-FOV FAISS sub-indices and the search over them (exact);
- `compact_index`: the coarse-to-fine index of ``index_mode=compact`` (a compressed coarse
  index in RAM, exact re-scoring from `window_store`'s memory-mapped float16 windows);
- `snapshot`: the on-disk snapshot format (manifest, checksums, atomic write, verified load);
- `ready_set`: the DB queries that say which panoramas the index should hold;
- `refresher.IndexRefresher`: the API's thread that syncs and snapshots.
"""

from app.index.facade import PanoramaIndex

__all__ = ["PanoramaIndex"]
