"""The searchable index of panorama windows, derived from the stored descriptors.

- `facade.PanoramaIndex`: what callers use (rebuild, sync with the DB, remove, search,
  load_or_rebuild, snapshot);
- `faiss_index`: the per-FOV FAISS sub-indices and the search over them;
- `snapshot`: the on-disk snapshot format (manifest, checksums, atomic write, verified load);
- `ready_set`: the DB queries that say which panoramas the index should hold;
- `refresher.IndexRefresher`: the API's thread that syncs and snapshots.
"""

from app.index.facade import PanoramaIndex

__all__ = ["PanoramaIndex"]
