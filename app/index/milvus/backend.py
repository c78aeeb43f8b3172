"""`MilvusBackend` (``milvus``): the window vectors in a Milvus collection (`milvus.client`:
the schema, one row per window), reached through pymilvus: milvus-lite for a ``.db`` file, or
a Milvus standalone/cluster server that several API processes share.

- **Consistency**: the collection is made with, and every search and query asks for, Strong
  consistency, so a search right after an upsert or a delete sees it, from any client (Milvus's
  default, Bounded, may miss a row written a moment ago). Deletes are by ``panorama_id``.
- **Top n distinct panoramas**: with ``group_by_field="panorama_id"`` where the engine has it
  (milvus-lite 3, Milvus >= 2.4: `milvus.client.supports_group_by`); on a 2.3 server, which
  ignores it, from plain searches. Either way the limit grows (x4, up to `MAX_TOPK`) until
  ``top_n`` distinct held panoramas (or every one in scope) are found, as `faiss.exact` does:
  milvus-lite groups only its 10 x limit best windows, and rows not held are dropped.
- **GPS prior**: pushed into the engine's filter: ``panorama_id in [...]`` for up to
  ``in_list_max`` panoramas, else the lat/lon box of their positions as indexed (it holds
  every allowed row whatever moved since); the exact allowed-id check follows.
- **What a process serves**: its own view (``windows``, kept in RAM as the FAISS backends
  keep theirs). Rows of panoramas it does not hold (another process just added them, or
  leftovers) are dropped from its answers, so every answer is of the panoramas the facade
  synced; rows stay harmless until a rebuild deletes them.
- **Rebuild** (`kind.MilvusKind.prepare`): upsert in place, then delete the rows of panoramas that
  were held before, were not rebuilt and are not ready in the DB now (another process's fresh
  additions are ready: kept). Other processes keep searching the same rows meanwhile: the
  collection is never emptied (only a new vector dimension, i.e. a new model, recreates it).
- **Snapshot** (`kind`): Milvus persists itself; the manifest names the URI and collection and
  holds the per-FOV window layout.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from typing import Any, Protocol

import numpy as np

from app.index.backend import WindowHit, labels_for
from app.index.milvus.client import MAX_TOPK, MilvusCollection
from app.index.milvus.rows import Layout, box_expr, layout_of, panorama_rows, row_batches
from app.vision.windows import nearest_fov

#: milvus-lite is flushed once this many rows were written since its last flush.
_LITE_FLUSH_ROWS = 4096
#: A search without group-by first asks for this many windows per panorama wanted (then x4):
#: all of them (144) would make an HNSW search 16k deep; 2x slower on a 2.3.5 server here.
_FIRST_WINDOWS_PER_PANORAMA = 8


class Catalog(Protocol):
    """What the backend asks the DB (`ready_set.DbCatalog`)."""

    def positions(self, ids: list[int]) -> dict[int, tuple[float, float]]:
        """Panorama id -> ``(lat_deg, lon_deg)``, for those of ``ids`` that have a row."""

    def ready_ids(self) -> set[int] | None:
        """The ready panoramas now; None when unknown (then a rebuild deletes every other row)."""


class MilvusBackend:
    """An `app.index.backend.IndexBackend` on a Milvus collection; not thread-safe (the facade
    serialises every call). ``windows``, ``layouts`` (FOV key -> window count, per panorama)
    and ``positions`` are this process's view of what the collection holds for it."""

    name = "milvus"

    def __init__(self, collection: MilvusCollection, catalog: Catalog):
        self.collection, self.catalog = collection, catalog
        self.dim: int | None = None
        self.windows: dict[int, int] = {}
        self.layouts: dict[int, Layout] = {}
        self.positions: dict[int, tuple[float, float] | None] = {}
        self._fov_windows: Counter[float] = Counter()  # FOV key -> windows held
        self._fov_panoramas: Counter[float] = Counter()  # FOV key -> panoramas with such windows
        self.n_vectors = 0
        self._unflushed = 0

    def __len__(self) -> int:
        return self.n_vectors

    @property
    def fovs_deg(self) -> list[float]:
        return sorted(fov for fov, n in self._fov_windows.items() if n > 0)

    # --- changing ------------------------------------------------------------------------
    def hold(self, pid: int, layout: Layout, position: tuple[float, float] | None) -> None:
        self._forget(pid)
        self.windows[pid], self.layouts[pid], self.positions[pid] = sum(n for _, n in layout), layout, position
        self._fov_windows.update(dict(layout))
        self._fov_panoramas.update(fov for fov, _ in layout)
        self.n_vectors += self.windows[pid]

    def _forget(self, pid: int) -> bool:
        if pid not in self.windows:
            return False
        self.n_vectors -= self.windows.pop(pid)
        layout = self.layouts.pop(pid)
        self._fov_windows.subtract(dict(layout))
        self._fov_panoramas.subtract(fov for fov, _ in layout)
        self.positions.pop(pid, None)
        return True

    def write(self, items: list[tuple[int, np.ndarray, np.ndarray]]) -> None:
        """Upsert whole panoramas (never split over two calls, so a panorama whose
        ``window == 0`` row is there has all its rows), then delete the windows a replaced
        panorama no longer has."""
        if not items:
            return
        if self.dim is None:
            self.collection.ensure(items[0][1].shape[1])
            self.dim = items[0][1].shape[1]
        found = self.catalog.positions([pid for pid, _, _ in items])
        rows = [panorama_rows(pid, x, fov, found.get(pid)) for pid, x, fov in items]
        for batch in row_batches(rows, self.dim):
            self.collection.upsert(batch)
        for pid, x, fov in items:
            old = self.windows.get(pid, 0)
            if old > len(x):
                self.collection.delete(f"pk in {labels_for(pid, old)[len(x):].tolist()}")
            self.hold(pid, layout_of(fov), found.get(pid))
        self._unflushed += sum(len(x) for _, x, _ in items)
        if self._unflushed >= _LITE_FLUSH_ROWS:
            self.flush()

    def flush(self) -> None:
        self.collection.flush()
        self._unflushed = 0

    def add(self, pid: int, x: np.ndarray, fov_deg: np.ndarray) -> None:
        self.write([(int(pid), np.asarray(x, dtype=np.float32), np.asarray(fov_deg))])

    def remove(self, pid: int) -> bool:
        """Delete every row of ``pid``, by ``panorama_id`` (also when this process does not
        hold it: another may). milvus-lite has no other writer, so the rows of a panorama it
        holds are exactly its window keys: deleted by key (a filter scans every row there)."""
        pid = int(pid)
        if pid in self.windows and self.collection.config.is_lite:
            self.collection.delete(f"pk in {labels_for(pid, self.windows[pid]).tolist()}")
        else:
            self.collection.delete(f"panorama_id == {pid}")
        return self._forget(pid)

    # --- searching -----------------------------------------------------------------------
    def search(self, q: np.ndarray, top_n: int, allowed_ids=None, fov_deg: float | None = None
               ) -> list[WindowHit]:
        """See `IndexBackend.search` and the module docstring (prior, top n, own view)."""
        if top_n <= 0 or not self.windows or self.n_vectors == 0:
            return []
        allowed: set[int] | None = None
        parts: list[str] = []
        fov = None
        if fov_deg is not None:
            fov = float(nearest_fov(self.fovs_deg, float(fov_deg)))
            parts.append(f"fov_cdeg == {round(fov * 100)}")
        if allowed_ids is not None:
            allowed = {int(p) for p in allowed_ids if int(p) in self.windows}
            if not allowed:
                return []
            if len(allowed) <= self.collection.config.in_list_max:
                parts.append(f"panorama_id in {sorted(allowed)}")
            else:
                parts += box_expr([self.positions[p] for p in allowed])
        held = allowed if allowed is not None else self.windows
        # How many held panoramas can answer: all found is as good as top_n found.
        if fov is None:
            in_scope = len(held)
        elif allowed is None:
            in_scope = self._fov_panoramas[fov]
        else:
            in_scope = sum(1 for p in allowed if fov in dict(self.layouts[p]))
        want = min(top_n, in_scope)
        group_by = self.collection.group_by
        mean_windows = max(1, self.n_vectors // len(self.windows))
        first = want if group_by else max(64, want * min(mean_windows, _FIRST_WINDOWS_PER_PANORAMA))
        limit = min(MAX_TOPK, first)
        while True:
            found = self.collection.search(q, limit, " and ".join(parts), group_by)
            best: dict[int, tuple[float, int]] = {}
            for pid, window, score in found:  # best first: a panorama's first hit is its best
                # Only this process's panoramas, and none of a window a replacement dropped.
                if pid in held and pid not in best and window < self.windows[pid]:
                    best[pid] = (score, window)
            # A plain search that returned fewer than the limit has no more; a grouped one may
            # group fewer panoramas than asked (milvus-lite groups its 10 x limit best windows).
            exhausted = not group_by and len(found) < limit
            if len(best) >= want or exhausted or limit >= MAX_TOPK:
                break
            limit = min(MAX_TOPK, limit * 4)
        top = sorted(best.items(), key=lambda kv: -kv[1][0])[:top_n]
        return [WindowHit(pid, score, window) for pid, (score, window) in top]

    def export_windows(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        """Every held panorama's windows read back from the collection, in window order."""
        ids = sorted(self.windows)
        lo = 0
        while lo < len(ids):
            hi, n_rows = lo, 0
            while hi < len(ids) and (hi == lo or n_rows + self.windows[ids[hi]] <= MAX_TOPK):
                n_rows += self.windows[ids[hi]]
                hi += 1
            rows = self.collection.query(f"panorama_id in {ids[lo:hi]}",
                                         ["panorama_id", "window", "fov_cdeg", "vector"])
            by_pid: dict[int, list[dict[str, Any]]] = {}
            for row in rows:
                by_pid.setdefault(int(row["panorama_id"]), []).append(row)
            for pid in ids[lo:hi]:
                mine = sorted((r for r in by_pid.get(pid, []) if r["window"] < self.windows[pid]),
                              key=lambda r: r["window"])
                yield (pid, np.array([r["vector"] for r in mine], dtype=np.float32),
                       np.array([r["fov_cdeg"] / 100 for r in mine], dtype=np.float32))
            lo = hi

