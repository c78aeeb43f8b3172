"""The index-backend interface: what `facade.PanoramaIndex` needs of the store that holds the
window vectors and searches them, and of the factory that makes, snapshots and restores one.

Two protocols, because a live index and the way one is made are different things:

- `IndexBackend`: one live index of window vectors (add, remove, search, sizes). Vectors are
  float32 in the index's search space (already whitened by the facade), scores are inner
  products of L2-normalised vectors (cosine), higher is better. Not thread-safe: the facade
  serialises every call under its lock.
- `BackendKind`: how backends of one sort are built (`prepare`, two phases so a large build
  runs while the old index keeps serving), written into a snapshot (`stage_snapshot`) and
  read back from one (`restore`). `BaseKind` adds `empty`: the kind an index starts with.

Implementations: `faiss.kinds.ExactKind` (`faiss.exact.WindowIndex`, every window in RAM),
`faiss.kinds.CompactKind` (`faiss.compact.CompactIndex`, coarse-to-fine) and
`milvus.kind.MilvusKind` (`MilvusBackend`, a Milvus collection); `backend_choice` picks
them from the settings. A backend that persists itself (Milvus) stages a manifest entry naming
what it holds and no files.
"""

from __future__ import annotations

import secrets
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np

#: What backends are built from and export: ``(panorama_id, vectors (N, dim) float32,
#: fov_deg (N,))``, the panorama's windows in `WindowSet` order (row i = window i).
WindowItems = Iterable[tuple[int, np.ndarray, np.ndarray]]


# --- what every backend keys windows by -----------------------------------------------------

#: Low bits of a window's label (`labels_for`) hold the window index (up to ~1M per panorama).
WINDOW_BITS = 20
#: Sub-indices are keyed by the window FOV rounded to this many decimals (degrees).
FOV_KEY_DECIMALS = 2


def labels_for(panorama_id: int, n_windows: int) -> np.ndarray:
    """The labels of a panorama's windows (the exact index's FAISS ids, Milvus's primary keys):
    ``panorama_id << WINDOW_BITS | window_index`` (so removing a panorama is one id range)."""
    return (np.int64(panorama_id) << WINDOW_BITS) + np.arange(n_windows, dtype=np.int64)


def fov_key(fov_deg: float) -> float:
    """The sub-index key of a window FOV (degrees, rounded to ``FOV_KEY_DECIMALS``)."""
    return round(float(fov_deg), FOV_KEY_DECIMALS)


def fov_groups(fov_deg: np.ndarray) -> dict[float, np.ndarray]:
    """FOV key -> indices (ascending) of the windows of that FOV."""
    keys = np.round(np.asarray(fov_deg, dtype=np.float64), FOV_KEY_DECIMALS)
    return {float(k): np.flatnonzero(keys == k) for k in np.unique(keys)}


class WindowHit(NamedTuple):
    """One panorama's best window for a query."""

    panorama_id: int
    score: float  # inner product of the query with that window
    #: index of the window in the panorama's `WindowSet` (its yaw, FOV and start column)
    window: int


@dataclass
class StagedFile:
    """One file of a snapshot, prepared under the index's lock and written without it
    (`snapshot.commit`): either ``data`` to write to ``final``, or a temporary file ``part``
    (named by `part_path`) already written, to fsync and rename. ``entry`` is the manifest
    entry that receives the file's ``"sha256"``."""

    final: Path
    entry: dict[str, Any]
    data: bytes | None = None
    part: Path | None = None


@dataclass
class BackendSnapshot:
    """A backend's part of a snapshot: its manifest entries, its files, and what to do once
    the manifest lists them (``cleanup``: remove the files no manifest lists any more)."""

    entries: dict[str, Any]
    files: list[StagedFile] = field(default_factory=list)
    cleanup: Callable[[], None] = lambda: None


def part_path(final: Path) -> Path:
    """A fresh temporary name next to ``final`` (``.<name>.<token>.part``, what
    `snapshot.remove_stale_part_files` sweeps)."""
    return final.with_name(f".{final.name}.{secrets.token_hex(4)}.part")


class IndexBackend(Protocol):
    """A live index of the window vectors of many panoramas."""

    #: the backend's name, as its kind's (``"faiss-exact"``, ``"faiss-compact"``, ``"milvus"``)
    name: str
    #: dimension of the vectors held (None while empty and never filled)
    dim: int | None
    #: panorama id -> number of its windows held (every FOV)
    windows: Mapping[int, int]

    def __len__(self) -> int:
        """Number of window vectors held."""

    @property
    def fovs_deg(self) -> list[float]:
        """The window FOVs held (degrees, rounded as `fov_key`), ascending."""

    def add(self, pid: int, x: np.ndarray, fov_deg: np.ndarray) -> None:
        """Add one panorama's windows ``x (N, dim)`` float32 of FOVs ``fov_deg (N,)``; a
        panorama already held is replaced (never held twice)."""

    def remove(self, pid: int) -> bool:
        """Forget a panorama at once (no later search returns it); False when not held."""

    def search(self, q: np.ndarray, top_n: int, allowed_ids: Collection[int] | None = None,
               fov_deg: float | None = None) -> list[WindowHit]:
        """Best first, up to ``top_n`` DISTINCT panoramas, each with its best window for
        ``q (1, dim)`` float32. ``allowed_ids``: only these panoramas (a GPS prior; ids not
        held are ignored; empty: nothing). ``fov_deg`` (the query's FOV, when known): only the
        windows of the held FOV nearest to it (`app.vision.windows.nearest_fov`); None: all."""

    def export_windows(self) -> WindowItems | None:
        """Every held panorama's windows read back (to move them into another backend), or
        None when this backend cannot give them back. Must not be mutated while iterating."""


class BackendKind(Protocol):
    """How backends of one sort are made, snapshotted and restored."""

    name: str
    #: True: `prepare` reads its items once and never holds them all (the facade then
    #: streams the descriptor files and fits the whitening on a sample); False: it does.
    streamed: bool

    @property
    def snapshot_settings(self) -> dict[str, Any]:
        """Manifest fields a snapshot must hold, equal, to be restored by this kind."""

    def prepare(self, items: WindowItems, n_items: int) -> Callable[[], IndexBackend]:
        """Phase 1 of a build: read ``items`` once (about ``n_items``; under the facade's lock
        when they are read back from the serving backend, `IndexBackend.export_windows`, so
        copy what is kept). Returns phase 2, which builds the backend (training) and runs
        without the lock while the old index serves. A `BaseKind` accepts no items (a rebuild
        of an empty database)."""

    def stage_snapshot(self, backend: IndexBackend, index_dir: Path, token: str) -> BackendSnapshot:
        """``backend``'s part of a snapshot in ``index_dir``, the index folder (where a kind
        that keeps files of its own, as the compact window store, keeps them), under the
        facade's lock; files that must not overwrite the current snapshot's are named with
        ``token``."""

    def restore(self, index_dir: Path, manifest: dict[str, Any], usable: list[int]) -> IndexBackend | str:
        """The backend a manifest written through `stage_snapshot` describes, holding exactly
        ``usable`` (sorted ids), verified; else the reason it is not. May raise `OSError`,
        `ValueError`, `KeyError`, `TypeError` or `RuntimeError` on damaged files."""


class BaseKind(BackendKind, Protocol):
    """A kind an index can start with: it can be empty and grow by `IndexBackend.add`."""

    def empty(self) -> IndexBackend:
        """A backend holding nothing."""
