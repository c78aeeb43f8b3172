"""The compact index over the synthetic database: built through the service's own two phases
on a real window store, on one an earlier run wrote (``--reuse-store``), or on a store that
regenerates the windows from the synthetic recipe (sizes whose store does not fit on the disk)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from .data import SyntheticPanoramas


class SyntheticStore:
    """The `WindowStore` interface the compact index reads, regenerating windows from the
    synthetic recipe (for sizes whose window store does not fit on the disk)."""

    def __init__(self, syn: SyntheticPanoramas):
        self.syn = syn
        self.dim = syn.dim
        self.locations = range(syn.n)  # what `from_store` iterates (sorted ids)
        self.segments: list = []

    def windows(self, pid: int):
        return self.syn.windows(np.array([pid]))[0], self.syn.fov_deg

    def best_windows(self, pids, q, fov_key=None, decimals=2):
        x = self.syn.windows(np.asarray(pids))
        rows = np.arange(x.shape[1])
        if fov_key is not None:
            rows = np.flatnonzero(np.round(self.syn.fov_deg, decimals) == fov_key)
            x = x[:, rows]
        scores = x @ np.asarray(q, np.float32).reshape(-1)
        return scores.max(1), rows[scores.argmax(1)]


def reused_store(syn: SyntheticPanoramas, directory: Path):
    """The window store an earlier run of the same size wrote into ``directory`` (its one
    int8 segment of ``n x n_windows`` rows, panorama ``i`` at rows ``i * n_windows``: what
    `write_windows` makes of `SyntheticPanoramas.chunks`), checked against the recipe on a
    sample of panoramas. Hard-link an earlier run's segment files there to keep them."""
    from app.index.faiss.window_segments import INT8, open_segment
    from app.index.faiss.window_store import WindowStore

    (vectors,) = Path(directory).glob("seg-*.i8")
    per = syn.n_windows
    segment = open_segment(Path(directory), vectors.stem, syn.n * per, syn.dim, INT8)
    store = WindowStore(Path(directory), syn.dim)
    store.add_segments([segment], {pid: (0, pid * per, per) for pid in range(syn.n)})
    for pid in np.linspace(0, syn.n - 1, 50).astype(int).tolist():
        if not np.array_equal(store.windows(pid)[0], syn.windows(np.array([pid]))[0]):
            raise SystemExit(f"{directory}: panorama {pid} is not this recipe's (size, sigma?)")
    return store


def build_compact(syn: SyntheticPanoramas, config, directory: Path, virtual: bool,
                  reuse: Path | None = None):
    from app.index.faiss.compact import coarse_rows
    from app.index.faiss.compact_build import auto_nlist, build, from_store

    t0 = time.perf_counter()
    if not virtual and reuse is None:
        def items():
            for ids, x in syn.chunks(1000):
                for pid, xi in zip(ids.tolist(), x):
                    yield pid, xi, syn.fov_deg
        index = build(items(), syn.n, config, directory)
        return index, time.perf_counter() - t0
    # Virtual (or reused) store: the same two phases, training sample drawn the same way.
    from app.index.faiss.compact_build import _TRAIN_PER_LIST

    groups = coarse_rows(syn.fov_deg, config.window_step)
    per_pano = sum(len(r) for r in groups.values())
    nlist = config.nlist or auto_nlist(syn.n * per_pano // len(groups))
    rng = np.random.default_rng(0)
    n_pick = min(syn.n, int(np.ceil(_TRAIN_PER_LIST * nlist / per_pano)))
    pick = np.sort(rng.choice(syn.n, size=n_pick, replace=False))
    rows = np.concatenate(list(groups.values()))
    train = np.concatenate([syn.windows(pick[i:i + 1000])[:, rows].reshape(-1, syn.dim)
                            for i in range(0, len(pick), 1000)])
    store = SyntheticStore(syn) if reuse is None else reused_store(syn, reuse)
    index = from_store(store, train, nlist, config)
    return index, time.perf_counter() - t0


def python_table_bytes(index) -> int:
    """Estimate of the Python tables of a compact index (``windows`` and the store's
    ``locations`` dicts: entries, keys, tuples)."""
    n = len(index.windows)
    per_entry = 2 * 100 + 3 * 28  # two dict slots+keys+ints, one 3-tuple of ints
    return int(sys.getsizeof(index.windows) + n * per_entry)


def store_files(store) -> list[Path]:
    """Every file of the window store's segments (none for a `SyntheticStore`)."""
    from app.index.faiss.window_segments import segment_paths

    return [path for seg in getattr(store, "segments", [])
            for path in segment_paths(store.directory, seg.name, seg.encoding)]
