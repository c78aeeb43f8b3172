"""The FAISS index over every window descriptor of every ready panorama, one sub-index per
window FOV.

The index is derived data: the descriptor files (`app.storage.DescriptorStore`) are the source
of truth, the DB says which panoramas are ready. The index can always be rebuilt from them
(`rebuild`), is kept in step with the DB cheaply (`sync`, polled by the API), and is
snapshotted to ``<data_dir>/index/`` so a restart need not re-read every descriptor file.

FAISS ids encode both keys: ``label = panorama_id << WINDOW_BITS | window_index`` (the index of
the window in the panorama's whole `WindowSet`, whatever its FOV), so removing a panorama is one
id range and a panorama can never be in the index twice. Scores are inner products of
L2-normalised descriptors (cosine), higher is better.

Every panorama has windows at several FOVs (``WindowConfig.fovs_deg``). Each FOV (rounded to
``FOV_KEY_DECIMALS``) has its own FAISS sub-index of the configured factory: a query of known
FOV searches only the sub-index of the nearest FOV (`app.vision.windows.nearest_fov`, the rule
the ranking uses to pick the windows it scores), a third of the work at the default three
FOVs; a query of unknown FOV searches them all and keeps each panorama's best window.

Snapshot files (written with write + rename, the manifest last, so a crash in between leaves a
manifest whose checksum does not match and the snapshot is rebuilt, never served wrong):

- ``faiss-fov<fov>.index``: one serialised FAISS sub-index per window FOV (e.g.
  ``faiss-fov90.00.index``);
- ``whitening.npz``: the PCA whitening (only when ``Settings.whitening``);
- ``manifest.json`` (version 2): fingerprint hash, factory string, sorted panorama ids with
  their window counts, vector count, dimension, the SHA-256 of the whitening file and, per FOV,
  its file name, SHA-256, vector count and per-panorama window counts. A version-1 snapshot
  (one ``faiss.index`` for all FOVs) is stale: it is rebuilt, and its file removed by the next
  snapshot.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import json
import logging
import os
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import faiss
import numpy as np
from sqlalchemy import Engine, func, select

from app.core.config import Settings
from app.exceptions import StorageError
from app.models import Panorama, PanoramaStatus
from app.storage import DescriptorStore, StoredDescriptors
from app.vision.windows import nearest_fov

logger = logging.getLogger(__name__)

#: Low bits of a FAISS label hold the window index (up to ~1M windows per panorama).
WINDOW_BITS = 20
MANIFEST_VERSION = 2
#: Sub-indices are keyed by the window FOV rounded to this many decimals (degrees).
FOV_KEY_DECIMALS = 2
#: An IVF index needs this many training vectors per list before it is worth training.
_MIN_TRAIN_PER_LIST = 39
_WINDOWS_CACHE_SIZE = 512


def labels_for(panorama_id: int, n_windows: int) -> np.ndarray:
    return (np.int64(panorama_id) << WINDOW_BITS) + np.arange(n_windows, dtype=np.int64)


def fov_key(fov_deg: float) -> float:
    """The sub-index key of a window FOV (degrees, rounded to ``FOV_KEY_DECIMALS``)."""
    return round(float(fov_deg), FOV_KEY_DECIMALS)


def _fov_groups(fov_deg: np.ndarray) -> dict[float, np.ndarray]:
    """FOV key -> indices (ascending) of the windows of that FOV."""
    keys = np.round(np.asarray(fov_deg, dtype=np.float64), FOV_KEY_DECIMALS)
    return {float(k): np.flatnonzero(keys == k) for k in np.unique(keys)}


def _fov_file_name(key: float) -> str:
    return f"faiss-fov{key:.{FOV_KEY_DECIMALS}f}.index"


def _sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


@dataclass(frozen=True)
class _DbSummary:
    """Cheap fingerprint of the ready set: changes whenever a panorama becomes ready, stops
    being ready, or a ready row is touched."""

    count: int
    max_updated_at: Any
    id_sum: int


class PanoramaIndex:
    """Thread-safe FAISS index of all windows of all ready panoramas of one model.

    ``fingerprint_hash`` is the `VisionModel.fingerprint_hash` of the model serving queries;
    panoramas whose descriptors were made by another model are skipped (with a warning) until
    ``panoloc reindex --re-extract`` has re-extracted them.
    """

    def __init__(self, settings: Settings, fingerprint_hash: str):
        self.settings = settings
        self.fingerprint_hash = fingerprint_hash
        self.descriptors = DescriptorStore(settings)
        self.index_dir = Path(settings.index_dir)
        self.factory = settings.index_factory
        self.whitening = None  # app.vision.whitening.PCAWhitening when enabled and learned
        self._lock = threading.RLock()
        #: window FOV key (`fov_key`, degrees) -> the FAISS sub-index of the windows of that FOV
        self._indices: dict[float, faiss.Index] = {}
        self._dim: int | None = None  # vectors in the index (after whitening)
        self._input_dim: int | None = None  # raw descriptors (and queries)
        #: panorama id -> number of windows it has in the index (all FOVs)
        self._windows: dict[int, int] = {}
        #: FOV key -> panorama id -> number of its windows in that sub-index
        self._fov_windows: dict[float, dict[int, int]] = {}
        self._n_vectors = 0
        self._summary: _DbSummary | None = None
        #: panorama ids skipped (fingerprint mismatch, unreadable file) at the current summary
        self._skipped: set[int] = set()
        #: ids removed by `remove`, with the generation they were removed at (see `sync`)
        self._generation = 0
        self._tombstones: dict[int, int] = {}
        self._cache: collections.OrderedDict[int, StoredDescriptors] = collections.OrderedDict()

    # --- sizes -------------------------------------------------------------------------
    def __len__(self) -> int:
        """Number of window vectors in the index."""
        return self._n_vectors

    @property
    def n_panoramas(self) -> int:
        return len(self._windows)

    @property
    def panorama_ids(self) -> set[int]:
        with self._lock:
            return set(self._windows)

    def __contains__(self, panorama_id: object) -> bool:
        return panorama_id in self._windows

    @property
    def dim(self) -> int | None:
        return self._dim

    @property
    def fovs_deg(self) -> list[float]:
        """The window FOVs (sub-index keys, degrees) the index holds, ascending."""
        with self._lock:
            return sorted(self._indices)

    # --- DB reading ----------------------------------------------------------------------
    def _db_summary(self, engine: Engine) -> _DbSummary:
        with engine.connect() as conn:
            row = conn.execute(
                select(
                    func.count(Panorama.id),
                    func.max(Panorama.updated_at),
                    func.coalesce(func.sum(Panorama.id), 0),
                ).where(Panorama.status == PanoramaStatus.READY.value)
            ).one()
        return _DbSummary(int(row[0]), row[1], int(row[2]))

    def _ready_rows(self, engine: Engine) -> dict[int, str | None]:
        """Ready panorama id -> model fingerprint hash."""
        with engine.connect() as conn:
            rows = conn.execute(
                select(Panorama.id, Panorama.model_fingerprint).where(
                    Panorama.status == PanoramaStatus.READY.value
                )
            ).all()
        return {int(pid): fp for pid, fp in rows}

    def _usable_ids(self, ready: dict[int, str | None]) -> tuple[list[int], list[int]]:
        usable = sorted(pid for pid, fp in ready.items() if fp == self.fingerprint_hash)
        stale = sorted(pid for pid, fp in ready.items() if fp != self.fingerprint_hash)
        return usable, stale

    def _load_many(self, ids: list[int]) -> tuple[dict[int, StoredDescriptors], list[int]]:
        loaded: dict[int, StoredDescriptors] = {}
        bad: list[int] = []
        for pid in ids:
            try:
                loaded[pid] = self.descriptors.load(pid)
            except StorageError as exc:
                logger.warning("panorama %d left out of the index: %s", pid, exc.message)
                bad.append(pid)
        return loaded, bad

    # --- building ------------------------------------------------------------------------
    def _new_index(self, dim: int, train: np.ndarray | None) -> faiss.Index:
        """An empty index of ``self.factory`` (trained on ``train`` when it needs training);
        falls back to exact ``Flat`` when there are too few vectors to train on."""
        metric = faiss.METRIC_INNER_PRODUCT
        if self.factory.strip().lower() in ("flat", "idmap,flat", "idmap2,flat"):
            return faiss.index_factory(dim, "IDMap2,Flat", metric)
        index = faiss.index_factory(dim, self.factory, metric)
        ivf = faiss.try_extract_index_ivf(index)
        if not index.is_trained:
            n_needed = max(256, (ivf.nlist if ivf is not None else 1) * _MIN_TRAIN_PER_LIST)
            if train is None or len(train) < n_needed:
                logger.warning(
                    "index factory %r needs >= %d training vectors, have %d: using exact Flat "
                    "until `panoloc reindex` with more panoramas",
                    self.factory, n_needed, 0 if train is None else len(train),
                )
                return faiss.index_factory(dim, "IDMap2,Flat", metric)
            index.train(np.ascontiguousarray(train, dtype=np.float32))
        if ivf is None:
            index = faiss.IndexIDMap2(index)
        else:
            ivf.nprobe = self.settings.index_nprobe
        return index

    def to_search_space(self, X: np.ndarray) -> np.ndarray:
        """Raw descriptors ``(N, D)`` -> the space the index's vectors are in (whitened when
        the index whitens), float32: what the ranking's windows and query are compared in."""
        if self.whitening is not None:
            X = self.whitening.apply(X)
        return np.ascontiguousarray(X, dtype=np.float32)

    def _vectors(self, stored: StoredDescriptors) -> np.ndarray:
        return self.to_search_space(stored.windows.descriptors)

    def _fit_whitening(self, loaded: dict[int, StoredDescriptors]) -> None:
        self.whitening = None
        if not self.settings.whitening or not loaded:
            return
        from app.vision.whitening import PCAWhitening

        x = np.concatenate([s.windows.descriptors for s in loaded.values()])
        dim = min(self.settings.whitening_dim, x.shape[1], len(x) - 1)
        if dim < 2:
            logger.warning("too few descriptors (%d) to learn a whitening; not whitening", len(x))
            return
        self.whitening = PCAWhitening.fit(x, dim)
        logger.info("learned PCA whitening %d -> %d from %d descriptors", x.shape[1], dim, len(x))

    def _add(self, pid: int, stored: StoredDescriptors, x: np.ndarray | None = None) -> None:
        """Add one panorama's windows, each to the sub-index of its FOV (caller holds the lock).
        ``x``: its vectors when the caller has already computed them (`_vectors`)."""
        raw_dim = stored.windows.dim
        if self._input_dim is not None and raw_dim != self._input_dim:
            logger.warning(
                "panorama %d has %d-dim descriptors, the index %d: left out", pid, raw_dim, self._input_dim
            )
            self._skipped.add(pid)
            return
        if x is None:
            x = self._vectors(stored)
        if pid in self._windows:  # never twice: replace
            self._remove_locked(pid)
        if self._input_dim is None:
            self._input_dim, self._dim = raw_dim, x.shape[1]
        labels = labels_for(pid, len(x))
        for key, rows in _fov_groups(stored.windows.fov_deg).items():
            part = np.ascontiguousarray(x[rows])
            index = self._indices.get(key)
            if index is None:
                index = self._indices[key] = self._new_index(self._dim, part)
            index.add_with_ids(part, labels[rows])
            self._fov_windows.setdefault(key, {})[pid] = len(rows)
        self._windows[pid] = len(x)
        self._n_vectors += len(x)

    def _remove_locked(self, pid: int) -> bool:
        n = self._windows.pop(pid, None)
        self._cache.pop(pid, None)
        if n is None:
            return False
        lo = int(pid) << WINDOW_BITS
        for key, index in self._indices.items():
            if self._fov_windows.get(key, {}).pop(pid, None) is None:
                continue
            removed = index.remove_ids(faiss.IDSelectorRange(lo, lo + (1 << WINDOW_BITS)))
            self._n_vectors -= int(removed)
        return True

    def rebuild(self, engine: Engine) -> None:
        """Build a fresh index from the DB's ready panoramas and their descriptor files."""
        ready_summary = self._db_summary(engine)
        usable, stale = self._usable_ids(self._ready_rows(engine))
        if stale:
            logger.warning(
                "%d ready panorama(s) were described by another model (ids %s...): skipped; run "
                "`panoloc reindex --re-extract`", len(stale), stale[:10],
            )
        loaded, bad = self._load_many(usable)
        with self._lock:
            self._fit_whitening(loaded)
            self._indices = {}
            self._fov_windows = {}
            self._dim = self._input_dim = None
            self._windows = {}
            self._n_vectors = 0
            self._cache.clear()
            self._skipped = set(stale) | set(bad)
            if loaded:
                first = loaded[min(loaded)]
                vectors = {
                    pid: self._vectors(s) for pid, s in loaded.items() if s.windows.dim == first.windows.dim
                }
                self._input_dim, self._dim = first.windows.dim, vectors[min(loaded)].shape[1]
                # Each FOV's sub-index is trained on the windows of that FOV.
                train: dict[float, list[np.ndarray]] = {}
                for pid, x in vectors.items():
                    for key, rows in _fov_groups(loaded[pid].windows.fov_deg).items():
                        train.setdefault(key, []).append(x[rows])
                for key in sorted(train):
                    self._indices[key] = self._new_index(self._dim, np.concatenate(train[key]))
                del train
                for pid in sorted(loaded):
                    self._add(pid, loaded[pid], vectors.get(pid))
            self._summary = ready_summary
            self._tombstones.clear()
        logger.info("index rebuilt: %d panoramas, %d vectors", self.n_panoramas, len(self))

    def sync(self, engine: Engine) -> bool:
        """Bring the index in line with the DB: add newly ready panoramas, drop the ones no
        longer ready. One aggregate query when nothing changed. True when the index changed."""
        summary = self._db_summary(engine)
        with self._lock:
            if summary == self._summary:
                return False
            generation = self._generation
            indexed = set(self._windows)
            skipped = set(self._skipped)
        ready = self._ready_rows(engine)
        usable, stale = self._usable_ids(ready)
        usable_set = set(usable)
        to_add = sorted(usable_set - indexed - skipped)
        for pid in sorted(set(stale) - skipped):
            logger.warning(
                "panorama %d was described by another model: not indexed; run "
                "`panoloc reindex --re-extract`", pid,
            )
        loaded, bad = self._load_many(to_add)
        changed = False
        with self._lock:
            for pid in sorted(set(self._windows) - usable_set):
                changed |= self._remove_locked(pid)
            for pid, stored in loaded.items():
                # Removed by `remove` (the API deleting it) but the DB we read still had it:
                # it stays removed until the DB no longer lists it as ready.
                if pid in self._tombstones:
                    continue
                self._add(pid, stored)
                changed = True
            self._skipped = (skipped & set(ready)) | set(stale) | set(bad)
            self._tombstones = {
                p: g for p, g in self._tombstones.items() if p in ready or g > generation
            }
            self._summary = summary
        if changed:
            logger.info("index synced: %d panoramas, %d vectors", self.n_panoramas, len(self))
        return changed

    def remove(self, panorama_id: int) -> bool:
        """Forget a panorama now (its windows stop matching immediately)."""
        with self._lock:
            self._generation += 1
            self._tombstones[int(panorama_id)] = self._generation
            return self._remove_locked(int(panorama_id))

    # --- searching -----------------------------------------------------------------------
    def search(
        self,
        query_vec: np.ndarray,
        top_n: int,
        allowed_ids: set[int] | list[int] | None = None,
        fov_deg: float | None = None,
    ) -> list[tuple[int, float]]:
        """Best-first ``(panorama_id, best_window_score)`` for up to ``top_n`` DISTINCT
        panoramas (restricted to ``allowed_ids`` when given).

        ``query_vec`` is the raw (L2-normalised) query descriptor; the index applies its
        whitening itself. ``fov_deg`` (the query's horizontal FOV, degrees, when known): only
        the windows of the FOV nearest to it (`nearest_fov`) are searched, as the ranking
        scores only those; None: every FOV's windows, each panorama scored by its best window.
        Windows are fetched in growing batches until ``top_n`` distinct panoramas are found or
        the candidates are exhausted.
        """
        if top_n <= 0:
            return []
        q = np.asarray(query_vec, dtype=np.float32).reshape(1, -1)
        with self._lock:
            keys = [key for key, index in self._indices.items() if index.ntotal > 0]
            if not keys or self._n_vectors == 0:
                return []
            if q.shape[1] != self._input_dim:
                raise ValueError(
                    f"query descriptor has {q.shape[1]} dims, the index holds {self._input_dim}"
                )
            q = self.to_search_space(q)
            if fov_deg is not None:
                keys = [float(nearest_fov(keys, float(fov_deg)))]
            allowed = selector = None
            if allowed_ids is not None:
                allowed = sorted(int(p) for p in allowed_ids if int(p) in self._windows)
                if not allowed:
                    return []
                # Labels of every window of the allowed panoramas: valid in every sub-index.
                selector = faiss.IDSelectorBatch(
                    np.concatenate([labels_for(p, self._windows[p]) for p in allowed])
                )
            best: dict[int, float] = {}
            for key in sorted(keys):
                for pid, score in self._search_one(key, q, top_n, allowed, selector).items():
                    if pid not in best or score > best[pid]:
                        best[pid] = score
        return sorted(best.items(), key=lambda kv: -kv[1])[:top_n]

    def _search_one(
        self, key: float, q: np.ndarray, top_n: int, allowed: list[int] | None, selector
    ) -> dict[int, float]:
        """Panorama id -> best window score in the sub-index of FOV ``key``, for at least
        ``top_n`` distinct panoramas when it has them (caller holds the lock). The top
        ``top_n`` of the union over sub-indices is then the top ``top_n`` over all windows."""
        index = self._indices[key]
        counts = self._fov_windows.get(key, {})
        if allowed is not None:
            n_candidates = sum(counts.get(p, 0) for p in allowed)
            params = self._search_params(index, selector, exhaustive=True)
        else:
            n_candidates = int(index.ntotal)
            params = self._search_params(index, None, exhaustive=False)
        if n_candidates == 0:
            return {}
        mean_windows = max(1, int(index.ntotal) // max(1, len(counts)))
        k = min(n_candidates, max(64, top_n * mean_windows))
        while True:
            scores, labels_found = index.search(q, k, params=params)
            valid = labels_found[0] >= 0
            best: dict[int, float] = {}
            for label, score in zip(labels_found[0][valid], scores[0][valid]):
                pid = int(label) >> WINDOW_BITS
                if pid not in best:  # results are best-first: the first is the best
                    best[pid] = float(score)
            if len(best) >= top_n or k >= n_candidates or valid.sum() < k:
                return best
            k = min(n_candidates, k * 4)

    def _search_params(self, index: faiss.Index, selector, exhaustive: bool):
        ivf = faiss.try_extract_index_ivf(index)
        if ivf is not None:
            # With a candidate filter, scan every list: the allowed panoramas may sit anywhere.
            nprobe = ivf.nlist if exhaustive else self.settings.index_nprobe
            return faiss.SearchParametersIVF(sel=selector, nprobe=nprobe) if selector else (
                faiss.SearchParametersIVF(nprobe=nprobe)
            )
        return faiss.SearchParameters(sel=selector) if selector is not None else None

    def windows_of(self, panorama_id: int) -> StoredDescriptors:
        """The stored descriptors (windows, band) of a panorama, cached in memory."""
        pid = int(panorama_id)
        with self._lock:
            stored = self._cache.get(pid)
            if stored is not None:
                self._cache.move_to_end(pid)
                return stored
        stored = self.descriptors.load(pid)
        with self._lock:
            self._cache[pid] = stored
            while len(self._cache) > _WINDOWS_CACHE_SIZE:
                self._cache.popitem(last=False)
        return stored

    # --- snapshot ------------------------------------------------------------------------
    @property
    def _whitening_path(self) -> Path:
        return self.index_dir / "whitening.npz"

    @property
    def _manifest_path(self) -> Path:
        return self.index_dir / "manifest.json"

    def snapshot(self) -> None:
        """Write the index to ``<data_dir>/index/`` atomically (manifest last), one FAISS file
        per FOV; FAISS files no longer listed (another FOV set, a version-1 ``faiss.index``)
        are removed after the manifest is written."""
        with self._lock:
            ids = sorted(self._windows)
            fovs: list[dict[str, Any]] = []
            blobs: list[bytes] = []
            for key in sorted(self._indices):
                index = self._indices[key]
                counts = self._fov_windows.get(key, {})
                fovs.append({
                    "fov_deg": key,
                    "file": _fov_file_name(key),
                    "vector_count": int(index.ntotal),
                    "window_counts": [counts.get(p, 0) for p in ids],
                })
                blobs.append(faiss.serialize_index(index).tobytes())
            manifest: dict[str, Any] = {
                "version": MANIFEST_VERSION,
                "fingerprint_hash": self.fingerprint_hash,
                "index_factory": self.factory,
                "whitening": self.settings.whitening,
                "panorama_ids": ids,
                "window_counts": [self._windows[p] for p in ids],
                "vector_count": self._n_vectors,
                "dim": self._dim,
                "input_dim": self._input_dim,
                "fovs": fovs,
            }
            whitening = self.whitening
        try:
            for entry, data in zip(fovs, blobs):
                _atomic_write_bytes(self.index_dir / entry["file"], data)
                entry["sha256"] = hashlib.sha256(data).hexdigest()
            if whitening is not None:
                whitening.save(self._whitening_path)  # atomic itself
                manifest["whitening_sha256"] = _sha256_file(self._whitening_path)
            _atomic_write_bytes(
                self._manifest_path, json.dumps(manifest, indent=1).encode()
            )
        except OSError as exc:
            raise StorageError(f"could not write the index snapshot to {self.index_dir}: {exc}") from exc
        listed = {entry["file"] for entry in fovs}
        for path in self.index_dir.glob("faiss*.index"):
            if path.name not in listed:
                with contextlib.suppress(OSError):
                    path.unlink()
        logger.info(
            "index snapshot written: %d panoramas, %d vectors, %d FOV files",
            len(ids), manifest["vector_count"], len(fovs),
        )

    def _load_fov_file(self, entry: Any, usable: list[int]) -> tuple[float, faiss.Index, dict[int, int]] | str:
        """One FOV's sub-index from its manifest entry, verified; else the reason."""
        try:
            key = fov_key(entry["fov_deg"])
            name = str(entry["file"])
            expected_sha = str(entry["sha256"])
            vector_count = int(entry["vector_count"])
            counts = [int(c) for c in entry["window_counts"]]
        except (KeyError, TypeError, ValueError) as exc:
            return f"malformed FOV entry in the manifest ({exc!r})"
        if name != _fov_file_name(key):  # also keeps the path inside index_dir
            return f"unexpected FOV file name {name!r}"
        try:
            data = (self.index_dir / name).read_bytes()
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
            ivf.nprobe = self.settings.index_nprobe
        return key, index, {p: c for p, c in zip(usable, counts) if c}

    def _try_load_snapshot(self, engine: Engine) -> str | None:
        """Load the snapshot if it is exactly right for the DB and model; else the reason."""
        try:
            manifest = json.loads(self._manifest_path.read_text())
        except FileNotFoundError:
            return "no snapshot"
        except (OSError, ValueError) as exc:
            return f"unreadable manifest ({exc})"
        if not isinstance(manifest, dict):
            return "manifest is not a JSON object"
        if manifest.get("version") != MANIFEST_VERSION:
            return f"manifest version {manifest.get('version')!r} != {MANIFEST_VERSION}"
        if manifest.get("fingerprint_hash") != self.fingerprint_hash:
            return "made by another model (fingerprint differs)"
        if manifest.get("index_factory") != self.factory or bool(manifest.get("whitening")) != bool(
            self.settings.whitening
        ):
            return "made with other index settings (factory or whitening)"
        summary = self._db_summary(engine)
        usable, _ = self._usable_ids(self._ready_rows(engine))
        if usable != manifest.get("panorama_ids"):
            return "the DB's ready set differs from the snapshot's"
        whitening = None
        if self.settings.whitening and manifest.get("whitening_sha256"):
            try:
                if _sha256_file(self._whitening_path) != manifest["whitening_sha256"]:
                    return "whitening file checksum mismatch"
                from app.vision.whitening import PCAWhitening

                whitening = PCAWhitening.load(self._whitening_path)
            except (OSError, ValueError, KeyError) as exc:
                return f"unreadable whitening file ({exc})"
        entries = manifest.get("fovs")
        if not isinstance(entries, list):
            return "the manifest lists no FOV files"
        indices: dict[float, faiss.Index] = {}
        fov_windows: dict[float, dict[int, int]] = {}
        for entry in entries:
            loaded = self._load_fov_file(entry, usable)
            if isinstance(loaded, str):
                return loaded
            key, index, counts = loaded
            if key in indices:
                return f"FOV {key} listed twice in the manifest"
            indices[key], fov_windows[key] = index, counts
        try:
            vector_count = int(manifest.get("vector_count", -1))
            counts = [int(c) for c in manifest.get("window_counts", [])]
        except (TypeError, ValueError) as exc:
            return f"malformed counts in the manifest ({exc!r})"
        if sum(index.ntotal for index in indices.values()) != vector_count:
            return "index vector count differs from the manifest"
        if len(counts) != len(usable) or sum(counts) != vector_count or any(
            sum(fw.get(p, 0) for fw in fov_windows.values()) != c for p, c in zip(usable, counts)
        ):
            return "window counts in the manifest are inconsistent"
        with self._lock:
            self._indices = indices
            self._fov_windows = fov_windows
            self._dim = manifest.get("dim")
            self._input_dim = manifest.get("input_dim")
            self.whitening = whitening
            self._windows = dict(zip(usable, counts))
            self._n_vectors = vector_count
            self._cache.clear()
            self._summary = summary
            self._skipped = set()
            self._tombstones.clear()
        return None

    def _remove_stale_part_files(self, older_than_s: float = 600.0) -> None:
        """Delete temporary snapshot files left by a process killed while writing them. Only
        old ones: another API process sharing the data directory may be writing one now."""
        cutoff = time.time() - older_than_s
        for part in self.index_dir.glob(".*.part"):
            try:
                if part.stat().st_mtime < cutoff:
                    part.unlink()
                    logger.info("removed a leftover partial snapshot file %s", part.name)
            except OSError:  # gone already, or not ours to delete: harmless
                pass

    def load_or_rebuild(self, engine: Engine) -> str:
        """On start: load the snapshot when it matches the DB and model and verifies, else
        rebuild and write a new snapshot. Returns ``"loaded"`` or ``"rebuilt"``."""
        self._remove_stale_part_files()
        reason = self._try_load_snapshot(engine)
        if reason is None:
            logger.info("index snapshot loaded: %d panoramas, %d vectors", self.n_panoramas, len(self))
            # The DB may have moved between the checks and now: catch up.
            self.sync(engine)
            return "loaded"
        logger.info("rebuilding the index from descriptors: %s", reason)
        self.rebuild(engine)
        try:
            self.snapshot()
        except StorageError as exc:
            logger.warning("index built but not snapshotted: %s", exc.message)
        return "rebuilt"
