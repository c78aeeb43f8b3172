"""The two FAISS backend kinds (`app.index.backend.BackendKind`): how an exact
`faiss.exact.WindowIndex` and a compact `faiss.compact.CompactIndex` are built, snapshotted
and restored. `backend_choice` picks which serves, from the settings."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.index.backend import BackendSnapshot, WindowItems
from app.index.faiss import compact_build, compact_snapshot, exact_snapshot
from app.index.faiss.compact import CompactConfig, CompactIndex
from app.index.faiss.exact import WindowIndex


@dataclass(frozen=True)
class ExactKind:
    """Exact `WindowIndex`es of one FAISS ``factory`` (``Settings.index_factory``), IVF
    factories searched with ``nprobe`` lists. Can start empty (`BaseKind`)."""

    factory: str
    nprobe: int
    name: str = WindowIndex.name
    #: a build trains each FOV's sub-index on all its windows: it holds them all
    streamed: bool = False

    @property
    def snapshot_settings(self) -> dict[str, Any]:
        return {"index_factory": self.factory}

    def empty(self) -> WindowIndex:
        return WindowIndex(self.factory, self.nprobe)

    def prepare(self, items: WindowItems, n_items: int) -> Callable[[], WindowIndex]:
        """Copies every item; phase 2 trains each FOV's sub-index on all of its windows (when
        the factory needs training), then adds the panoramas in id order."""
        vectors: dict[int, np.ndarray] = {}
        fovs: dict[int, np.ndarray] = {}
        for pid, x, fov in items:
            vectors[int(pid)] = np.array(x, dtype=np.float32)
            fovs[int(pid)] = np.array(fov)

        def finish() -> WindowIndex:
            index = self.empty()
            index.build(vectors, fovs)
            return index

        return finish

    def stage_snapshot(self, backend: WindowIndex, index_dir: Path, token: str) -> BackendSnapshot:
        return exact_snapshot.stage(backend, index_dir)  # fixed names: one file per FOV

    def restore(self, index_dir: Path, manifest: dict[str, Any], usable: list[int]) -> WindowIndex | str:
        return exact_snapshot.restore(index_dir, manifest, usable, self.factory, self.nprobe)


@dataclass(frozen=True)
class CompactKind:
    """Compact `CompactIndex`es of ``config``, their window store in ``directory`` (the index
    folder). Needs training: not a kind an index starts with."""

    config: CompactConfig
    directory: Path
    name: str = CompactIndex.name
    streamed: bool = True

    @property
    def snapshot_settings(self) -> dict[str, Any]:
        return {"compact_key": self.config.key}

    def prepare(self, items: WindowItems, n_items: int) -> Callable[[], CompactIndex]:
        """Phase 1 writes the windows to a new store segment (`compact_build.write_windows`),
        phase 2 trains and fills the coarse indices (`compact_build.from_store`)."""
        store, train, nlist = compact_build.write_windows(items, n_items, self.config, self.directory)
        return lambda: compact_build.from_store(store, train, nlist, self.config)

    def stage_snapshot(self, backend: CompactIndex, index_dir: Path, token: str) -> BackendSnapshot:
        return compact_snapshot.stage(backend, index_dir, token)

    def restore(self, index_dir: Path, manifest: dict[str, Any], usable: list[int]) -> CompactIndex | str:
        return compact_snapshot.restore(index_dir, manifest, usable, self.config)
